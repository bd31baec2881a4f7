"""The vehicle survives its companion, and a crash reads as a crash (issue #13).

In-process (the vehicle on the simulator, no links): stale offboard setpoints give a level hold
at once; COM_OF_STALE_T <= 0 keeps PX4's behaviour (the last setpoint until COM_OF_LOSS_T); ground
contacts above the simulator's speed or tilt threshold are crashes; the truth log's summary says so.

Through the real processes: a flight terminated in the air (MAV_CMD_DO_FLIGHTTERMINATION from a
ground station) is a crash in the truth log, in `quadgp fly`'s summary and exit code, and in the
offboard process's exit code (4); the kill campaign (`quadgp failsafe kill`): the companion is
SIGKILLed at seeded moments of OFFBOARD flights at 5, 8 and 11.24 m/s, both loss actions,
lockstep and real time, and every flight brakes upright, touches down below 30 deg of tilt
without a crash and ends disarmed.
"""
import math
import time

import numpy as np
import pytest

from models.mission import Home
from models.params import load_params
from models.px4 import HOLD, OFFBOARD, Cmd, Result
from sitl.link import RateSetpoint
from sitl.mission_protocol import MissionServer
from sitl.parameters import ParameterStore
from sitl.simulator import CRASH_SPEED, Simulator
from sitl.truth_log import TruthLog, load_truth_log
from sitl.vehicle import Vehicle


class Rig:
    """The vehicle on the simulator at 100 Hz, the simulator's crash verdict passed on (as sitl.app)."""

    def __init__(self, **params):
        self.p = load_params("hummingbird")
        self.sim = Simulator(self.p, noise="paper", seed=1)
        self.store = ParameterStore()
        for k, v in params.items():
            self.store.set(k, v)
        self.v = Vehicle(self.p, self.store, MissionServer(), Home(47.0, 8.0, 400.0))
        self.t_us = 0
        self.rows = []
        self.step(0.1)

    def step(self, seconds: float, setpoint: RateSetpoint | None = None) -> None:
        for _ in range(int(round(seconds * 100))):
            ms = self.sim.advance(0.01)
            self.t_us += 10_000
            if setpoint is not None:
                self.v.offboard_setpoint(setpoint)
            out = self.v.update(self.t_us, ms[-1], self.sim.on_ground, self.sim.crash)
            if out.motors_on:
                self.sim.set_rate_command(out.thrust, out.rates)
            else:
                self.sim.set_rotor_command([0.0] * 4)
            self.rows.append((self.t_us / 1e6, self.sim.x))

    def tilt(self) -> float:
        q = self.sim.x[3:7]
        return math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (q[1] ** 2 + q[2] ** 2)))))

    def texts(self) -> list[str]:
        return [e.text for e in self.v.events]


def _offboard_rolling(rig: Rig, roll_rate: float = 1.0) -> RateSetpoint:
    """Airborne at 8 m, in OFFBOARD, a rate setpoint that rolls at roll_rate (what a companion
    sends in a turn); returns it."""
    rig.store.set("MIS_TAKEOFF_ALT", 8.0)
    assert rig.v.arm()[0] == Result.ACCEPTED
    rig.v.takeoff()
    rig.step(8.0)
    hover = RateSetpoint(rig.p.mass * rig.p.gravity, (0.0, 0.0, 0.0), None)
    rig.v.offboard_setpoint(hover)
    assert rig.v.set_mode(6, 0)[0] == Result.ACCEPTED
    rig.step(0.5, hover)
    turn = RateSetpoint(rig.p.mass * rig.p.gravity * 1.1, (roll_rate, 0.0, 0.0), None)
    rig.step(0.3, turn)          # the last setpoint: rolling; then the companion dies
    return turn


