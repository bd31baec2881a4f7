"""offboard.link against a scripted fake vehicle on 127.0.0.1: frames, pacing, commands, bad input, tlog."""
import os
import socket
import time

os.environ["MAVLINK20"] = "1"
import numpy as np
import pytest
from pymavlink import mavutil

from models import frames
from models import quaternion as quat
from models.params import load_params
from models import px4
from offboard.link import VehicleLink, decode_odometry

PARAMS = load_params("hummingbird")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeVehicle:
    """Sends as system 1 component 1 to the link's port, reads what comes back."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)

    def heartbeat(self, armed=False, mode=0):
        base = mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (128 if armed else 0)
        self.conn.mav.heartbeat_send(2, 12, base, mode, 4)

    def odometry(self, t_us, p=(1.0, 2.0, 3.0), q=None, v=(0.5, -0.2, 0.1), w=(0.1, 0.2, 0.3), child=12):
        q = quat.from_euler(0.1, -0.2, 0.7) if q is None else np.asarray(q)
        qn = frames.q_enu_flu_to_ned_frd(q)
        vel = frames.flu_to_frd(quat.rotate_inv(q, v)) if child == 12 else frames.enu_to_ned(v)
        pn, wn = frames.enu_to_ned(p), frames.flu_to_frd(w)
        self.conn.mav.odometry_send(t_us, 1, child, *pn, list(qn), *vel, *wn, [float("nan")] * 21,
                                    [float("nan")] * 21, 0, 0, 0)
        return q

    def received(self, mtype, timeout=1.0):
        end = time.monotonic() + timeout
        out = []
        while time.monotonic() < end:
            m = self.conn.recv_match(type=mtype, blocking=True, timeout=0.05)
            if m is not None:
                out.append(m)
            elif out:
                break
        return out

    def close(self):
        self.conn.close()


@pytest.fixture
def pair(tmp_path):
    port = _free_port()
    link = VehicleLink(f"udpin:127.0.0.1:{port}", max_collective_thrust=PARAMS.max_collective_thrust,
                       tlog=str(tmp_path / "f.tlog"))
    veh = FakeVehicle(port)
    yield link, veh, tmp_path / "f.tlog"
    veh.close()
    link.close()


@pytest.mark.parametrize("child", [12, 1])
def test_odometry_frames_round_trip(pair, child):
    link, veh, _ = pair
    veh.heartbeat()
    q = veh.odometry(20_000, child=child)
    link.wait_heartbeat(2.0)
    tick, odos = link.wait_tick(1.0)
    assert tick == 20_000 and len(odos) == 1
    o = odos[0]
    assert o.t == pytest.approx(0.02)
    assert np.allclose(o.p, [1.0, 2.0, 3.0]) and np.allclose(o.v, [0.5, -0.2, 0.1], atol=1e-6)
    assert np.allclose(o.w, [0.1, 0.2, 0.3]) and abs(abs(np.dot(o.q, q)) - 1) < 1e-6


def test_pacing_waits_for_the_next_tick_and_setpoint_reaches_vehicle(pair):
    link, veh, _ = pair
    veh.heartbeat(armed=True, mode=px4.OFFBOARD.custom_mode)
    veh.odometry(20_000)
    link.wait_heartbeat(2.0)
    assert link.wait_tick(1.0)[0] == 20_000
    assert link.status.armed and link.status.mode == "OFFBOARD"
    # a sample between ticks (30 ms) is delivered but does not end the wait; 40 ms does
    veh.odometry(30_000)
    veh.odometry(40_000)
    tick, odos = link.wait_tick(1.0)
    assert tick == 40_000 and [o.t for o in odos] == pytest.approx([0.03, 0.04])
    link.send_rates(0.04, PARAMS.mass * PARAMS.gravity, [0.1, -0.2, 0.3])
    (sp,) = veh.received("SET_ATTITUDE_TARGET")[:1]
    assert sp.time_boot_ms == 40 and sp.type_mask == 128
    assert sp.thrust == pytest.approx(PARAMS.mass * PARAMS.gravity / PARAMS.max_collective_thrust, rel=1e-5)
    assert [sp.body_roll_rate, sp.body_pitch_rate, sp.body_yaw_rate] == pytest.approx([0.1, 0.2, -0.3])


def test_silence_is_a_link_error_and_timesync_keepalive_is_sent(pair):
    from offboard.link import LinkError
    link, veh, _ = pair
    veh.heartbeat()
    veh.odometry(20_000)
    link.wait_heartbeat(2.0)
    link.wait_tick(1.0)
    link.send_timesync_ack(20_000)           # the offboard side acks the tick it has seen
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="no telemetry"):
        link.wait_tick(0.5)
    assert 0.45 < time.monotonic() - t0 < 2.0
    ts = veh.received("TIMESYNC")
    # the ack, then the keep-alive nudge while waiting: it repeats the last ack (never a newer
    # tick, which would let a lockstep SITL run on)
    assert len(ts) >= 2 and all(m.tc1 == 0 and m.ts1 == 20_000 * 1000 for m in ts)


def test_malformed_packets_and_bad_values_do_not_crash(pair):
    link, veh, _ = pair
    veh.heartbeat()
    port = int(link.url.rsplit(":", 1)[1])
    raw = veh.conn.port            # from the vehicle's own address: a stranger's would be dropped unread
    raw.sendto(b"\xfd\x09garbage-not-mavlink\x00\xff" * 3, ("127.0.0.1", port))
    raw.sendto(b"", ("127.0.0.1", port))
    veh.odometry(20_000, p=(float("nan"), 0.0, 0.0))
    link.wait_heartbeat(2.0)
    tick, odos = link.wait_tick(1.0)
    assert tick == 20_000
    assert link.status.bad_packets >= 1
    assert np.isnan(odos[0].p[0])           # delivered as NaN: the estimator rejects it by value
    assert decode_odometry(type("M", (), dict(q=[1, 0, 0, 0], x=0, y=0, z=0, vx=0, vy=0, vz=0,
                                              child_frame_id=99, rollspeed=0, pitchspeed=0, yawspeed=0,
                                              time_usec=0))()) is None


def test_drop_is_seeded_and_keeps_pacing(tmp_path):
    port = _free_port()
    link = VehicleLink(f"udpin:127.0.0.1:{port}", max_collective_thrust=PARAMS.max_collective_thrust,
                       drop_telemetry=0.5, seed=3)
    veh = FakeVehicle(port)
    try:
        veh.heartbeat()
        link.wait_heartbeat(2.0)
        n = 0
        for k in range(1, 41):
            veh.odometry(k * 20_000)
            tick, odos = link.wait_tick(1.0)
            assert tick == k * 20_000               # the tick advances even when the content is lost
            n += len(odos)
        assert 8 < n < 32 and link.status.dropped == 40 - n
    finally:
        veh.close()
        link.close()


def test_tlog_holds_both_directions(pair):
    link, veh, path = pair
    veh.heartbeat()
    veh.odometry(20_000)
    link.wait_heartbeat(2.0)
    link.wait_tick(1.0)
    link.send_rates(0.02, 5.0, [0, 0, 0])
    link.send_command(400, 1.0)
    veh.odometry(40_000)
    link.wait_tick(1.0)                 # read, never followed by a send: written at close
    link.close()
    types = []
    mlog = mavutil.mavlink_connection(str(path))
    while True:
        m = mlog.recv_match()
        if m is None:
            break
        types.append(m.get_type())
    assert {"HEARTBEAT", "ODOMETRY", "SET_ATTITUDE_TARGET", "COMMAND_LONG"} <= set(types)
    # in the order of the link: what was read before a send is written before it (the records of
    # a turn's reads are written with its first send, after it has left), the last read at close
    sent = types.index("SET_ATTITUDE_TARGET")
    assert "ODOMETRY" in types[:sent] and types[-1] == "ODOMETRY" and types[-2] == "COMMAND_LONG"
    # and the standard tool reads it
    import shutil
    import subprocess
    import sys
    tool = shutil.which("mavlogdump.py")
    cmd = [tool] if tool else [sys.executable, "-m", "pymavlink.tools.mavlogdump"]
    out = subprocess.run(cmd + ["--types", "SET_ATTITUDE_TARGET", str(path)], capture_output=True, text=True,
                         timeout=60, env=dict(os.environ, MAVLINK20="1"))
    assert out.returncode == 0 and "SET_ATTITUDE_TARGET" in out.stdout, out.stderr


def _stranger(sysid: int, compid: int):
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.setblocking(False)
    return s, mavutil.mavlink.MAVLink(None, sysid, compid)


def _received(sock) -> int:
    n = 0
    while True:
        try:
            sock.recvfrom(65535)
        except BlockingIOError:
            return n
        n += 1


def test_binds_to_its_vehicle_and_sends_only_there(pair):
    """Other senders, even one posing as system 1 component 1 once the vehicle is found, are
    counted and ignored, and never hear a word from the link."""
    link, veh, _ = pair
    mv = mavutil.mavlink
    port = int(link.url.rsplit(":", 1)[1])
    other, other_enc = _stranger(200, 1)
    spoof, spoof_enc = _stranger(1, 1)
    try:
        other.sendto(mv.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3).pack(other_enc), ("127.0.0.1", port))
        link.poll()
        assert link.udp.vehicle_address is None and link.status.heartbeat_wall is None and link.udp.strangers == 1
        link.send_heartbeat()                        # nobody to send to yet: nothing leaves
        veh.heartbeat()
        link.wait_heartbeat(2.0)
        assert link.udp.vehicle_address[1] == veh.conn.port.getsockname()[1]
        armed = mv.MAVLink_heartbeat_message(2, 12, mv.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | 128, px4.OFFBOARD.custom_mode, 4, 3)
        for _ in range(5):
            spoof.sendto(armed.pack(spoof_enc), ("127.0.0.1", port))
        veh.odometry(20_000)
        tick, _odos = link.wait_tick(1.0)
        assert tick == 20_000 and not link.status.armed and link.udp.strangers == 6
        link.send_heartbeat()
        link.send_rates(0.02, 5.0, [0.0, 0.0, 0.0])
        assert {m.get_type() for m in veh.received(["HEARTBEAT", "SET_ATTITUDE_TARGET"])} == {
            "HEARTBEAT", "SET_ATTITUDE_TARGET"}
        assert _received(other) == 0 and _received(spoof) == 0
    finally:
        other.close()
        spoof.close()


def test_udpout_takes_its_vehicle_only_from_the_configured_address():
    mv = mavutil.mavlink
    vehicle, venc = _stranger(1, 1)
    spoof, senc = _stranger(1, 1)
    link = VehicleLink(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", max_collective_thrust=PARAMS.max_collective_thrust)
    here = link.udp.sock.getsockname()
    try:
        hb = mv.MAVLink_heartbeat_message(2, 12, 0, 0, 4, 3)
        spoof.sendto(hb.pack(senc), here)
        link.poll()
        assert link.udp.vehicle_address is None and link.udp.strangers == 1
        vehicle.sendto(hb.pack(venc), here)
        link.wait_heartbeat(2.0)
        assert link.udp.vehicle_address == vehicle.getsockname()
        link.send_heartbeat()
        time.sleep(0.05)
        assert _received(vehicle) == 1 and _received(spoof) == 0
    finally:
        vehicle.close()
        spoof.close()
        link.close()


def test_connection_strings_other_than_udp_are_refused():
    from offboard.link import LinkError
    for url in ("tcp:127.0.0.1:5760", "udpout:127.0.0.1:0", "udpin:127.0.0.1:x", "/dev/ttyUSB0"):
        with pytest.raises(LinkError, match="udpin:HOST:PORT"):
            VehicleLink(url, max_collective_thrust=PARAMS.max_collective_thrust)


# --- the ODOMETRY fast path (offboard.wire) against pymavlink ------------------------------------

def _reference_decode(msg):
    """decode_odometry as models.frames and models.quaternion compose it (the code before the
    float-written one): the fast one must give the same bits."""
    from offboard.estimator import Odometry
    q_wire = np.asarray(msg.q, dtype=float)
    q = frames.q_ned_frd_to_enu_flu(q_wire) if np.all(np.isfinite(q_wire)) else np.full(4, np.nan)
    vel = [msg.vx, msg.vy, msg.vz]
    if msg.child_frame_id == 12:
        v = quat.rotate(q, frames.frd_to_flu(vel)) if np.all(np.isfinite(q)) else np.full(3, np.nan)
    else:
        v = frames.ned_to_enu(vel)
    return Odometry(t=msg.time_usec * 1e-6, p=frames.ned_to_enu([msg.x, msg.y, msg.z]), q=q,
                    v=np.asarray(v, dtype=float), w=frames.frd_to_flu([msg.rollspeed, msg.pitchspeed, msg.yawspeed]))


def _encoder(sysid=1, compid=1):
    from models import mavlink_ext
    return mavlink_ext.MAVLink(None, srcSystem=sysid, srcComponent=compid)


def _odometry_frame(mav, rng, child=12, tail=(0, 0, 0), nan_q=False):
    q = quat.from_euler(*rng.uniform(-3, 3, 3))
    qn = [float("nan")] * 4 if nan_q else list(frames.q_enu_flu_to_ned_frd(q))
    cov = [float("nan")] * 21 if rng.random() < 0.5 else list(rng.normal(size=21))
    return mav.odometry_encode(int(rng.integers(0, 2**40)), 1, child, *rng.normal(0, 20, 3), qn,
                               *rng.normal(0, 8, 3), *rng.normal(0, 3, 3), cov, cov, *tail).pack(mav)


def _parser():
    from models import mavlink_ext
    p = mavlink_ext.MAVLink(None)
    p.robust_parsing = True
    return p


def _same(a, b) -> bool:
    """Bit-equal values (NaN equal to NaN, -0.0 not equal to 0.0), lists element by element."""
    if isinstance(a, (list, tuple, np.ndarray)):
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        return a.shape == b.shape and a.tobytes() == b.tobytes()
    return type(a) is type(b) and (a == b or (a != a and b != b))


ODO_FIELDS = ("time_usec", "x", "y", "z", "q", "vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed",
              "frame_id", "child_frame_id")


def test_fast_odometry_decode_matches_pymavlink_bit_for_bit():
    from offboard import wire
    rng = np.random.default_rng(7)
    mav, pm = _encoder(), _parser()
    short = 0
    for k in range(400):
        child = (12, 1)[k % 2]
        frame = _odometry_frame(mav, rng, child=child, tail=(int(rng.integers(0, 3)), 0, 0) if k % 3 else (0, 0, 0),
                                nan_q=k % 50 == 0)
        short += len(frame) < 12 + 233                     # MAVLink 2 trims trailing zero bytes
        (ref,) = pm.parse_buffer(frame)
        (fast,) = wire.parse_datagram(frame, _parser())
        assert isinstance(fast, wire.OdometryFrame)
        for f in ODO_FIELDS:
            assert _same(getattr(fast, f), getattr(ref, f)), f
        assert (fast.get_srcSystem(), fast.get_srcComponent()) == (ref.get_srcSystem(), ref.get_srcComponent())
        assert bytes(fast.get_msgbuf()) == bytes(ref.get_msgbuf())   # what the tlog writes
        a, b, c = decode_odometry(fast), decode_odometry(ref), _reference_decode(ref)
        for f in ("t", "p", "q", "v", "w"):
            assert _same(getattr(a, f), getattr(b, f)) and _same(getattr(a, f), getattr(c, f)), f
        # the filter's measurement, one array of which p, q, v, w are views (StateEstimator.update
        # takes it instead of joining them)
        assert _same(a.z, np.concatenate([c.p, c.v, c.w, c.q]))
        assert all(np.shares_memory(getattr(a, f), a.z) for f in "pqvw")
    assert short > 100


def test_estimator_takes_the_decoded_measurement_as_the_joined_one():
    """StateEstimator.update on the decoded Odometry (z given) and on the same arrays without z
    (joined there): the same outcomes, estimates and covariance, bit for bit."""
    from offboard.estimator import Odometry, build_estimator
    rng = np.random.default_rng(11)
    mav = _encoder()
    params = load_params("hummingbird")
    with_z, joined = build_estimator(params), build_estimator(params)
    t_us = 1_000_000
    for k in range(300):
        t_us += 10_000 if k % 37 else 0                      # a duplicate now and then: stale
        q = quat.from_euler(*rng.normal(0, 0.1, 3))
        frame = mav.odometry_encode(t_us, 1, 12, *rng.normal(0, 0.01, 3), list(frames.q_enu_flu_to_ned_frd(q)),
                                    *rng.normal(0, 0.01, 3), *rng.normal(0, 0.01, 3), [0.0] * 21, [0.0] * 21,
                                    0, 0, 0).pack(mav)
        (msg,) = _wire_parse(frame)
        o = decode_odometry(msg)
        plain = Odometry(o.t, o.p.copy(), o.q.copy(), o.v.copy(), o.w.copy())
        assert with_z.update(o) is joined.update(plain)
        with_z.set_input(params.mass * params.gravity, [0.1, 0.0, -0.1])
        joined.set_input(params.mass * params.gravity, [0.1, 0.0, -0.1])
    assert with_z.estimate().tobytes() == joined.estimate().tobytes()
    assert with_z.covariance_pv.tobytes() == joined.covariance_pv.tobytes()
    assert with_z.stats == joined.stats and with_z.stats.stale > 0


def _wire_parse(frame):
    from offboard import wire
    return wire.parse_datagram(frame, _parser())


def test_datagrams_give_pymavlink_messages_in_order():
    """Several frames per datagram, as the SITL sends them: ODOMETRY decoded by offboard.wire, the
    rest by pymavlink, in order; a bad ODOMETRY CRC, a signed or a truncated frame, or garbage:
    the datagram goes to pymavlink whole (BAD_DATA counted as before)."""
    from offboard import wire
    rng = np.random.default_rng(3)
    mav = _encoder()
    hb = mav.heartbeat_encode(2, 12, 0, 0, 4).pack(mav)
    ts = mav.timesync_encode(0, 123456).pack(mav)
    o1, o2 = _odometry_frame(mav, rng), _odometry_frame(mav, rng, child=1)
    good = hb + o1 + ts + o2
    bad_crc = hb + o1[:-1] + bytes([o1[-1] ^ 0xFF]) + ts
    signed = bytearray(o2)
    signed[2] |= 1                                         # says "signed": 13 bytes of signature expected
    cases = {"good": good, "bad_crc": bad_crc, "signed": bytes(signed) + bytes(13), "truncated": good[:-5],
             "garbage": b"\xfd\x09garbage-not-mavlink\x00\xff" * 3, "v1": b"\xfe" + good[1:]}
    for name, data in cases.items():
        ref = _parser().parse_buffer(data) or []
        got = wire.parse_datagram(data, _parser())
        assert [m.get_type() for m in got] == [m.get_type() for m in ref], name
        for g, r in zip(got, ref):
            if r.get_type() == "ODOMETRY":
                assert all(_same(getattr(g, f), getattr(r, f)) for f in ODO_FIELDS), name
            elif r.get_type() != "BAD_DATA":
                assert g.to_dict() == r.to_dict(), name
    fast = wire.parse_datagram(good, _parser())
    assert [type(m).__name__ for m in fast] == ["MAVLink_heartbeat_message", "OdometryFrame",
                                                "MAVLink_timesync_message", "OdometryFrame"]
    assert "BAD_DATA" in [m.get_type() for m in wire.parse_datagram(bad_crc, _parser())]


def test_fast_encoders_send_pymavlink_bytes():
    """SET_ATTITUDE_TARGET and TIMESYNC from offboard.wire: the bytes pymavlink sends, the sequence
    numbers running on, and the send callback (the tlog) seeing the same frames."""
    from offboard import wire

    class Capture:
        def __init__(self):
            self.out = []

        def write(self, buf):
            self.out.append(bytes(buf))

    def link_pair():
        from models import mavlink_ext
        out = []
        for _ in range(2):
            cap = Capture()
            mav = mavlink_ext.MAVLink(cap, srcSystem=1, srcComponent=191)
            logged = []
            mav.set_send_callback(lambda m, logged=logged: logged.append(bytes(m.get_msgbuf())))
            out.append((mav, cap, logged))
        return out

    (ref, ref_out, ref_log), (fast, fast_out, fast_log) = link_pair()
    rng = np.random.default_rng(11)
    for k in range(300):
        ms, roll, pitch, yaw = int(rng.integers(0, 2**32)), *rng.normal(0, 3, 3)
        thrust = float(rng.choice([0.0, 1.0, rng.random()]))
        if k % 7 == 0:
            roll = pitch = yaw = 0.0
        ref.set_attitude_target_send(ms, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], roll, pitch, yaw, thrust)
        wire.send_set_attitude_target(fast, ms, 1, 1, 128, [1.0, 0.0, 0.0, 0.0], roll, pitch, yaw, thrust)
        ts1 = int(rng.integers(0, 2**50)) * (k % 5 != 0)   # 0: trailing zero bytes, trimmed
        ref.timesync_send(0, ts1)
        wire.send_timesync(fast, 0, ts1)
    assert fast_out.out == ref_out.out and fast_log == ref_log and len(ref_out.out) == 600
    assert fast.seq == ref.seq and fast.total_bytes_sent == ref.total_bytes_sent
    decoded = [m.get_type() for b in fast_out.out for m in _parser().parse_buffer(b)]
    assert decoded == ["SET_ATTITUDE_TARGET", "TIMESYNC"] * 300
