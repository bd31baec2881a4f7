"""The SITL's per-tick work done cheaply is the same work: scalar sensor and wire-state lines equal
their numpy definitions bit for bit, and the streams framed by sitl.mavframe are pymavlink's
frames byte for byte (docs/performance.md, "The SITL tick")."""
import math
import socket
import struct

import numpy as np
import pytest

from models import quaternion as quat
from models.mission import Home
from models.mavlink_ext import MissionCurrent
from models.mission import Cmd, MissionItem
from models.params import load_params
from models.px4 import HOLD, OFFBOARD
from sitl import link
from sitl.link import Endpoint, mavlink as mav, wire_state, wire_state_reference
from sitl.mission_progress import MissionProgress
from sitl.position_controller import (Limits, PositionController, Target, attitude_from_thrust_dir,
                                      attitude_from_thrust_dir_reference)
from sitl.vehicle import Vehicle
from sitl import mavframe
from sitl.mavframe import layout
from sitl.sensors import NoiseConfig, StateSensor
from sitl.telemetry import FRAMED, Snapshot, Telemetry, VehicleStatus

HOME = Home(47.397742, 8.545594, 488.0)


def _states(n: int, seed: int = 3):
    rng = np.random.default_rng(seed)
    for i in range(n):
        x = rng.standard_normal(13) * rng.uniform(0.01, 30.0)
        x[3:7] = quat.normalize(rng.standard_normal(4))
        if i % 7 == 0:
            x[3:7] = [1.0, 0.0, 0.0, 0.0] if i % 14 else -x[3:7]
        if i % 11 == 0:
            x[3:7] *= 1.001            # a slightly non-unit quaternion (the noise-free path keeps it)
        yield x.tolist() if i % 2 else x


def _snapshots(n: int):
    """(k, Snapshot) of the k-th of ``_states(n)`` at k ticks, its wire state and a status."""
    for k, x in enumerate(_states(n)):
        x = np.asarray(x)
        ws = wire_state(10_000 * k, x[0:3], x[3:7] / np.linalg.norm(x[3:7]), x[7:10], x[10:13],
                        (0.007, 0.01 * k, 0.007, 0.007), HOME)
        yield k, Snapshot(10_000 * k, ws, _status(k % 2 == 0))


@pytest.mark.parametrize("noise", [NoiseConfig(), NoiseConfig.off(), NoiseConfig(attitude=0.0),
                                   NoiseConfig(0.1, 0.8, 0.2, 0.3)], ids=["paper", "off", "no-attitude", "large"])
def test_scalar_measurement_is_the_numpy_one_bit_for_bit(noise):
    a, b = StateSensor(noise, seed=5), StateSensor(noise, seed=5)
    for i, x in enumerate(_states(5000)):
        ma, mb = a.measure(0.01 * i, x), b.measure_reference(0.01 * i, x)
        assert ma.t == mb.t and ma.sigma == mb.sigma
        for f in ("p", "q", "v", "w"):
            assert getattr(ma, f).tolist() == getattr(mb, f).tolist(), (i, f)


def test_scalar_wire_state_is_the_numpy_one_bit_for_bit():
    for i, x in enumerate(_states(5000)):
        x = np.asarray(x)
        args = (1000 * i, x[0:3], x[3:7] / np.linalg.norm(x[3:7]), x[7:10], x[10:13], (0.007, 0.007, 0.007, 0.007), HOME)
        a, b = wire_state(*args), wire_state_reference(*args)
        assert a == b, i
        assert all(type(c) is float for c in a.pos_ned + a.vel_frd + a.q_ned_frd + a.euler)


def _status(armed: bool) -> VehicleStatus:
    target = dict(time_boot_ms=1234, type_mask=128, q=[1.0, 0.0, 0.0, 0.0], body_roll_rate=0.1,
                  body_pitch_rate=-0.2, body_yaw_rate=0.3, thrust=0.55)
    return VehicleStatus(armed=armed, custom_mode=6 << 16, system_status=4, landed_state=2, healthy=armed,
                         mission_seq=3, mission_total=9, mission_state=4, mission_mode=1, target=target,
                         plan_ids=(324047151, 0, 4294967295) if armed else (0, 0, 0))


