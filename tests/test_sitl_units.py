"""The SITL vehicle's parts without a process: parameters, clock, stream scheduling, the wire
conversions of setpoints, the parser's robustness, and the vehicle's mode logic on the simulator."""
from __future__ import annotations

import math
import os
import random
import struct

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from models import frames, px4
from models import quaternion as quat
from models.mission import Home
from models.params import load_params
from models.px4 import HOLD, LAND, OFFBOARD, RTL, TAKEOFF
from sitl.clock import LockstepClock, RealTimeClock
from sitl.link import Endpoint, LinkError, SetpointError, decode_attitude_target, parse_connection, wire_state
from sitl.mission_protocol import MissionServer
from sitl.parameters import MAV_PARAM_TYPE_INT32, ParameterError, ParameterStore
from sitl.telemetry import StreamTable
from sitl.simulator import Simulator
from sitl.vehicle import Vehicle


class FakeWall:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_custom_mode_encoding_matches_px4():
    assert OFFBOARD.custom_mode == 393216
    assert HOLD.custom_mode == 0x03040000
    assert px4.Mode(4, 4).custom_mode == 67371008


def test_parameters_int_bytewise_and_range():
    s = ParameterStore()
    p = s.get("COM_OBL_RC_ACT")
    wire = p.wire_value()
    assert struct.unpack("<i", struct.pack("<f", wire))[0] == p.value      # bytewise on the wire
    bytewise_5 = struct.unpack("<f", struct.pack("<i", 5))[0]
    s.set_from_wire("COM_OBL_RC_ACT", bytewise_5, MAV_PARAM_TYPE_INT32)
    assert s["COM_OBL_RC_ACT"] == 5
    s.set_from_wire("COM_OBL_RC_ACT", 3.0, MAV_PARAM_TYPE_INT32)           # C-cast senders (MAVProxy)
    assert s["COM_OBL_RC_ACT"] == 3
    with pytest.raises(ParameterError):
        s.set_from_wire("COM_OBL_RC_ACT", 9.0, MAV_PARAM_TYPE_INT32)
    with pytest.raises(ParameterError):
        s.set("COM_OF_LOSS_T", 1000.0)
    with pytest.raises(ParameterError):
        s.set("COM_OF_LOSS_T", math.nan)
    assert s["COM_OF_LOSS_T"] == 1.0
    with pytest.raises(ParameterError):
        s.get("NO_SUCH")


def test_lockstep_clock_runs_to_ack_plus_period_then_falls_back():
    wall = FakeWall()
    c = LockstepClock(20_000, timeout_s=2.0, wall=wall)
    assert c.allowed_until(0) == 20_000
    assert not c.timed_out(20_000)          # no ack yet: wait for the peer indefinitely
    wall.t += 100
    assert not c.timed_out(20_000)
    c.ack(0)                                # keep-alives of a peer still starting (t = 0)...
    wall.t += 100
    assert not c.timed_out(20_000)          # ...never arm the timeout: its solver build may stall them
    c.ack(20_000)
    assert c.allowed_until(20_000) == 40_000
    c.ack(10_000)                           # stale acks never move time back
    assert c.allowed_until(20_000) == 40_000
    wall.t += 1.9
    assert not c.timed_out(40_000)
    wall.t += 0.2
    assert c.timed_out(40_000) and not c.in_lockstep
    wall.t += 0.1
    assert c.allowed_until(40_000) == 40_000 + 100_000      # real time from where it stopped
    assert c.ack(60_000, now_us=140_000) is True and c.in_lockstep
    assert c.allowed_until(140_000) == 160_000              # lockstep again, from the current time


def test_real_time_clock_speed_and_lag_cap():
    wall = FakeWall()
    c = RealTimeClock(2.0, wall=wall)
    wall.t += 0.05
    assert c.allowed_until(0) == 100_000
    assert c.wait_hint(110_000) == pytest.approx(0.005)
    wall.t += 10.0                          # a stall: no sprint through 20 s of simulated time
    assert c.allowed_until(100_000) == 300_000
    assert c.allowed_until(100_000) == 300_000


