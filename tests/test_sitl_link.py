"""The SITL process as a ground station sees it (pymavlink on loopback): identity, telemetry rates,
command acks, parameters, PING/TIMESYNC, the CLI, clean shutdown.

Rates are counted per *simulated* second from the message timestamps, so a slow shared machine
changes how long the test takes, not what it measures.
"""
from __future__ import annotations

import math
import re
import os
import signal
import struct
import subprocess
import sys
import time

os.environ["MAVLINK20"] = "1"

import pytest
from pymavlink.dialects.v20 import common as mav

from models import px4
from processes import MavPeer, sitl_process
from tools.processes import REPO, free_udp_port
from sitl.truth_log import load_truth_log

WAIT = 10.0
HOME = (-33.8568, 151.2153, 58.0)     # not the default home: --home must take effect


@pytest.fixture(scope="module")
def vehicle():
    po, pg = free_udp_port(), free_udp_port()
    off, gcs = MavPeer(po, 1, 191), MavPeer(pg)
    with sitl_process(offboard_port=po, gcs_port=pg, speed=3, quiet=True, home=",".join(map(str, HOME))) as proc:
        try:
            gcs.wait("HEARTBEAT", 20)
            yield proc, off, gcs
        finally:
            off.close()
            gcs.close()


def _measure(peer: MavPeer, sim_seconds: float, wall_timeout: float = 60.0):
    """Count messages per type over sim_seconds of simulated time, timed by ODOMETRY.time_usec."""
    peer.drain()
    counts: dict[str, int] = {}
    t0 = t = None
    end = time.monotonic() + wall_timeout
    while time.monotonic() < end:
        m = peer.recv(1.0)
        if m is None:
            continue
        kind = m.get_type()
        if kind == "ODOMETRY":
            t = m.time_usec
            t0 = t0 if t0 is not None else t
            if t - t0 >= sim_seconds * 1e6:
                return counts, (t - t0) / 1e6
        if t0 is not None:
            counts[kind] = counts.get(kind, 0) + 1
    raise AssertionError(f"only {(t - t0) / 1e6 if t0 else 0:.1f} s of simulated time in {wall_timeout} s")


def test_heartbeat_identity(vehicle):
    _, _, gcs = vehicle
    hb = gcs.wait("HEARTBEAT", WAIT)
    assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1
    assert hb.type == mav.MAV_TYPE_QUADROTOR and hb.autopilot == mav.MAV_AUTOPILOT_PX4
    assert hb.base_mode & mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb.custom_mode == (4 << 16) | (3 << 24)          # AUTO.LOITER (Hold) at boot
    assert hb.system_status == mav.MAV_STATE_STANDBY


def test_telemetry_rates_within_10_percent(vehicle):
    _, off, gcs = vehicle
    expected = {"HEARTBEAT": 1, "ODOMETRY": 100, "ATTITUDE_QUATERNION": 50, "LOCAL_POSITION_NED": 30,
                "GLOBAL_POSITION_INT": 10, "EXTENDED_SYS_STATE": 5, "SYS_STATUS": 5, "SYSTEM_TIME": 1,
                "MISSION_CURRENT": 1, "HOME_POSITION": 0.5}
    for peer in (gcs, off):   # both links stream
        counts, span = _measure(peer, 10.0)
        for kind, hz in expected.items():
            rate = counts.get(kind, 0) / span
            assert rate == pytest.approx(hz, rel=0.1), (peer, kind, counts.get(kind), span)