@pytest.mark.parametrize("signed, crc", [(False, "fastcrc"), (False, "python"), (True, "fastcrc")])
def test_framed_streams_are_pymavlinks_frames(signed, crc, monkeypatch):
    """Every framed stream, on a real link (UDP), over a sequence-number wrap: the bytes pymavlink
    sends for the same message (a signed link: pymavlink itself signs; crc "python": pymavlink
    without fastcrc)."""
    if crc == "python":
        monkeypatch.setattr(mavframe, "_MCRF4XX", None)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    ep = Endpoint("gcs", f"udpout:127.0.0.1:{rx.getsockname()[1]}")
    frames = []
    ref = mav.MAVLink(type("W", (), {"write": lambda self, b: frames.append(bytes(b))})(), srcSystem=1, srcComponent=1)
    if signed:
        for m in (ep.mav, ref):
            m.signing.secret_key, m.signing.sign_outgoing, m.signing.link_id = bytes(range(32)), True, 1
            m.signing.timestamp = 10**12
    ep.mav.seq = ref.seq = 250
    tel = Telemetry([ep], {}, 100, HOME)
    got = b""
    for k, snap in _snapshots(12):
        for msg_id in sorted(FRAMED):
            assert tel.send(ep, msg_id, snap)
            ref.send(layout(msg_id).message(tel._enc[msg_id](None, snap)))
        ep.flush()
        while len(got) < sum(map(len, frames)):
            got += rx.recv(65535)
    assert got == b"".join(frames) and len(frames) == 12 * len(FRAMED)
    assert ep.mav.seq == ref.seq and ep.mav.total_bytes_sent == ref.total_bytes_sent
    decoded = mav.MAVLink(None)
    if signed:
        decoded.signing.secret_key = bytes(range(32))
    msgs = decoded.parse_buffer(got)
    assert len(msgs) == len(frames) and all(m.get_type() != "BAD_DATA" for m in msgs)
    ep.close()
    rx.close()


def test_framed_encoders_match_pymavlinks_own_encoders():
    """The field tuples are the *_encode arguments: the ODOMETRY of a WireState as pymavlink builds it."""
    ws = wire_state(20_000, [1.0, 2.0, 3.0], [math.cos(0.2), 0.0, 0.0, math.sin(0.2)], [0.5, -0.5, 0.1],
                    [0.01, 0.02, 0.03], (0.007, 0.004, 0.007, 0.004), HOME)
    tel = Telemetry([], {}, 100, HOME)
    args = tel._enc[mav.MAVLINK_MSG_ID_ODOMETRY](None, Snapshot(20_000, ws, None))
    m = mav.MAVLink(None)
    ours = layout(mav.MAVLINK_MSG_ID_ODOMETRY).message(args).pack(m)
    m.seq = 0
    theirs = m.odometry_encode(*args).pack(m)
    assert ours == theirs
    msg = mav.MAVLink(None).decode(bytearray(ours))
    assert msg.x == pytest.approx(2.0) and msg.y == pytest.approx(1.0) and msg.z == pytest.approx(-3.0)
    assert msg.pose_covariance[0] == pytest.approx(0.007 ** 2) and msg.pose_covariance[15] == pytest.approx(0.004 ** 2)


def test_snapshot_status_is_built_only_when_read():
    calls = []

    def build():
        calls.append(1)
        return _status(True)

    snap = Snapshot(0, None, build)
    assert not calls
    assert snap.status.armed and snap.status.armed and len(calls) == 1


def test_fields_sent_on_every_link_are_pymavlinks_frames():
    """Telemetry.send_fields_all (MISSION_ITEM_REACHED as a mission flies) frames what broadcast of
    pymavlink's encoder sends, on each link with its own sequence number (over a wrap; seq 0: a
    payload of zeros, trimmed to one byte)."""
    links, sent = [], []
    for k in range(2):
        ep = Endpoint("gcs", "udpout:127.0.0.1:9")
        ep.mav.seq = 254 + k
        links.append(ep)
    tel = Telemetry(links, {}, 100, HOME)
    refs = []
    for ep in links:
        frames = []
        ref = mav.MAVLink(type("W", (), {"write": lambda self, b, f=frames: f.append(bytes(b))})(), srcSystem=1, srcComponent=1)
        ref.seq = ep.mav.seq
        refs.append((ref, frames))
    for seq in (0, 1, 255, 256, 65535, 404):
        tel.send_fields_all(mav.MAVLINK_MSG_ID_MISSION_ITEM_REACHED, (seq,))
        for ref, _ in refs:
            ref.send(ref.mission_item_reached_encode(seq))
    for ep, (ref, frames) in zip(links, refs):
        assert ep._out == frames and ep.mav.seq == ref.seq and ep.mav.total_bytes_sent == ref.total_bytes_sent
        sent.append(len(frames))
        ep._out.clear()
        ep.close()
    assert sent == [6, 6]


