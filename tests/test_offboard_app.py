"""The offboard process without a vehicle: settings, models, flight plan, command line."""
import subprocess
import sys

import numpy as np
import pytest

from models.params import load_params
from models import gp
from offboard.settings import (DEFAULT_SETTINGS, OffboardError, OffboardSettings, choose_controller, load_residual,
                               read_settings)
from offboard.reference.plan import concat, flight_plan, transit
from offboard.reference.trajectory import lemniscate

PARAMS = load_params("hummingbird")


def test_default_settings_have_all_sections():
    mpc, est, off = read_settings(None)
    assert mpc.rate == 50.0 and est.sigma_p == pytest.approx(0.007) and off.link_timeout == 0.5


def test_a_vehicle_s_bundled_settings_differ_from_the_default_only_where_they_say():
    # rotorpy_hummingbird has no drag law: its bundled settings loosen the disturbance drift, and
    # nothing else (every other value must follow default.toml when that changes)
    import tomllib
    from offboard.settings import SETTINGS_DIR, bundled_settings, settings_file
    own = bundled_settings("rotorpy_hummingbird")
    assert own == SETTINGS_DIR / "rotorpy_hummingbird.toml"
    assert bundled_settings("hummingbird") == DEFAULT_SETTINGS and bundled_settings(None) == DEFAULT_SETTINGS
    assert settings_file("x.toml", "rotorpy_hummingbird").name == "x.toml"
    base, mine = (tomllib.loads(f.read_text()) for f in (DEFAULT_SETTINGS, own))
    changed = {(sec, k) for sec in base for k in base[sec] if base[sec][k] != mine[sec].get(k)}
    assert changed == {("estimator", "disturbance_noise")}
    assert {sec: set(v) for sec, v in base.items()} == {sec: set(v) for sec, v in mine.items()}
    assert read_settings(None, "rotorpy_hummingbird")[1].disturbance_noise == 3.0
    assert read_settings(None, "hummingbird")[1].disturbance_noise == 1.5