def test_set_message_interval_and_request_message(vehicle):
    _, _, gcs = vehicle
    assert gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000) == 0
    assert gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, -1) == 0
    counts, span = _measure(gcs, 5.0)
    assert counts.get("LOCAL_POSITION_NED", 0) / span == pytest.approx(10, rel=0.1)
    assert counts.get("ATTITUDE_QUATERNION", 0) == 0
    assert gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0) == 0
    assert gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 0) == 0
    assert gcs.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 1000) == mav.MAV_RESULT_DENIED
    # REQUEST_MESSAGE: AUTOPILOT_VERSION with MISSION_INT, HOME_POSITION at the configured home
    assert gcs.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    av = gcs.wait("AUTOPILOT_VERSION", WAIT)
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    assert av.capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert gcs.command(mav.MAV_CMD_GET_HOME_POSITION) == 0
    home = gcs.wait("HOME_POSITION", WAIT)
    assert (home.latitude, home.longitude, home.altitude) == (round(HOME[0] * 1e7), round(HOME[1] * 1e7), 58000)
    gp = gcs.wait("GLOBAL_POSITION_INT", WAIT)       # on the ground at home
    assert abs(gp.lat - home.latitude) < 50 and abs(gp.lon - home.longitude) < 50
    assert abs(gp.alt - 58000) < 100 and abs(gp.relative_alt) < 100


def test_commands_are_all_acked(vehicle):
    _, _, gcs = vehicle
    assert gcs.command(31999) == mav.MAV_RESULT_UNSUPPORTED                      # unknown command
    assert gcs.command(31999, use_int=True) == mav.MAV_RESULT_UNSUPPORTED
    assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 7) == mav.MAV_RESULT_DENIED   # not 0/1
    # DO_SET_MODE with the armed bit in param1 (MAVSDK sends 129): the bit is ignored
    assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 129, 4, 3) == 0
    assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 3, use_int=True) == 0
    assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 0, 4, 3) == mav.MAV_RESULT_DENIED      # no custom flag
    assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoint
    assert gcs.command(mav.MAV_CMD_MISSION_START) == mav.MAV_RESULT_TEMPORARILY_REJECTED  # no mission
    assert gcs.command(mav.MAV_CMD_DO_CHANGE_SPEED, 1, 3.0) == 0
    # DO_REPOSITION on the ground: refused (COMMAND_INT, degE7 and relative altitude)
    gcs.drain()
    gcs.mav.command_int_send(1, 1, mav.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav.MAV_CMD_DO_REPOSITION, 0, 0,
                             -1, 1, 0, math.nan, 473977420, 85455940, 5.0)
    ack = gcs.wait("COMMAND_ACK", WAIT, cond=lambda m: m.command == mav.MAV_CMD_DO_REPOSITION)
    assert ack.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
    # DO_REPOSITION as COMMAND_INT in a local frame: acked UNSUPPORTED_MAV_FRAME (9, a MAV_RESULT
    # pymavlink 2.4.50 does not know), never left unanswered
    gcs.drain()
    gcs.mav.command_int_send(1, 1, mav.MAV_FRAME_LOCAL_NED, mav.MAV_CMD_DO_REPOSITION, 0, 0, 0, 0, 0, 0, 0, 0, 5)
    ack = gcs.wait("COMMAND_ACK", WAIT, cond=lambda m: m.command == mav.MAV_CMD_DO_REPOSITION)
    assert ack.result == px4.Result.UNSUPPORTED_MAV_FRAME == 9
    # legacy SET_MODE -> TAKEOFF shows in the heartbeat, then back to HOLD
    gcs.mav.set_mode_send(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (4 << 16) | (2 << 24))
    gcs.wait("HEARTBEAT", WAIT, cond=lambda m: m.custom_mode == (4 << 16) | (2 << 24))
    assert gcs.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 3) == 0
    gcs.wait("HEARTBEAT", WAIT, cond=lambda m: m.custom_mode == (4 << 16) | (3 << 24))


