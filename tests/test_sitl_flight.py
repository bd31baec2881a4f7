"""Flights against the real SITL process in lockstep: the test plays the offboard side of the
lockstep protocol (TIMESYNC acks, or SET_ATTITUDE_TARGET acks while it streams setpoints) and a
pymavlink ground station. Lockstep makes these flights deterministic and faster than real time.

Shown: TAKEOFF -> HOLD -> LAND -> auto-disarm; a MISSION flown to completion by the SITL's own
controller; OFFBOARD refused without a fresh setpoint, NaN/Inf/out-of-range setpoints rejected
and counted, the offboard-loss failsafe (hold, then land); identical truth logs for the same seed.
"""
from __future__ import annotations

import math
import os
import time

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from models import frames
from models.px4 import Cmd
from models.mission import global_item, local_item
from models.params import load_params
from offboard.mission_client import MissionClient
from processes import LockstepDriver, MavPeer, lockstep_vehicle, sitl_process
from tools.processes import free_udp_port
from sitl.truth_log import load_truth_log

HOLD = (4 << 16) | (3 << 24)
LAND = (4 << 16) | (6 << 24)
OFFBOARD = 6 << 16
ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED
P = load_params("hummingbird")
HOVER = P.mass * P.gravity / P.max_collective_thrust      # normalised hover thrust




def texts(d: LockstepDriver) -> list[str]:
    return [m.text for m in d.gcs_of("STATUSTEXT")]


def said(text: str):
    return lambda d: any(text in t for t in texts(d))


def disarmed(d: LockstepDriver) -> bool:
    """An armed heartbeat, later followed by a disarmed one."""
    hb = [bool(m.base_mode & ARMED) for m in d.gcs_of("HEARTBEAT")]
    return True in hb and not hb[-1] and hb.index(True) < len(hb) - 1


def set_param(gcs: MavPeer, name: str, value: float) -> None:
    gcs.drain()
    gcs.mav.param_set_send(1, 1, name.encode(), float(value), mav.MAV_PARAM_TYPE_REAL32)
    m = gcs.wait("PARAM_VALUE", 10, cond=lambda m: m.param_id == name)
    assert m.param_value == pytest.approx(value)


def last(d: LockstepDriver, kind: str):
    return d.gcs_of(kind)[-1]


def test_takeoff_hold_land_disarm():
    with lockstep_vehicle() as (proc, d, gcs):
        set_param(gcs, "MIS_TAKEOFF_ALT", 4.0)            # the parameter changes the flight
        assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert gcs.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
        assert d.run(20, until=said("Takeoff complete")), texts(d)
        d.gcs_messages.clear()
        d.run(3.0)
        pos = d.gcs_of("LOCAL_POSITION_NED")
        assert last(d, "HEARTBEAT").custom_mode == HOLD
        zs = [m.z for m in pos]
        assert np.mean(zs) == pytest.approx(-4.0, abs=0.2)
        drift = max(math.hypot(m.x - pos[0].x, m.y - pos[0].y) for m in pos)
        assert drift < 0.2 and max(zs) - min(zs) < 0.3
        assert {m.landed_state for m in d.gcs_of("EXTENDED_SYS_STATE")} == {mav.MAV_LANDED_STATE_IN_AIR}
        # in the air: no re-arm, no plain disarm
        assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
        assert gcs.command(mav.MAV_CMD_NAV_LAND) == 0
        assert d.run(30, until=disarmed), texts(d)
        states = [m.landed_state for m in d.gcs_of("EXTENDED_SYS_STATE")]
        assert mav.MAV_LANDED_STATE_LANDING in states and states[-1] == mav.MAV_LANDED_STATE_ON_GROUND
        assert said("Landing detected")(d) and said("Disarmed: landed")(d)
        assert abs(last(d, "LOCAL_POSITION_NED").z) < 0.1


HOME = (47.397742, 8.545594, 488.0)    # sitl/settings.toml


def _item(frame: str, seq: int, cmd: int, north: float, east: float, up: float, **kw):
    if frame == "local":
        return local_item(seq, cmd, north, east, -up, **kw)
    lat, lon, _ = frames.enu_to_geodetic((east, north, up), *HOME)
    return global_item(seq, cmd, lat, lon, up, **kw)      # relative altitude, as QGC plans