def test_stream_table_exact_average_rate():
    t = StreamTable({32: 33_333})           # 30 Hz on a 10 ms tick
    sent = sum(1 for k in range(0, 1000) if t.take_due(k * 10_000))
    assert sent == pytest.approx(300, abs=1)
    t.set_interval(32, -1, 0)
    assert not any(t.take_due(k * 10_000) for k in range(100))
    t.set_interval(32, 0, 0)                # 0 = back to the default
    assert t.interval[32] == 33_333


def test_connection_strings():
    assert parse_connection("udpout:127.0.0.1:14540").mode == "udpout"
    assert parse_connection("udp:127.0.0.1:14550").mode == "udpin"
    for bad in ("tcp:127.0.0.1:5760", "udpout:127.0.0.1", "udpout:h:99999", "serial:/dev/ttyS0"):
        with pytest.raises(LinkError):
            parse_connection(bad)


def _sat(**kw):
    m = mav.MAVLink_set_attitude_target_message(0, 1, 1, 128, [0, 0, 0, 0], 0.1, -0.2, 0.3, 0.5)
    for k, v in kw.items():
        setattr(m, k, v)
    return m


def test_setpoint_decoding_converts_frd_and_rejects_garbage():
    sp = decode_attitude_target(_sat(), 24.0)
    assert sp.thrust_n == pytest.approx(12.0)
    assert sp.rates_flu == pytest.approx((0.1, 0.2, -0.3))
    for bad in (dict(thrust=math.nan), dict(thrust=1.5), dict(thrust=-0.1), dict(body_roll_rate=math.inf),
                dict(body_pitch_rate=math.nan), dict(body_yaw_rate=1e6), dict(type_mask=128 | 1),
                dict(type_mask=64 | 128)):
        with pytest.raises(SetpointError):
            decode_attitude_target(_sat(**bad), 24.0)
    # attitude setpoint: q NED->FRD of level, heading north = internal yaw +90 deg about z
    att = decode_attitude_target(_sat(type_mask=7, q=[1.0, 0.0, 0.0, 0.0]), 24.0)
    assert abs(quat.to_euler(att.q_enu_flu)[2]) == pytest.approx(math.pi / 2)
    with pytest.raises(SetpointError):
        decode_attitude_target(_sat(type_mask=7, q=[math.nan, 0, 0, 0]), 24.0)


def test_wire_state_is_ned_frd():
    q = quat.from_euler(0.0, 0.0, math.pi / 2)        # facing north (internal yaw 90 deg)
    ws = wire_state(1_000_000, np.array([1.0, 2.0, 3.0]), q, np.array([0.0, 1.0, 0.0]), np.array([0.1, 0.2, 0.3]),
                    (0.0, 0.0, 0.0, 0.0), Home(47.0, 8.0, 400.0))
    assert ws.pos_ned == pytest.approx((2.0, 1.0, -3.0))
    assert ws.vel_ned == pytest.approx((1.0, 0.0, 0.0))
    assert ws.vel_frd == pytest.approx((1.0, 0.0, 0.0), abs=1e-12)   # flying forward
    assert ws.euler[2] == pytest.approx(0.0, abs=1e-12)              # heading north = yaw 0 on the wire
    assert ws.rates_frd == pytest.approx((0.1, -0.2, -0.3))
    assert ws.relative_alt_mm == 3000


def test_parser_survives_garbage_datagrams():
    ep = Endpoint("gcs", "udpin:127.0.0.1:0")
    try:
        rng = random.Random(1)
        good = mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3).pack(mav.MAVLink(None, 255, 190))
        for i in range(3000):
            k = i % 4
            if k == 0:
                data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300)))
            elif k == 1:
                data = good[: rng.randrange(1, len(good))]
            elif k == 2:
                b = bytearray(good)
                b[-1] ^= 0xFF
                data = bytes(b)
            else:
                data = bytes([0xFD]) + bytes(rng.randrange(256) for _ in range(rng.randrange(0, 40)))
            ep._parse(data)
        assert [m.get_type() for m in ep._parse(good)] == ["HEARTBEAT"]   # the parser is not wedged
        assert ep.stats.bad > 1000
    finally:
        ep.close()


# -- the vehicle on the simulator, no links ---------------------------------------------------------