def test_arming_checks_and_force(vehicle):
    _, _, gcs = vehicle
    name = b"SIM_SENS_FAIL"
    gcs.mav.param_set_send(1, 1, name, struct.unpack("<f", struct.pack("<i", 1))[0], mav.MAV_PARAM_TYPE_INT32)
    gcs.wait("PARAM_VALUE", WAIT, cond=lambda m: m.param_id == "SIM_SENS_FAIL")
    st = gcs.wait("SYS_STATUS", WAIT)
    assert not st.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
    assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == mav.MAV_RESULT_TEMPORARILY_REJECTED
    gcs.wait("STATUSTEXT", WAIT, cond=lambda m: "Arming denied" in m.text)
    assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196) == 0         # forced
    gcs.wait("HEARTBEAT", WAIT, cond=lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0) == 0
    gcs.wait("HEARTBEAT", WAIT, cond=lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    gcs.mav.param_set_send(1, 1, name, 0.0, mav.MAV_PARAM_TYPE_INT32)
    gcs.wait("PARAM_VALUE", WAIT, cond=lambda m: m.param_id == "SIM_SENS_FAIL")
    gcs.wait("SYS_STATUS", WAIT, cond=lambda m: m.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK)


def test_parameter_protocol(vehicle):
    _, _, gcs = vehicle
    gcs.mav.param_request_list_send(1, 1)
    values = {}
    count = None
    end = time.monotonic() + WAIT
    while time.monotonic() < end and (count is None or len(values) < count):
        m = gcs.recv(0.5)
        if m is not None and m.get_type() == "PARAM_VALUE":
            values[m.param_id] = m
            count = m.param_count
    assert count is not None and len(values) == count
    assert sorted(v.param_index for v in values.values()) == list(range(count))
    for name in ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MIS_TAKEOFF_ALT", "MPC_XY_VEL_MAX", "SIM_POS_NOISE"):
        assert name in values
    assert values["COM_OBL_RC_ACT"].param_type == mav.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", values["COM_OBL_RC_ACT"].param_value))[0] == 4
    # read by name and by index
    gcs.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    m = gcs.wait("PARAM_VALUE", WAIT, cond=lambda m: m.param_id == "MIS_TAKEOFF_ALT")
    assert m.param_value == pytest.approx(2.5)
    gcs.mav.param_request_read_send(1, 1, b"", values["COM_OF_LOSS_T"].param_index)
    assert gcs.wait("PARAM_VALUE", WAIT, cond=lambda m: m.param_id == "COM_OF_LOSS_T").param_value == pytest.approx(1.0)
    # set, and refuse out of range / NaN with the unchanged value
    gcs.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 7.5, mav.MAV_PARAM_TYPE_REAL32)
    assert gcs.wait("PARAM_VALUE", WAIT, cond=lambda m: m.param_id == "MPC_XY_VEL_MAX").param_value == pytest.approx(7.5)
    for bad in (1e6, math.nan):
        gcs.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", bad, mav.MAV_PARAM_TYPE_REAL32)
        assert gcs.wait("PARAM_VALUE", WAIT, cond=lambda m: m.param_id == "MPC_XY_VEL_MAX").param_value == pytest.approx(7.5)
    gcs.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 12.0, mav.MAV_PARAM_TYPE_REAL32)
    gcs.wait("PARAM_VALUE", WAIT, cond=lambda m: m.param_id == "MPC_XY_VEL_MAX")


def test_noise_parameter_changes_odometry_covariance(vehicle):
    _, _, gcs = vehicle
    gcs.mav.param_set_send(1, 1, b"SIM_POS_NOISE", 0.05, mav.MAV_PARAM_TYPE_REAL32)
    gcs.wait("PARAM_VALUE", WAIT, cond=lambda m: m.param_id == "SIM_POS_NOISE")
    od = gcs.wait("ODOMETRY", WAIT, cond=lambda m: abs(m.pose_covariance[0] - 0.05 ** 2) < 1e-6)
    assert od.frame_id == mav.MAV_FRAME_LOCAL_NED and od.child_frame_id == mav.MAV_FRAME_BODY_FRD
    gcs.mav.param_set_send(1, 1, b"SIM_POS_NOISE", 0.007, mav.MAV_PARAM_TYPE_REAL32)
    gcs.wait("PARAM_VALUE", WAIT, cond=lambda m: m.param_id == "SIM_POS_NOISE")