def test_stale_setpoints_give_a_level_hold_at_once():
    r = Rig()
    _offboard_rolling(r)
    tilt_at_kill = r.tilt()
    r.step(0.12)                                   # past COM_OF_STALE_T = 0.1 s
    assert any(t.startswith("Offboard setpoints stale") for t in r.texts()), r.texts()
    assert r.v.mode == OFFBOARD                    # not yet a loss (COM_OF_LOSS_T = 1 s)
    r.step(0.8)
    assert r.tilt() < 5.0, r.tilt()                # levelled, not rolling on
    assert r.tilt() < tilt_at_kill
    assert abs(r.sim.x[9]) < 0.5                    # and not falling
    r.step(0.2)
    assert r.v.mode == HOLD and "Failsafe: offboard signal lost, holding" in r.texts()


def test_setpoints_that_come_back_are_flown_again():
    r = Rig()
    turn = _offboard_rolling(r, roll_rate=0.0)
    r.step(0.3)
    r.step(0.1, turn)
    assert "Offboard setpoints back: following them" in r.texts()
    assert r.v.mode == OFFBOARD and r.v.fs.stale_events == 1


def test_px4_behaviour_flies_the_last_setpoint_until_the_loss():
    """COM_OF_STALE_T <= 0: the stale roll rate is applied until COM_OF_LOSS_T (PX4): the vehicle
    rolls far past anything a brake can save at 8 m."""
    r = Rig(COM_OF_STALE_T=-1.0)
    _offboard_rolling(r)
    r.step(0.9)
    assert not any(t.startswith("Offboard setpoints stale") for t in r.texts())
    assert r.tilt() > 60.0, r.tilt()


def test_motors_off_in_the_air_is_a_crash_not_a_landing():
    r = Rig()
    r.store.set("MIS_TAKEOFF_ALT", 5.0)
    r.v.arm()
    r.v.takeoff()
    r.step(6.0)
    assert r.v.fs.terminate()[0] == Result.ACCEPTED
    assert not r.v.armed and r.v.fs.emergency
    r.step(3.0)
    crash = r.sim.crash
    assert crash is not None and crash.speed > CRASH_SPEED and crash.v_z < -5.0
    texts = r.texts()
    assert any(t.startswith("crash: impact") for t in texts), texts
    assert "Landing detected" not in texts
    assert r.v.arm()[0] == Result.TEMPORARILY_REJECTED       # a crashed vehicle does not fly again


def test_a_landing_is_not_a_crash():
    r = Rig()
    r.store.set("MIS_TAKEOFF_ALT", 3.0)
    r.v.arm()
    r.v.takeoff()
    r.step(5.0)
    r.v.land()
    r.step(9.0)
    assert not r.v.armed and r.sim.crash is None
    assert r.sim.touchdown is not None and r.sim.touchdown.speed < 1.0
    assert "Landing detected" in r.texts()


def test_truth_log_summary_carries_the_crash(tmp_path):
    sim = Simulator(load_params("hummingbird"), noise="off")
    sim.reset([0, 0, 4.0, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0])
    sim.set_rotor_command([0.0] * 4)
    log = TruthLog(tmp_path / "t.npz")
    for k in range(200):
        sim.advance(0.01)
        log.tick(k * 0.01, sim.truth, 0.0, (0, 0, 0), 0, False)
    log.save()
    s = load_truth_log(tmp_path / "t.npz")["summary"]
    assert s["crash"] and s["impact"]["speed"] == pytest.approx(math.sqrt(2 * 9.81 * 4.0), rel=0.05)


def test_flight_termination_command_is_acked_and_cuts_the_motors():
    from sitl.commands import CommandHandler

    class Link:
        def __init__(self):
            from sitl.link import mavlink as mav
            self.mav = mav.MAVLink(None)
            self.sent = []

        def send(self, m):
            self.sent.append(m)

    r = Rig()
    r.v.arm()
    handler = CommandHandler(r.v, None, r.v.missions, lambda: None)

    class Msg:
        command, target_system, target_component = int(Cmd.DO_FLIGHTTERMINATION), 1, 1
        param1, param2, param3, param4, param5, param6, param7 = 1.0, 0, 0, 0, 0, 0, 0

        def get_type(self):
            return "COMMAND_LONG"

        def get_header(self):
            class H:
                srcSystem, srcComponent = 255, 190
            return H

    link = Link()
    handler.handle(Msg(), link)
    assert [(m.command, m.result) for m in link.sent] == [(185, 0)]
    assert not r.v.armed and r.v.fs.terminated