def test_a_deferred_link_sends_the_same_datagrams():
    """Endpoint(deferred=True) (the SITL's ground-station link) frames at flush what it was given:
    the datagrams of a link that frames at once, byte for byte and cut in the same places (the
    streams' payloads packed late, pymavlink's messages, a sequence wrap, the 1200-byte cut)."""
    rxs, eps = [], []
    for deferred in (False, True):
        rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        rx.bind(("127.0.0.1", 0))
        rx.settimeout(2.0)
        ep = Endpoint("gcs", f"udpout:127.0.0.1:{rx.getsockname()[1]}", deferred=deferred)
        ep.mav.seq = 200
        rxs.append(rx)
        eps.append(ep)
    assert [ep.deferred for ep in eps] == [False, True]
    tels = [Telemetry([ep], {}, 100, HOME) for ep in eps]
    tels[1].boot_unix_us = tels[0].boot_unix_us          # SYSTEM_TIME's wall clock at start
    got = [[], []]
    for k, x in enumerate(_states(30)):
        x = np.asarray(x)
        ws = wire_state(10_000 * k, x[0:3], x[3:7] / np.linalg.norm(x[3:7]), x[7:10], x[10:13],
                        (0.007, 0.01 * k, 0.007, 0.007), HOME)
        snap = Snapshot(10_000 * k, ws, _status(k % 2 == 0))
        for i, (ep, tel) in enumerate(zip(eps, tels)):
            for msg_id in sorted(FRAMED):
                tel.send(ep, msg_id, snap)
            ep.send(ep.mav.statustext_encode(6, f"tick {k}".encode()))
            tel.send_fields_all(mav.MAVLINK_MSG_ID_MISSION_ITEM_REACHED, (k,))
            if k % 3 == 0:
                ep.flush()
    for ep in eps:
        ep.flush()
    for i, rx in enumerate(rxs):
        rx.settimeout(0.2)
        try:
            while True:
                got[i].append(rx.recv(65535))
        except socket.timeout:
            pass
        rx.close()
    assert got[0] == got[1] and len(got[0]) > 10 and max(map(len, got[0])) <= 1200
    assert eps[0].mav.seq == eps[1].mav.seq and eps[0].mav.total_bytes_sent == eps[1].mav.total_bytes_sent
    for ep in eps:
        ep.close()


def test_mission_current_is_framed_with_its_plan_ids():
    """MISSION_CURRENT is framed with models.mavlink_ext's class (the plan-id extensions), the
    bytes of the MissionCurrent message the SITL sent before."""
    snap = Snapshot(0, None, _status(True))
    args = Telemetry([], {}, 100, HOME)._enc[mav.MAVLINK_MSG_ID_MISSION_CURRENT](None, snap)
    lay = layout(mav.MAVLINK_MSG_ID_MISSION_CURRENT)
    ours = lay.frame(lay.payload(args), 7, 1, 1)
    m = mav.MAVLink(None, srcSystem=1, srcComponent=1)
    m.seq = 7
    assert ours == bytes(MissionCurrent(3, 9, 4, 1, 324047151, 0, 4294967295).pack(m))