def test_ping_and_timesync_answered(vehicle):
    _, off, gcs = vehicle
    gcs.mav.ping_send(123456, 7, 0, 0)
    p = gcs.wait("PING", WAIT, cond=lambda m: m.seq == 7)
    assert p.time_usec == 123456 and p.target_system == 255 and p.target_component == 190
    off.drain()
    off.mav.timesync_send(0, 987654321)
    ts = off.wait("TIMESYNC", WAIT, cond=lambda m: m.ts1 == 987654321)
    od = off.wait("ODOMETRY", WAIT)
    # tc1 is the vehicle's simulated time in ns: within a second of its telemetry time
    assert abs(ts.tc1 / 1000 - od.time_usec) < 1e6


def test_ground_station_alone_takeoff_and_land_in_real_time(vehicle):
    """The default clock: no offboard peer, a ground station flies it with commands."""
    _, _, gcs = vehicle
    assert gcs.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert gcs.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan) == 0
    gcs.wait("STATUSTEXT", 60, cond=lambda m: "Takeoff complete" in m.text)
    lp = gcs.wait("LOCAL_POSITION_NED", WAIT)
    assert lp.z == pytest.approx(-2.5, abs=0.25)           # MIS_TAKEOFF_ALT
    assert gcs.command(mav.MAV_CMD_NAV_LAND) == 0
    gcs.wait("HEARTBEAT", 60, cond=lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
    es = gcs.wait("EXTENDED_SYS_STATE", WAIT)
    assert es.landed_state == mav.MAV_LANDED_STATE_ON_GROUND


def test_help_lists_every_option():
    out = subprocess.run([sys.executable, "-m", "tools.cli", "sitl", "--help"], cwd=REPO, capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 0
    for opt in ("--vehicle", "--fdm", "--noise", "--home", "--offboard", "--gcs", "--speed", "--lockstep",
                "--lockstep-timeout", "--seed", "--truth-log", "--signing-key", "--param", "--partner-timeout"):
        assert opt in out.stdout
    bad = subprocess.run([sys.executable, "-m", "sitl", "--gcs", "tcp:1.2.3.4:5"], cwd=REPO, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "udpout:HOST:PORT" in bad.stderr
    bad = subprocess.run([sys.executable, "-m", "sitl", "--partner-timeout", "0"], cwd=REPO, capture_output=True,
                         text=True, timeout=60)
    assert bad.returncode == 2 and "partner timeout" in bad.stderr


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_clean_shutdown_writes_truth_log(tmp_path, sig):
    po, pg = free_udp_port(), free_udp_port()
    gcs = MavPeer(pg)
    log = tmp_path / "truth.npz"
    try:
        with sitl_process(offboard_port=po, gcs_port=pg, speed=2, truth_log=log) as proc:
            gcs.wait("HEARTBEAT", 20)
            gcs.wait("ODOMETRY", WAIT, cond=lambda m: m.time_usec > 1_000_000)
            proc.popen.send_signal(sig)
            assert proc.popen.wait(10) == 0, proc.stderr_text()
    finally:
        gcs.close()
    d = load_truth_log(log)
    n = len(d["t"])
    assert n > 100 and d["x"].shape == (n, 13) and d["rotor_speed"].shape == (n, 4)
    assert d["cmd_rates"].shape == (n, 3) and d["mode"].shape == (n,) and d["armed"].shape == (n,)
    assert list(d["t"][:3]) == pytest.approx([0.0, 0.01, 0.02])


# -- one partner per link (in-process endpoints, docs/sitl.md "Links and partners") ------------

class _Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _peer(sysid: int = 255, compid: int = 190, key: bytes | None = None):
    """A socket on 127.0.0.1 and a MAVLink encoder speaking as sysid/compid (signed with key)."""
    import socket as _socket
    s = _socket.socket(_socket.AF_INET, _socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.settimeout(0.2)
    enc = mav.MAVLink(None, sysid, compid)
    if key is not None:
        # MAVLink signing timestamps: 10 us units since 2015-01-01 (an older one reads as a replay)
        enc.signing.secret_key, enc.signing.sign_outgoing = key, True
        enc.signing.timestamp = int((time.time() - 1420070400) * 100000)
    return s, enc


def _say(peer, to, *msgs) -> None:
    s, enc = peer
    s.sendto(b"".join(m.pack(enc) for m in msgs), to)


def _got(sock) -> int:
    """Datagrams waiting at sock (read and counted)."""
    import socket as _socket
    n = 0
    sock.setblocking(False)
    while True:
        try:
            sock.recvfrom(65535)
        except (BlockingIOError, _socket.error):
            return n
        n += 1


def _poll(ep, want: int = 0, timeout: float = 1.0) -> list:
    end = time.monotonic() + timeout
    out = ep.poll()
    while len(out) < want and time.monotonic() < end:
        time.sleep(0.01)
        out += ep.poll()
    time.sleep(0.02)
    return out + ep.poll()


GCS_HB = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3)
VEHICLE_HB = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, 0, 3)


def test_udpin_link_binds_the_first_plausible_partner_and_drops_strangers():
    from sitl.link import Endpoint
    clock = _Clock()
    ep = Endpoint("gcs", "udpin:127.0.0.1:0", partner_timeout=5.0, clock=clock)
    here = ep.sock.getsockname()
    stranger, partner, vehicle42 = _peer(200, 190), _peer(255, 190), _peer(42, 1)
    try:
        # no plausible identity: another vehicle's HEARTBEAT, a command for system 42, junk
        _say(vehicle42, here, VEHICLE_HB)
        _say(stranger, here, mav.MAVLink_command_long_message(42, 1, 400, 0, 1, 21196, 0, 0, 0, 0, 0))
        stranger[0].sendto(b"\xfd\x09junk" * 5, here)
        assert _poll(ep) == [] and ep.partner is None and ep.destination is None
        assert ep.stats.unclaimed == 2 and ep.stats.bad >= 1
        # a ground station's HEARTBEAT binds the link to its address
        _say(partner, here, GCS_HB)
        assert [m.get_type() for m in _poll(ep, 1)] == ["HEARTBEAT"]
        assert ep.partner == partner[0].getsockname() == ep.destination and ep.partner_id == (255, 190)
        # now even a plausible stranger is dropped unread, and told about once
        for _ in range(3):
            _say(stranger, here, GCS_HB, mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 21196, 0, 0, 0, 0, 0))
        assert _poll(ep) == [] and ep.stats.strangers == 3
        notes = ep.take_notes()
        assert [n[1] for n in notes if "ignored" in n[1]] == [f"gcs link: ignored stranger 127.0.0.1:{stranger[0].getsockname()[1]}"]
        ep.send(ep.mav.heartbeat_encode(2, 12, 0, 0, 3))
        ep.flush()
        time.sleep(0.05)
        assert _got(partner[0]) == 1 and _got(stranger[0]) == 0
        # the partner's silence ends the lock: then the next plausible claimant gets the link
        clock.t += 4.9
        _say(stranger, here, GCS_HB)
        assert _poll(ep) == [] and ep.partner == partner[0].getsockname()
        clock.t += 0.2
        _say(stranger, here, GCS_HB)
        assert len(_poll(ep, 1)) == 1 and ep.destination == stranger[0].getsockname()
    finally:
        for s, _ in (stranger, partner, vehicle42):
            s.close()
        ep.close()


def test_udpout_link_takes_its_partner_only_from_the_configured_address():
    from sitl.link import Endpoint
    clock = _Clock()
    companion, stranger = _peer(1, 191), _peer(1, 191)     # the stranger even poses as the companion
    ep = Endpoint("offboard", f"udpout:127.0.0.1:{companion[0].getsockname()[1]}", partner_timeout=5.0, clock=clock)
    here = ep.sock.getsockname()
    try:
        hb = mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 4)
        _say(stranger, here, hb, mav.MAVLink_timesync_message(0, 5))
        assert _poll(ep) == [] and ep.partner is None and ep.stats.strangers == 1
        ep.send(ep.mav.heartbeat_encode(2, 12, 0, 0, 3))    # unsolicited, to the configured address (PX4)
        ep.flush()
        time.sleep(0.05)
        assert _got(companion[0]) == 1 and _got(stranger[0]) == 0
        _say(companion, here, mav.MAVLink_timesync_message(0, 7))    # TIMESYNC names no target: it claims
        assert [m.get_type() for m in _poll(ep, 1)] == ["TIMESYNC"] and ep.partner == companion[0].getsockname()
        clock.t += 60.0                                         # silent for long: still only that address
        _say(stranger, here, hb)
        assert _poll(ep) == [] and ep.destination == companion[0].getsockname() and ep.stats.strangers == 2
    finally:
        companion[0].close()
        stranger[0].close()
        ep.close()