def test_bad_settings_say_what_is_wrong(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text((DEFAULT_SETTINGS).read_text() + "\n[offboard.extra]\n")
    with pytest.raises(OffboardError, match="unknown keys"):
        read_settings(f)
    with pytest.raises(OffboardError, match="no settings file"):
        read_settings(tmp_path / "missing.toml")
    with pytest.raises(OffboardError, match="finite positive"):
        OffboardSettings.from_dict({"link_timeout": -1})


def test_missing_model_file_is_a_clear_error(tmp_path):
    with pytest.raises(OffboardError, match="does not exist"):
        load_residual("gp-ref", str(tmp_path / "none.npz"))
    assert load_residual("nominal", None) == (None, None)


needs_shipped_model = pytest.mark.skipif(not gp.default_model_path().is_file(), reason="no shipped GP model")


@needs_shipped_model
def test_a_model_for_another_vehicle_is_refused_unless_asked_for():
    other = load_params("torrente")
    assert gp.load_model(gp.default_model_path()).info.params == "hummingbird"
    with pytest.raises(OffboardError, match="trained for the 'hummingbird' parameter set.*--allow-model-mismatch"):
        load_residual("gp-ref", None, other)
    said = []
    residual, path = load_residual("gp-ref", None, other, allow_other_vehicle=True, warn=said.append)
    assert residual is not None and path and len(said) == 1 and "another vehicle" in said[0]
    assert load_residual("gp-ref", None, PARAMS, warn=said.append)[0] is not None and len(said) == 1
    # "auto" picks nominal for a vehicle the shipped model was not trained for, and says why
    auto = choose_controller("auto", None, "torrente")
    assert auto.controller == "nominal" and "'hummingbird'" in auto.note
    assert choose_controller("auto", None, "hummingbird").controller == "gp-ref"


@needs_shipped_model
def test_offboard_refuses_a_mismatched_model_before_any_vehicle():
    out = subprocess.run([sys.executable, "-m", "offboard", "--params", "torrente", "--controller", "gp-ref",
                          "--connect", "udpin:127.0.0.1:9"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "--allow-model-mismatch" in out.stderr, out.stderr


@needs_shipped_model
def test_fly_refuses_a_mismatched_model_before_starting_anything(tmp_path):
    from tools.fly_cmd import FlightSetup, FlyError, open_flight
    with pytest.raises(FlyError, match="--allow-model-mismatch"):
        open_flight(FlightSetup(out=tmp_path / "f", params="torrente", controller="gp-ref"))
    assert not (tmp_path / "f").exists()
    _, choice = open_flight(FlightSetup(out=tmp_path / "g", params="torrente", controller="gp-ref",
                                        offboard_args=["--allow-model-mismatch"]))
    assert "warning" in choice.note and "'hummingbird'" in choice.note


def test_a_missing_parameter_set_is_a_setup_error():
    out = subprocess.run([sys.executable, "-m", "offboard", "--params", "no-such-vehicle", "--connect",
                          "udpin:127.0.0.1:9"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 2 and "no vehicle parameter file" in out.stderr and "Traceback" not in out.stderr


def test_transit_is_rest_to_rest_and_feasible():
    r = transit(PARAMS, [0, 0, 0.5], [3, -1, 2.5], 0.0, 1.0, peak_speed=1.5)
    assert np.allclose(r.x_ref[0, 0:3], [0, 0, 0.5]) and np.allclose(r.x_ref[-1, 0:3], [3, -1, 2.5])
    assert r.speed[0] < 1e-9 and r.speed[-1] < 1e-9 and r.speed.max() <= 1.5 + 1e-6
    assert r.u_ref.min() >= 0 and r.u_ref.max() <= PARAMS.max_thrust


def test_flight_plan_places_the_mission_reference():
    lem = lemniscate(PARAMS, 4.0)
    fp = flight_plan(PARAMS, lem, [0.3, -0.2, 2.4], 0.1, hold_before=1.0, hold_after=2.0)
    ref = fp.reference
    assert np.allclose(ref.states_at(fp.t0)[0, 0:3], lem.x_ref[0, 0:3], atol=1e-6)
    k = int(round((fp.t0 + 3.0) / ref.dt))
    assert np.allclose(ref.x_ref[k], lem.states_at(3.0)[0], atol=1e-6)
    assert ref.duration == pytest.approx(fp.t0 + lem.duration + 2.0)
    assert np.all(np.isfinite(ref.x_ref))


def test_concat_refuses_a_jump():
    a = transit(PARAMS, [0, 0, 1], [0, 0, 2])
    b = transit(PARAMS, [1, 0, 2], [2, 0, 2])
    with pytest.raises(ValueError, match="does not start where"):
        concat([a, b], "x")


def test_help_of_both_entry_points():
    for cmd in ([sys.executable, "-m", "offboard", "--help"], [sys.executable, "-m", "tools.cli", "offboard", "--help"]):
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
        assert out.returncode == 0 and "--controller" in out.stdout and "--drop-telemetry" in out.stdout
        assert "--mission-timeout" in out.stdout


def test_no_vehicle_is_a_clear_error_not_a_hang(tmp_path):
    import socket
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    settings = tmp_path / "s.toml"
    base = (DEFAULT_SETTINGS).read_text()
    settings.write_text(base.replace("heartbeat_timeout = 0.0 ", "heartbeat_timeout = 1.0 "))
    out = subprocess.run([sys.executable, "-m", "offboard", "--connect", f"udpin:127.0.0.1:{port}",
                          "--controller", "nominal", "--settings", str(settings), "--log", str(tmp_path / "f.npz")],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "no HEARTBEAT" in out.stderr and "is the SITL running" in out.stderr
    assert (tmp_path / "f.npz").is_file()          # the (empty) flight log is still written


# --- the solve fallback, with a scripted MPC and a recording link ------------------------------
class _Link:
    def __init__(self):
        from offboard.link import VehicleStatus
        self.status = VehicleStatus()
        self.tick_us = 0
        self.sent = []

    def send_rates(self, t, thrust, rates):
        assert np.isfinite(thrust) and np.all(np.isfinite(rates)), "a non-finite setpoint reached the link"
        self.sent.append(("rates", round(t, 6), float(thrust), np.array(rates, float)))

    def send_command(self, cmd, *p):
        self.sent.append(("cmd", cmd, p))

    def send_timesync_ack(self, t_us):
        self.sent.append(("ts", t_us))

    def wait_tick(self, timeout):
        self.tick_us += 20_000
        return self.tick_us, []

    def take_dropped(self):
        return []

    def heartbeat_if_due(self, t_us):
        pass


class _MPC:
    """Good solves until fail_from, then failures (NaN output, as a broken QP gives)."""

    def __init__(self, fail_from, recover_at=None):
        from offboard.mpc import MPCSettings
        self.settings, self.dt, self.N = MPCSettings(), 0.1, 10
        self.fail_from, self.recover_at, self.k = fail_from, recover_at, 0
        self.X = np.zeros((11, 13))
        self.X[:, 10] = np.arange(11)               # rates at node j: (j, 0, 0)
        self.U = np.tile(np.arange(1.0, 11.0)[:, None], (1, 4))   # thrust at node i: 4 (i + 1)

    def step(self, x, t, wind=None, accel=None):
        from offboard.mpc import Command
        k, self.k = self.k, self.k + 1
        bad = k >= self.fail_from and (self.recover_at is None or k < self.recover_at)
        nan = float("nan")
        return Command(t=t, thrust_collective=nan if bad else 7.0, body_rates=np.full(3, nan) if bad else np.zeros(3),
                       rotor_thrusts=np.zeros(4), ok=not bad, status="QP failed: scripted" if bad else "ok",
                       solve_time=1e-4, d=np.zeros((10, 3)))

    def predicted(self):
        return self.X.copy(), self.U.copy()


def _process(mpc):
    from offboard.app import OffboardProcess, Options
    from offboard.companion import Companion
    from offboard.estimator import Odometry
    from offboard.reference.plan import FlightPlan
    from offboard.reference.trajectory import hover
    proc = OffboardProcess(Options(controller="nominal", quiet=True))
    proc.session.link, proc.mpc = _Link(), mpc
    proc.companion = Companion(mpc, proc.est, proc.s.fallback_max, on_event=proc.session.event)
    ref = hover(PARAMS, (0, 0, 2), 5.0)
    proc.plan = FlightPlan(ref, 0.0, 5.0, "hover")
    proc.log.set_reference(ref.t, ref.x_ref, ref.u_ref)     # as _prepare does: the log's x_ref rows come from it
    proc.est.update(Odometry(0.0, np.array([0, 0, 2.0]), np.array([1.0, 0, 0, 0]), np.zeros(3), np.zeros(3)))
    return proc


def test_failed_solves_fly_the_shifted_solution_then_hold():
    from offboard.app import FlightEnded
    proc = _process(_MPC(fail_from=3))
    with pytest.raises(FlightEnded, match="HOLD requested"):
        for k in range(100):
            proc.session.t = 0.02 * k
            proc.link.tick_us = int(round(proc.t * 1e6))
            proc.control_step(proc.t, "track")
    sent = proc.link.sent
    rates = [m for m in sent if m[0] == "rates"]
    # 3 good steps, then the shifted solution of t = 0.04: at 0.06 still node 0 (thrust 4, rates of
    # node 1), at 0.14 node 1 (thrust 8, rates of node 2) ...
    assert [m[2] for m in rates[:3]] == [7.0, 7.0, 7.0]
    assert rates[3][2] == pytest.approx(4.0) and rates[3][3][0] == 1.0
    assert rates[8][1] == pytest.approx(0.16) and rates[8][2] == pytest.approx(8.0) and rates[8][3][0] == 2.0
    # bounded: no setpoint once the fallback is older than fallback_max (0.2 s from 0.06)
    assert rates[-1][1] <= 0.06 + 0.2 + 1e-9
    # the tick that gives up sends HOLD (DO_SET_MODE 1, 4, 3) and a time ack, no setpoint
    assert sent[-2] == ("cmd", 176, (1, 4, 3)) and sent[-1][0] == "ts"
    log = proc.log.arrays()
    assert log["fallback"][3] == 1 and not log["cmd_ok"][3] and np.all(np.isfinite(log["cmd_thrust"]))
    assert any("requesting HOLD" in e["text"] for e in proc.log.events)


def test_solver_recovers_within_the_bound():
    proc = _process(_MPC(fail_from=3, recover_at=6))
    for k in range(20):
        proc.session.t = 0.02 * k
        proc.control_step(proc.t, "track")
    log = proc.log.arrays()
    assert log["fallback"].tolist()[:8] == [0, 0, 0, 1, 2, 3, 0, 0]
    assert any("recovered" in e["text"] for e in proc.log.events)
    assert not any(m[0] == "cmd" for m in proc.link.sent)


def test_the_setpoint_leaves_before_the_steps_bookkeeping():
    """The lockstep ack first (the SITL runs on), then Companion.commit: the estimator's input and
    the solution kept for the fallback; the same as Companion.step once the turn is over."""
    proc = _process(_MPC(fail_from=100))
    hover = proc.est._thrust
    seen = []
    send = proc.link.send_rates
    proc.link.send_rates = lambda t, thrust, rates: (seen.append((proc.est._thrust, proc.companion._good)),
                                                     send(t, thrust, rates))
    proc.control_step(0.0, "track")
    assert seen == [(hover, None)]
    assert proc.est._thrust == 7.0 and proc.companion._good is not None and proc.companion._good.t_ref == 0.0
    ref = _process(_MPC(fail_from=100))
    ref.companion.step(0.0, 0.0)
    assert ref.est._thrust == 7.0 and np.array_equal(ref.companion._good.X, proc.companion._good.X)


def test_bad_mission_file_fails_before_any_vehicle(tmp_path):
    bad = tmp_path / "bad.waypoints"
    bad.write_text("QGC WPL 110\n0\t1\t3\t16\tnot-a-number\n")
    for path in (bad, tmp_path / "missing.plan"):
        out = subprocess.run([sys.executable, "-m", "offboard", "--connect", "udpin:127.0.0.1:1", "--controller",
                              "nominal", "--mission", str(path)], capture_output=True, text=True, timeout=60)
        assert out.returncode == 2, out.stderr
        assert str(path.name) in out.stderr and "Traceback" not in out.stderr


def test_keepalives_before_the_first_ack_do_not_advance_lockstep_time():
    """A lockstep SITL starts frozen at t = P with t_ack = 0. The offboard process's keep-alives while
    it builds the MPC must repeat the last acknowledged time (0), not its first tick P: an ack of P
    lets the SITL run on one period, so the arming instant depended on how long the build took in
    wall time (>= one keep-alive interval or not), and replays of a seed differed by a 20 ms step."""
    import time

    from offboard.estimator import LatestMeasurement
    from offboard.flightlog import FlightLog
    from offboard.link import VehicleLink
    from offboard.session import Session
    from tests.processes import sitl_process
    from tools.processes import free_udp_port

    port = free_udp_port()
    link = VehicleLink(f"udpin:127.0.0.1:{port}", max_collective_thrust=load_params("hummingbird").max_collective_thrust)
    try:
        with sitl_process(offboard_port=port, gcs_port=free_udp_port(), lockstep=True, quiet=True):
            end = time.monotonic() + 20.0
            while link.try_tick() is None:
                assert time.monotonic() < end, "no telemetry from the SITL"
                link.select(0.05)
            assert link.tick_us == 20_000
            # the main thread of Session.busy, around a "build" that takes 3 keep-alive intervals
            session = Session(OffboardSettings(keepalive=0.1), FlightLog(), LatestMeasurement(), quiet=True)
            session.link = link
            session.busy(lambda: time.sleep(0.35), "build")
            hook = session.keepalive_hook()      # the mission transfer's keep-alives
            end = time.monotonic() + 0.35
            while time.monotonic() < end:
                hook()
                link.poll()
                time.sleep(0.02)
            link.select(0.3)
            link.poll()
            assert link.status.t_us == 20_000, "a keep-alive let the SITL run on"
    finally:
        link.close()


# --- finding the vehicle in real time, and its mission ------------------------------------------

def test_a_backlog_is_drained_and_the_tick_is_the_newest(monkeypatch):
    """Telemetry that piled up while the process was busy is read at once (past the per-poll bound)
    and the tick is the period of the newest packet, not a stale one at the head of the queue."""
    import os
    import socket
    os.environ["MAVLINK20"] = "1"
    from pymavlink.dialects.v20 import common as mav

    import offboard.link as ol
    monkeypatch.setattr(ol, "MAX_DATAGRAMS_PER_POLL", 10)
    # the drain's wall-clock budget is for floods; here it must not decide the test on a loaded machine
    monkeypatch.setattr(ol, "DRAIN_BUDGET_S", 60.0)
    link = ol.VehicleLink("udpin:127.0.0.1:0", max_collective_thrust=30.0)
    try:
        port = link.udp.sock.getsockname()[1]
        tx = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.sendto(tx.heartbeat_encode(2, 12, 129, 0, 4, 3).pack(tx), ("127.0.0.1", port))
            for k in range(1, 301):               # 3 s of 100 Hz ODOMETRY, one datagram each
                odo = tx.odometry_encode(k * 10_000, 1, 12, 0, 0, -1, [1, 0, 0, 0], 0, 0, 0, 0, 0, 0,
                                         [0] * 21, [0] * 21, 0, 0, 100)
                s.sendto(odo.pack(tx), ("127.0.0.1", port))
            import time
            time.sleep(0.2)
            tick = link.try_tick()
        assert tick == 3_000_000 and link.status.t_us == 3_000_000
        assert len(link.take_odometry()) == 300            # every packet is handed to the estimator
    finally:
        link.close()


def test_plan_watch_notices_uploads_and_tolerates_other_ids():
    from models.mavlink_ext import plan_id
    from models.mission import Cmd, local_item
    from offboard.mission_client import PlanWatch
    a = [local_item(0, Cmd.NAV_TAKEOFF, 0, 0, -2), local_item(1, Cmd.NAV_WAYPOINT, 3, 0, -2)]
    b = a + [local_item(2, Cmd.NAV_LAND, 0, 0, 0)]
    w = PlanWatch()
    assert not w.changed((0, 65535))                     # nothing downloaded yet
    w.downloaded([], (0, 65535))
    assert not w.changed((0, 65535))                     # empty, and the vehicle says so
    assert w.changed((plan_id(a), 2))                    # an upload
    w.downloaded(a, (plan_id(a), 2))
    assert w.last_was_new and not w.changed((plan_id(a), 2))
    assert w.changed((plan_id(b), 3)) and w.changed((0, 65535))     # a new upload, a clear
    # a vehicle without mission_id (0): one extra download with the same items, then quiet
    w2 = PlanWatch()
    w2.downloaded(a, (0, 2))
    assert w2.changed((0, 2))
    w2.downloaded(a, (0, 2))
    assert not w2.last_was_new and not w2.changed((0, 2))
    assert w2.changed((0, 3))                            # ... but a new count is still noticed


def test_mission_timeout_must_be_a_positive_number(capsys):
    from offboard.app import main
    for bad in ("0", "-1", "nan", "soon"):
        with pytest.raises(SystemExit) as exc:
            main(["--mission-timeout", bad])
        assert exc.value.code == 2
        assert "positive number of seconds" in capsys.readouterr().err