class Rig:
    def __init__(self, wind=None, **params):
        self.p = load_params("hummingbird")
        self.sim = Simulator(self.p, noise="paper", seed=1, wind=wind)
        self.store = ParameterStore()
        for k, v in params.items():
            self.store.set(k, v)
        self.missions = MissionServer()
        self.v = Vehicle(self.p, self.store, self.missions, Home(47.0, 8.0, 400.0))
        self.t_us = 0
        self.step(0.1)

    def step(self, seconds: float) -> None:
        for _ in range(int(round(seconds * 100))):
            ms = self.sim.advance(0.01)
            self.t_us += 10_000
            out = self.v.update(self.t_us, ms[-1], self.sim.on_ground)
            if out.motors_on:
                self.sim.set_rate_command(out.thrust, out.rates)
            else:
                self.sim.set_rotor_command([0.0] * 4)

    def texts(self) -> list[str]:
        return [e.text for e in self.v.events]


def test_vehicle_takeoff_hold_land_disarm():
    r = Rig(MIS_TAKEOFF_ALT=3.0)
    assert r.v.arm()[0] == mav.MAV_RESULT_ACCEPTED
    r.v.takeoff()
    r.step(6.0)
    assert r.v.mode == HOLD and "Takeoff complete: holding" in r.texts()
    z = r.sim.x[2]
    assert z == pytest.approx(3.0, abs=0.2)
    assert r.v.disarm()[0] == mav.MAV_RESULT_TEMPORARILY_REJECTED      # not in the air
    r.v.land()
    r.step(9.0)
    assert r.v.mode == LAND and not r.v.armed and r.sim.on_ground
    assert "Disarmed: landed" in r.texts()


def test_vehicle_refuses_offboard_and_arming_without_reason():
    r = Rig(SIM_SENS_FAIL=1)
    assert r.v.arm()[0] == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert r.v.arm(force=True)[0] == mav.MAV_RESULT_ACCEPTED
    assert r.v.set_mode(6, 0)[0] == mav.MAV_RESULT_TEMPORARILY_REJECTED
    assert r.v.set_mode(2, 0)[0] == mav.MAV_RESULT_TEMPORARILY_REJECTED   # ALTCTL: no sticks in a SITL
    assert r.v.set_mode(4, 9)[0] == mav.MAV_RESULT_DENIED
    assert r.v.mode == HOLD
    assert r.v.set_mode(4, 2)[0] == mav.MAV_RESULT_ACCEPTED and r.v.mode == TAKEOFF


def _airborne(rig: Rig, alt: float = 3.0) -> None:
    rig.store.set("MIS_TAKEOFF_ALT", alt)
    assert rig.v.arm()[0] == mav.MAV_RESULT_ACCEPTED
    rig.v.takeoff()
    rig.step(5.0)
    assert rig.v.mode == HOLD


def _offboard_then_lose(rig: Rig) -> None:
    from sitl.link import RateSetpoint
    hover = rig.p.mass * rig.p.gravity
    rig.v.offboard_setpoint(RateSetpoint(hover, (0.0, 0.0, 0.0), None))
    assert rig.v.set_mode(6, 0)[0] == mav.MAV_RESULT_ACCEPTED
    rig.step(rig.store["COM_OF_LOSS_T"] + 0.05)      # no more setpoints


@pytest.mark.parametrize("action,expect", [(5, "hold"), (4, "land"), (7, "disarm"), (3, "rtl")])
def test_offboard_loss_action_follows_com_obl_rc_act(action, expect):
    r = Rig(COM_OBL_RC_ACT=action, COM_FAIL_ACT_T=0.5, COM_OF_LOSS_T=0.3, RTL_RETURN_ALT=3.0)
    _airborne(r)
    _offboard_then_lose(r)
    assert r.v.mode == HOLD and "Failsafe: offboard signal lost, holding" in r.texts()
    r.step(0.6)
    modes = {"hold": HOLD, "land": LAND, "rtl": RTL}
    if expect == "disarm":
        assert not r.v.armed
    else:
        assert r.v.armed and r.v.mode == modes[expect]


def test_rtl_returns_home_and_lands():
    r = Rig(RTL_RETURN_ALT=4.0, MPC_XY_CRUISE=4.0)
    _airborne(r)
    from sitl.position_controller import Target
    r.v.nav.hold = Target(np.array([10.0, -6.0, 3.0]), 0.0)   # fly away in HOLD
    r.step(8.0)
    assert np.linalg.norm(r.sim.x[:2] - [10.0, -6.0]) < 0.5
    r.v.rtl()
    r.step(20.0)
    assert np.linalg.norm(r.sim.x[:2]) < 0.5 and r.sim.on_ground and not r.v.armed