def test_with_signing_an_unsigned_heartbeat_does_not_win_a_link():
    from sitl.link import Endpoint
    key = bytes(range(32))
    ep = Endpoint("gcs", "udpin:127.0.0.1:0", signing_key=key)
    here = ep.sock.getsockname()
    plain, signed = _peer(255, 190), _peer(254, 190, key)
    try:
        _say(plain, here, GCS_HB)
        assert _poll(ep) == [] and ep.partner is None       # accepted by the parser, but it claims nothing
        _say(signed, here, GCS_HB)
        assert len(_poll(ep, 1)) == 1 and ep.partner == signed[0].getsockname()
    finally:
        plain[0].close()
        signed[0].close()
        ep.close()


def test_every_handled_command_in_every_frame_gets_one_ack(tmp_path):
    """No handler may die silently (issue #13: COMMAND_INT DO_REPOSITION in a local frame raised an
    AttributeError and got no ACK): every command the vehicle handles, plus an unknown one, as
    COMMAND_LONG with zeros and with NaNs, and as COMMAND_INT in every frame a client may use,
    gets exactly one COMMAND_ACK, and no handler raises."""
    from sitl.commands import CommandHandler
    handled = CommandHandler(None, None, None, lambda: None).commands      # the table, not a copy
    assert px4.Cmd.DO_REPOSITION in handled and px4.Cmd.COMPONENT_ARM_DISARM in handled
    # flight termination last: it cuts the motors until restart (param1 0 / NaN does not terminate)
    commands = sorted(set(handled) - {px4.Cmd.DO_FLIGHTTERMINATION}) + [31999, px4.Cmd.DO_FLIGHTTERMINATION]
    frames = (0, 1, 2, 3, 4, 5, 6, 8, 10, 11, 12)
    po, pg = free_udp_port(), free_udp_port()
    gcs = MavPeer(pg)
    acks = 0
    with sitl_process(offboard_port=po, gcs_port=pg, speed=3) as proc:     # not quiet: its stats line
        try:
            gcs.wait("HEARTBEAT", 20)
            for cmd in commands:
                sends = [lambda: gcs.mav.command_long_send(1, 1, cmd, 0, *([0.0] * 7)),
                         lambda: gcs.mav.command_long_send(1, 1, cmd, 0, *([math.nan] * 7))]
                sends += [lambda f=f: gcs.mav.command_int_send(1, 1, f, cmd, 0, 0, 0, 0, 0, 0, 0, 0, 0)
                          for f in frames]
                for send in sends:
                    gcs.drain()
                    send()
                    ack = gcs.wait("COMMAND_ACK", WAIT, cond=lambda m: m.command == cmd)
                    assert ack is not None, f"no COMMAND_ACK for command {cmd}"
                    acks += 1
                    extra = gcs.recv(0.05)            # exactly one: no second ACK for the same command
                    while extra is not None:
                        assert not (extra.get_type() == "COMMAND_ACK" and extra.command == cmd), (cmd, extra)
                        extra = gcs.recv(0.0)
            assert proc.alive(), proc.stderr_text()
        finally:
            gcs.close()
            proc.terminate()
        err = proc.stderr_text()
    assert acks == len(commands) * (2 + len(frames))
    counts = re.findall(r"(\d+) handler errors", err)
    assert counts and all(int(n) == 0 for n in counts), err[-2000:]