@pytest.mark.parametrize("frame", ["local", "global"])
def test_mission_flown_to_completion(frame):
    items = [
        _item(frame, 0, Cmd.NAV_TAKEOFF, 0.0, 0.0, 3.0, current=1),
        _item(frame, 1, Cmd.NAV_WAYPOINT, 8.0, 0.0, 3.0),
        _item(frame, 2, Cmd.NAV_WAYPOINT, 8.0, 6.0, 4.0, params=(1.0, 0.5, 0.0, math.nan)),
        _item(frame, 3, Cmd.NAV_LAND, 8.0, 6.0, 0.0),
    ]
    with lockstep_vehicle() as (proc, d, gcs):
        set_param(gcs, "MPC_XY_CRUISE", 3.0)
        gcs.drain()
        assert MissionClient(gcs.conn, 1, 1, timeout=0.5).upload(items) == 0
        if frame == "local":
            assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 4) == 0
            assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        else:
            assert gcs.command(mav.MAV_CMD_MISSION_START, 0, 3) == 0       # switches mode and arms
        assert d.run(90, until=disarmed, wall_timeout=120), texts(d)
        reached = [m.seq for m in d.gcs_of("MISSION_ITEM_REACHED")]
        assert reached == [0, 1, 2, 3], texts(d)
        assert last(d, "MISSION_CURRENT").mission_state == mav.MISSION_STATE_COMPLETE
        end = last(d, "LOCAL_POSITION_NED")
        assert math.hypot(end.x - 8.0, end.y - 6.0) < 0.5 and abs(end.z) < 0.1
        speeds = [math.hypot(m.vx, m.vy) for m in d.gcs_of("LOCAL_POSITION_NED")]
        assert 2.0 < max(speeds) < 3.0 * 1.15            # flew at the cruise speed it was given
        assert said("Mission finished")(d)