def test_offboard_settings_check_the_new_keys():
    from offboard.settings import OffboardError, OffboardSettings
    assert OffboardSettings.from_dict({"max_estimator_restarts": 0}).max_estimator_restarts == 0
    with pytest.raises(OffboardError, match="max_estimator_restarts"):
        OffboardSettings.from_dict({"max_estimator_restarts": -1})
    with pytest.raises(OffboardError, match="max_tilt"):
        OffboardSettings.from_dict({"max_tilt": 200.0})


# -- through the real processes ------------------------------------------------------------------

@pytest.mark.timeout(300)
def test_forced_crash_is_reported_by_truth_fly_and_offboard(tmp_path):
    """MAV_CMD_DO_FLIGHTTERMINATION from a ground station mid-flight: motors off in the air."""
    from processes import MavPeer
    from tools.evaluation import evaluate_flight
    from tools.fly_cmd import FlightSetup, exit_code, open_flight
    from tools.processes import free_udp_port
    gcs_port = free_udp_port()
    setup = FlightSetup(out=tmp_path / "term", max_speed=5.0, controller="nominal", gcs_port=gcs_port, timeout=240)
    gcs = MavPeer(gcs_port)
    try:
        flight, _ = open_flight(setup)
        with flight:
            flight.start()
            t_off, odo_t = None, 0.0
            end = time.monotonic() + 120
            while True:          # 3 simulated s into OFFBOARD, as the ground station sees it
                m = gcs.recv(0.5)
                assert time.monotonic() < end, "never 3 s into OFFBOARD"
                if m is None:
                    continue
                if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1:
                    gcs.mav.heartbeat_send(6, 8, 0, 0, 0)
                    if m.custom_mode == OFFBOARD.custom_mode and t_off is None:
                        t_off = odo_t
                if m.get_type() == "ODOMETRY":
                    odo_t = m.time_usec * 1e-6
                    if t_off is not None and odo_t > t_off + 3.0:
                        break
            assert gcs.command(int(Cmd.DO_FLIGHTTERMINATION), 1.0, timeout=10.0) == 0
            code = flight.wait(120)
    finally:
        gcs.close()
    assert code == 4, flight.paths.offboard_log.read_text()[-2000:]
    log = flight.paths.offboard_log.read_text()
    assert "crash" in log and "landed and disarmed" not in log
    truth = load_truth_log(flight.paths.truth)
    assert truth["summary"]["crash"], truth["summary"]
    texts = [e["text"] for e in truth["events"]]
    assert "Flight termination: motors off" in texts and "Landing detected" not in texts
    summary = evaluate_flight(flight.paths.log, flight.paths.truth, flight.paths.offboard_out).summary()
    summary["offboard_exit_code"] = code
    assert summary["crash"] and summary["impact"]["speed"] > CRASH_SPEED
    assert exit_code(summary) != 0