def _random_rates(rng, i):
    r = rng.standard_normal(3) * rng.uniform(0.01, 10.0)
    if i % 5 == 0:
        r[i % 3] = (math.nan, math.inf, -math.inf, -0.0, 0.0)[i % 5 // 1 % 5]
    return tuple(r.tolist()) if i % 2 else r


def test_scalar_attitude_target_fields_are_the_numpy_ones():
    rng = np.random.default_rng(8)
    for i in range(3000):
        args = (10_000 * i, float(rng.uniform(0.0, 8.0)), _random_rates(rng, i), 8.5)
        a, b = link.attitude_target_fields(*args), link.attitude_target_fields_reference(*args)
        assert [type(v) for v in a.values()] == [type(v) for v in b.values()], i
        # bit for bit, NaN and the sign of zero included
        assert repr(a) == repr(b), i


class _Store(dict):
    pass


def _vehicle_with(p, q, v, sens_fail=0.0):
    store = _Store(SIM_SENS_FAIL=sens_fail)
    veh = Vehicle.__new__(Vehicle)     # only what healthy reads: the store and the measurement
    veh.store = store
    veh.meas = None if p is None else type("M", (), {"p": p, "q": q, "v": v})()
    return veh


def test_scalar_health_is_the_numpy_one():
    rng = np.random.default_rng(9)
    bad = (math.nan, math.inf, -math.inf, 1e308, -0.0)
    for i in range(3000):
        x = rng.standard_normal(10)
        if i % 3 == 0:
            x[i % 10] = bad[i % 5]
        p, q, v = x[0:3], x[3:7], x[7:10]
        if i % 4 == 1:
            p, q, v = p.tolist(), q.tolist(), tuple(v.tolist())
        veh = _vehicle_with(p, q, v, sens_fail=float(i % 17 == 0))
        assert veh.healthy is veh.healthy_reference(), i
    veh = _vehicle_with(None, None, None)
    assert veh.healthy is veh.healthy_reference() is False


class _Missions:
    def __init__(self, items):
        self._items, self.current_seq = items, 0

    def items(self, mission_type=0):
        return self._items

    def count(self, mission_type=0):
        return len(self._items)


def _progress_case(rng, i):
    """A mission item, its stored position (NaN axes: not checked) and a vehicle position, many of
    them on the acceptance radius to the last bit or next to it."""
    radius = float(rng.choice([0.3, 0.5, 1.0, 2.0, 1e-3, 25.0]))
    e = rng.uniform(-50, 50, 3)
    if i % 6 == 0:
        e[:2] = math.nan
    if i % 9 == 0:
        e[2] = math.nan
    d = rng.standard_normal(3)
    d[np.isnan(e)] = 0.0
    n = np.linalg.norm(d)
    scale = radius * (1 + float(rng.choice([0.0, 1e-16, -1e-16, 2.2e-16, -2.2e-16, 1e-10, -1e-10, 0.3, -0.3, 5.0])))
    p = np.where(np.isnan(e), rng.uniform(-50, 50, 3), e) - d / n * scale if n > 0 else e.copy()
    if i % 50 == 0:
        p[i % 3] = math.nan
    cmd = (Cmd.NAV_WAYPOINT, Cmd.NAV_LOITER_TIME, Cmd.NAV_TAKEOFF, Cmd.NAV_LAND)[i % 4]
    item = MissionItem(seq=0, frame=1, command=int(cmd), param1=float(i % 3) * 0.5,
                       param2=radius if i % 2 else 0.0)
    return item, e, p, radius


def test_scalar_mission_progress_is_the_numpy_one():
    """MissionProgress._done on floats decides as _done_reference (numpy: its BLAS dot of the
    distance may fuse multiply-adds) over positions on the acceptance radius to the last bit."""
    rng = np.random.default_rng(10)
    agree = 0
    for i in range(20000):
        item, e, p, radius = _progress_case(rng, i)
        store = {"NAV_ACC_RAD": radius}
        progs = []
        for _ in range(2):
            prog = MissionProgress(_Missions([item]), HOME, store)
            prog._positions = [e]
            prog._at_since_us = None if i % 3 else 0
            progs.append(prog)
        veh = type("V", (), dict(mode=OFFBOARD if i % 13 else HOLD, landed=bool(i % 2), took_off=bool(i % 3),
                                 t_us=10_000 * i, meas=type("M", (), {"p": p if i % 2 else p.tolist()})()))()
        a, b = progs[0]._done(item, 0, veh), progs[1]._done_reference(item, 0, veh)
        assert a == b and type(a[0]) is type(b[0]) is bool, i
        assert progs[0]._at_since_us == progs[1]._at_since_us, i
        agree += 1
    assert agree == 20000


def test_compiled_payload_order_is_the_field_walk():
    """Layout.payload (the wire order compiled to one expression) packs what payload_reference's
    field-by-field walk packs, for every framed stream, and for field values that stop before the
    extension fields (the constructor's defaults then)."""
    tel = Telemetry([], {}, 100, HOME)
    n = 0
    for k, snap in _snapshots(40):
        for msg_id in sorted(FRAMED):
            lay, args = layout(msg_id), tel._enc[msg_id](None, snap)
            assert lay.payload(args) == lay.payload_reference(args), (msg_id, k)
            short = args[:lay._required]
            assert lay.payload(short) == lay.payload_reference(short), (msg_id, k)
            n += 1
    assert n == 40 * len(FRAMED)
    with pytest.raises(TypeError):
        layout(mav.MAVLINK_MSG_ID_ODOMETRY).payload((1, 2))


def _bits(values) -> list:
    """Floats as their bit patterns (NaN and the sign of zero included)."""
    return [struct.pack("<d", float(c)) for c in values]


def _pc_case(rng, i):
    p = rng.standard_normal(3) * rng.uniform(0.1, 80.0)
    v = rng.standard_normal(3) * rng.uniform(0.0, 12.0)
    q = quat.normalize(rng.standard_normal(4))
    if i % 9 == 0:
        q = np.array([1.0, 0.0, 0.0, 0.0]) if i % 18 else -q          # level; w < 0
    if i % 13 == 0:
        q = np.array([math.cos(0.25 * math.pi), math.sin(0.25 * math.pi), 0.0, 0.0])   # 90 deg: zeros in R e_z
    tp = p + rng.standard_normal(3) * rng.choice([0.01, 1.0, 30.0])
    if i % 5 == 0:
        tp[:2] = math.nan                 # velocity only on x, y (LAND, TAKEOFF)
    if i % 7 == 0:
        tp[2] = math.nan
    ff = rng.standard_normal(3) * (i % 3)
    if i % 97 == 0:
        p[i % 3] = math.nan               # a broken measurement: NaN through both paths
    lim = Limits(float(rng.uniform(0.5, 12.0)), float(rng.uniform(0.5, 3.0)), float(rng.uniform(0.5, 1.5)))
    return p, v, q, Target(tp, float(rng.uniform(-4, 4)), ff), lim, float(rng.choice([0.01, 0.0, 0.05]))


def test_scalar_position_controller_is_the_numpy_one_bit_for_bit():
    """PositionController.update on floats against update_reference (numpy) over flights of random
    states: thrust, rates and the carried integral the same bits (NaN, signed zeros, limits hit)."""
    params = load_params("hummingbird")
    rng = np.random.default_rng(11)
    with np.errstate(all="ignore"):
        for flight in range(40):
            a, b = PositionController(params), PositionController(params)
            for i in range(250):
                p, v, q, tg, lim, dt = _pc_case(rng, flight * 250 + i)
                ta, ra = a.update(p, v, q, tg, lim, dt)
                tb, rb = b.update_reference(p, v, q, tg, lim, dt)
                assert _bits((ta, *ra)) == _bits((tb, *rb)), (flight, i)
                assert type(ta) is float and all(type(c) is float for c in ra)
                assert _bits(a._i) == _bits(b._i), (flight, i)


def test_scalar_attitude_pieces_are_the_numpy_ones():
    params = load_params("hummingbird")
    pc = PositionController(params)
    rng = np.random.default_rng(12)
    with np.errstate(all="ignore"):
        for i in range(5000):
            q, q_d = quat.normalize(rng.standard_normal(4)), quat.normalize(rng.standard_normal(4))
            ff = float(rng.standard_normal()) * (i % 2)
            assert _bits(pc.attitude_rates(q, q_d, ff)) == _bits(pc.attitude_rates_reference(q, q_d, ff)), i
            a = rng.standard_normal(3) * rng.uniform(0.1, 30.0)
            yaw = float(rng.uniform(-4, 4))
            if i % 50 == 0:
                a = np.zeros(3)                                    # degenerate: the numpy fallback
            if i % 50 == 1:
                a = np.array([math.cos(yaw), math.sin(yaw), 0.0])  # along the heading: no y axis
            got, ref = attitude_from_thrust_dir(a, yaw), attitude_from_thrust_dir_reference(a, yaw)
            assert _bits(got) == _bits(ref), i