def test_offboard_refusal_rejection_and_loss_failsafe():
    with lockstep_vehicle() as (proc, d, gcs):
        set_param(gcs, "COM_OF_LOSS_T", 0.5)
        set_param(gcs, "COM_FAIL_ACT_T", 1.0)
        assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
        assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert gcs.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
        assert d.run(20, until=said("Takeoff complete")), texts(d)

        sent = {"good": 0, "bad": 0, "last_good_us": None}
        bad_setpoints = [(math.nan, 0.0), (math.inf, 0.0), (HOVER, math.nan), (1.7, 0.0), (HOVER, 1e5), (-0.2, 0.0)]

        def good(t_us: int) -> None:
            d.off.mav.set_attitude_target_send(t_us // 1000, 1, 1, 128, [1, 0, 0, 0], 0.0, 0.0, 0.0, HOVER)
            sent["good"] += 1
            sent["last_good_us"] = t_us

        def bad(t_us: int) -> None:
            thrust, rate = bad_setpoints[sent["bad"] % len(bad_setpoints)]
            d.off.mav.set_attitude_target_send(t_us // 1000, 1, 1, 128, [1, 0, 0, 0], rate, 0.0, 0.0, thrust)
            sent["bad"] += 1

        d.before_ack = good
        d.run(0.05)
        d.before_ack = None
        d.run(0.6)                                                     # older than COM_OF_LOSS_T now
        assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 129, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
        d.before_ack = good
        d.run(0.2)
        assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 129, 6, 0) == 0     # fresh setpoint: accepted
        d.gcs_messages.clear()
        d.run(1.5)
        assert last(d, "HEARTBEAT").custom_mode == OFFBOARD
        applied = d.gcs_of("ATTITUDE_TARGET")
        assert applied and all(m.thrust == pytest.approx(HOVER, abs=1e-6) for m in applied[-5:])
        # garbage setpoints: rejected, counted, never applied and no proof of life -> failsafe
        d.gcs_messages.clear()
        d.before_ack = bad
        assert d.run(3.0, until=said("Failsafe: offboard signal lost")), texts(d)
        t_fail = d.t_us
        assert any("Setpoint rejected" in t for t in texts(d))
        assert (t_fail - sent["last_good_us"]) / 1e6 == pytest.approx(0.5, abs=0.05)
        for m in d.gcs_of("ATTITUDE_TARGET"):
            assert math.isfinite(m.thrust) and 0.0 <= m.thrust <= 1.0 and math.isfinite(m.body_roll_rate)
        d.before_ack = None                                            # the peer goes quiet
        d.gcs_messages.clear()
        assert d.run(3.0, until=said("Failsafe: landing")), texts(d)
        hb = d.gcs_of("HEARTBEAT")                                     # during the hold (1 Hz)
        assert hb and all(m.custom_mode == HOLD and m.system_status == mav.MAV_STATE_CRITICAL for m in hb)
        assert (d.t_us - t_fail) / 1e6 == pytest.approx(1.0, abs=0.05)   # after COM_FAIL_ACT_T of hold
        assert d.run(30, until=disarmed), texts(d)
        assert last(d, "HEARTBEAT").custom_mode == LAND
        assert last(d, "HEARTBEAT").system_status == mav.MAV_STATE_STANDBY   # failsafe over once disarmed


def _flight(log, seed: int) -> None:
    """A fixed command sequence: arm, take off, an offboard segment with time-varying setpoints, land."""
    with lockstep_vehicle(seed=seed, truth_log=log) as (proc, d, gcs):
        assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
        assert gcs.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
        assert d.run(4.0)

        def wiggle(t_us: int) -> None:
            s = t_us / 1e6
            d.off.mav.set_attitude_target_send(t_us // 1000, 1, 1, 128, [1, 0, 0, 0], 0.3 * math.sin(3 * s),
                                               0.2 * math.cos(2 * s), 0.1, HOVER * 1.02)

        d.before_ack = wiggle
        d.run(0.1)
        assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == 0
        d.run(2.0)
        assert gcs.command(mav.MAV_CMD_NAV_LAND) == 0
        d.before_ack = None
        assert d.run(20, until=disarmed)
        d.run(0.5)


def test_lockstep_same_seed_same_truth_log(tmp_path):
    runs = [tmp_path / "a.npz", tmp_path / "b.npz", tmp_path / "c.npz"]
    for path, seed in zip(runs, (7, 7, 8)):
        _flight(path, seed)
    a, b, c = (load_truth_log(p) for p in runs)
    n = min(len(a["t"]), len(b["t"]))
    assert n > 1000
    assert len(a["t"]) == len(b["t"])
    for key in ("t", "x", "rotor_speed", "cmd_thrust", "cmd_rates", "mode", "armed"):
        assert np.array_equal(a[key], b[key]), key
    assert a["events"] == b["events"]
    assert any(e["text"] == "Mode: OFFBOARD" for e in a["events"])
    # another seed (other sensor noise) flies a different flight: the comparison can fail
    m = min(len(a["t"]), len(c["t"]))
    assert not np.array_equal(a["x"][:m], c["x"][:m])


def test_lockstep_timeout_runs_on_in_real_time_then_resumes():
    with lockstep_vehicle(lockstep_timeout=1.0) as (proc, d, gcs):
        assert d.run(1.0)
        frozen_at = d.t_us
        # the peer goes silent: after 1 s wall the SITL says so and time runs on by itself
        msg = gcs.wait("STATUSTEXT", 10, cond=lambda m: "Lockstep: no ack" in m.text)
        assert msg is not None
        later = gcs.wait("ODOMETRY", 10, cond=lambda m: m.time_usec > frozen_at + 300_000)
        assert later.time_usec > frozen_at
        # an ack brings lockstep back, from the vehicle's current time
        d.off.drain()
        d.off.mav.timesync_send(0, frozen_at * 1000)
        gcs.wait("STATUSTEXT", 10, cond=lambda m: "lockstep resumed" in m.text)
        # frozen again: the last ODOMETRY before the silence is the new sync instant
        last = None
        end = time.monotonic() + 5.0
        while time.monotonic() < end and (m := d.off.recv(0.3)) is not None:
            if m.get_type() == "ODOMETRY":
                last = m.time_usec
        assert last is not None and last > frozen_at
        d.t_us, d.t_ack_us, d.at_sync = last, last - d.period_us, True
        assert d.run(0.5, wall_timeout=20)           # the driver steps it again
        assert not any("no ack" in m.text for m in d.gcs_of("STATUSTEXT"))


def test_lockstep_waits_for_a_late_peer():
    po, pg = free_udp_port(), free_udp_port()
    with sitl_process(offboard_port=po, gcs_port=pg, lockstep=True, quiet=True) as proc:
        time.sleep(2.5)                              # longer than the lockstep timeout: no peer yet
        off = MavPeer(po, 1, 191)
        try:
            od = off.wait("ODOMETRY", 10)            # the keep-alive repeat finds the late peer
            assert od.time_usec == 20_000            # frozen at the first sync instant all along
            d = LockstepDriver(off)
            d.t_us, d.t_ack_us, d.at_sync = od.time_usec, 0, True
            assert d.run(1.0, wall_timeout=30)
            assert d.t_us >= 1_000_000
        finally:
            off.close()