@pytest.mark.timeout(900)
def test_companion_killed_at_speed_every_flight_lands_upright(tmp_path):
    """10 kill flights (8 lockstep, 2 real time) through `quadgp failsafe kill`'s code, seeded:
    5, 8 and 11.24 m/s, land and return, killed 6..14 simulated s into OFFBOARD (the lemniscate at
    speed). Shortened failsafe hold (COM_FAIL_ACT_T = 1 s) and a 3x real-time SITL once its peer is
    gone keep it short; the brake itself is the same.

    The real-time flights fly 5 and 8 m/s, killed 4..8 s into OFFBOARD. On a loaded 2-core machine
    a real-time companion can stall for a second by itself: the vehicle then holds level and goes
    to HOLD (its failsafe, as designed), the companion ends the flight before its kill moment, and
    that flight is no kill test. Such a flight (only a real-time one) is flown once more with the
    next seed; twice in a row fails the test."""
    from tools.failsafe_cmd import BRAKE_TILT_DEG, TOUCHDOWN_TILT_DEG, KillSpec, campaign, plan
    specs = plan(8, [5.0, 8.0, 11.24], ["land", "rtl"], real_time=0, seed=7, delays=(6.0, 14.0),
                 rt_delays=(6.0, 14.0), stale_time=0.1, controller="nominal")
    kw = dict(hold_time=1.0, rtl_alt=5.0, speed_after=3.0)
    results = campaign(specs, tmp_path, **kw)         # lockstep: deterministic, no second chance
    rng = np.random.default_rng(7)
    for i, (v, a) in enumerate([(5.0, "land"), (8.0, "rtl")]):
        failures: list = []
        for attempt in range(2):
            spec = KillSpec(v, a, False, round(float(rng.uniform(4.0, 8.0)), 3), 100 + 10 * i + attempt)
            got = campaign([spec], tmp_path, failures, **kw)
            if got:
                results += got
                break
        else:
            pytest.fail(f"real-time {v:g} m/s flights never reached their kill: {failures}")
    assert len(results) == 10
    assert {r.speed for r in results} == {5.0, 8.0, 11.24} and {r.action for r in results} == {"land", "rtl"}
    assert {r.clock for r in results} == {"lockstep", "real time"}
    assert max(r.speed_at_kill for r in results) > 5.0      # killed at speed, not at hover
    for r in results:
        assert not r.crash, r
        assert r.landed_disarmed, r
        assert r.touchdown_tilt < TOUCHDOWN_TILT_DEG, r
        assert r.max_tilt_after < 90.0 and r.brake_tilt < BRAKE_TILT_DEG, r
        assert r.touchdown_vz > -1.0, r
    assert np.isfinite([r.touchdown_tilt for r in results]).all()


def _settings(tmp_path, estimator: dict | None = None, offboard: dict | None = None):
    """The default settings file with some keys changed."""
    import re
    from offboard.settings import DEFAULT_SETTINGS
    text = DEFAULT_SETTINGS.read_text()
    for key, value in {**(estimator or {}), **(offboard or {})}.items():
        text, n = re.subn(rf"(?m)^{key} = .*$", f"{key} = {value}", text)
        assert n == 1, key
    path = tmp_path / "settings.toml"
    path.write_text(text)
    return str(path)


@pytest.mark.timeout(300)
@pytest.mark.parametrize("case", ["restarts", "tilt"])
def test_a_flight_that_did_not_track_exits_5(tmp_path, case):
    """An estimator restart storm (every dropped packet a gap longer than max_gap) or a tilt beyond
    max_tilt: the offboard process says so, asks for HOLD, lands and exits 5, never 0."""
    from tools.fly_cmd import FlightSetup, fly, open_flight
    if case == "restarts":
        settings = _settings(tmp_path, estimator={"max_gap": 0.015}, offboard={"max_estimator_restarts": 3})
        setup = FlightSetup(out=tmp_path / case, max_speed=5.0, controller="nominal", settings=settings,
                            drop_telemetry=0.3, timeout=240)
        # the storm starts on the ground: the process stops before OFFBOARD (nothing to evaluate)
        flight, _ = open_flight(setup)
        with flight:
            flight.start()
            code = flight.wait(240)
        log = flight.paths.offboard_log.read_text()
        assert code == 5, log[-2000:]
        assert "did not track" in log and "estimator restarts" in log
    else:
        settings = _settings(tmp_path, offboard={"max_tilt": 20.0})
        setup = FlightSetup(out=tmp_path / case, max_speed=8.0, controller="nominal", settings=settings, timeout=240)
        s = fly(setup, plot=None)
        assert s["offboard_exit_code"] == 5, s["events"]
        assert any("did not track" in e and "estimated tilt" in e for e in s["events"]), s["events"]
        assert not s["crash"]
    truth = load_truth_log(tmp_path / case / "truth.npz")
    texts = [e["text"] for e in truth["events"]]
    log = (tmp_path / case / "offboard.log").read_text()
    # LAND asked for (after HOLD; how far the landing got before the harness stopped the SITL
    # depends on the offboard process finishing it: on a loaded machine its lockstep can lapse)
    assert "Mode: LAND" in texts, (texts, log[-2000:])
    assert not truth["summary"]["crash"], log[-2000:]