def test_offboard_attitude_setpoint_tilts_the_vehicle():
    from sitl.link import RateSetpoint
    r = Rig()
    _airborne(r)
    q_d = quat.from_euler(0.2, 0.0, quat.to_euler(r.sim.x[3:7])[2])   # roll 0.2 rad, same heading
    hover = r.p.mass * r.p.gravity / math.cos(0.2)
    for _ in range(100):
        r.v.offboard_setpoint(RateSetpoint(hover, None, tuple(q_d), 0.0))
        if r.v.mode != OFFBOARD:
            assert r.v.set_mode(6, 0)[0] == mav.MAV_RESULT_ACCEPTED
        r.step(0.01)
    assert quat.to_euler(r.sim.x[3:7])[0] == pytest.approx(0.2, abs=0.03)


def test_reposition_moves_the_hold_point():
    from sitl.link import reposition_target_enu
    r = Rig()
    _airborne(r)
    lat, lon, _ = frames.enu_to_geodetic((5.0, -4.0, 0.0), 47.0, 8.0, 400.0)
    target = reposition_target_enu(lat, lon, 4.0, True, r.v.home)
    assert target == pytest.approx([5.0, -4.0, 4.0], abs=1e-6)
    assert r.v.reposition(target)[0] == mav.MAV_RESULT_ACCEPTED
    r.step(8.0)
    assert r.sim.x[:3] == pytest.approx([5.0, -4.0, 4.0], abs=0.25)
    r.v.land()
    r.step(12.0)
    assert r.v.reposition(target)[0] == mav.MAV_RESULT_TEMPORARILY_REJECTED   # on the ground


def test_takeoff_altitude_given_before_arming_is_kept():
    r = Rig()
    assert r.v.takeoff(400.0 + 3.5)[0] == mav.MAV_RESULT_ACCEPTED      # AMSL, home at 400 m
    assert r.v.mode == TAKEOFF and not r.v.armed
    r.step(1.0)
    assert r.sim.on_ground                                               # waits for arming
    assert r.v.arm()[0] == mav.MAV_RESULT_ACCEPTED
    r.step(6.0)
    assert r.v.mode == HOLD and r.sim.x[2] == pytest.approx(3.5, abs=0.2)


def test_hold_stays_put_in_steady_wind():
    from sitl.wind import WindConfig
    r = Rig(wind=WindConfig(mean=(4.0, -2.0, 0.0)))
    _airborne(r)
    target = r.v.nav.hold.p.copy()
    r.step(10.0)
    assert np.linalg.norm(r.sim.x[:3] - target) < 0.1      # the integral takes the drag out


def test_truth_log_round_trip_across_blocks(tmp_path):
    from types import SimpleNamespace
    from sitl.truth_log import BLOCK_ROWS, TruthLog, load_truth_log
    log = TruthLog(tmp_path / "t.npz", every_ticks=2)
    n_ticks = 2 * BLOCK_ROWS + 11
    for k in range(n_ticks):
        truth = SimpleNamespace(x=np.full(13, float(k)), rotor_speed=np.full(4, -float(k)))
        log.tick(k * 0.01, truth, 0.5 * k, (k, -k, 2 * k), (OFFBOARD if k % 3 else HOLD).custom_mode, k % 2 == 0)
    log.event(0.5, "Armed")
    d = load_truth_log(log.save({"seed": 3}))
    kept = np.arange(0, n_ticks, 2)
    assert len(d["t"]) == len(kept) == len(log)
    assert np.array_equal(d["x"][:, 5], kept.astype(float)) and np.array_equal(d["rotor_speed"][:, 0], -kept)
    assert np.array_equal(d["cmd_rates"][:, 2], 2.0 * kept) and d["armed"].all()
    assert d["mode"].dtype == np.uint32 and d["mode"][1] == OFFBOARD.custom_mode
    assert d["events"] == [{"t": 0.5, "text": "Armed"}] and d["meta"]["seed"] == 3
    with pytest.raises(ValueError):
        TruthLog(tmp_path / "t.csv")
