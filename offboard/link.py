"""The offboard process's MAVLink link to the vehicle: the only offboard module that sees NED/FRD.

What it does:
- listens (default ``udpin:0.0.0.0:14540``, PX4's offboard API convention; ``udpout:HOST:PORT``
  sends to a vehicle that listens) as system 1, component 191 (onboard computer), MAVLink 2, on
  a plain UDP socket with pymavlink's encoder and parser;
- binds to *its* vehicle: the address of the first HEARTBEAT from system 1, component 1 (with
  ``udpout:``, only from HOST:PORT) is the only address it sends to and reads from, for the life
  of the link; every other sender's datagrams are counted (``VehicleSocket.strangers``) and
  dropped unread. Nothing is sent before the vehicle is found;
- decodes ODOMETRY into :class:`offboard.estimator.Odometry` (ENU/FLU; velocity from a BODY_FRD
  or LOCAL_NED child frame), tracks the vehicle's HEARTBEAT (armed, mode), EXTENDED_SYS_STATE
  (landed state), MISSION_CURRENT (the stored plan's id and size: uploads by others), STATUSTEXT
  and COMMAND_ACK;
- sends SET_ATTITUDE_TARGET (body rates + thrust, type_mask 128), COMMAND_LONG, HEARTBEAT and
  TIMESYNC acks;
- paces the process on simulated time: :meth:`VehicleLink.wait_tick` returns when the telemetry
  has reached the next tick (``t_last + period``), which in the SITL's lockstep mode is the sync
  instant (docs/interfaces.md "Lockstep") and in real time simply the next control period;
- writes every message received and sent to a ``.tlog`` (pymavlink's format: mavlogdump, MAVProxy);
- can drop a share of the ODOMETRY packets at random, seeded (``drop_telemetry``), to test the
  estimator under loss. It is test-only: the packet's time still paces the lockstep (the SITL
  blocks at sync instants, so hiding the time would only stall it), only its content is lost.
"""
from __future__ import annotations

import ipaddress
import math
import os
import select
import socket
import struct
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported: MAVLink 2 framing
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402

from models import frames  # noqa: E402
from models import mavlink_ext  # noqa: E402
from models import px4  # noqa: E402
from models import quaternion as quat  # noqa: E402

from . import wire  # noqa: E402
from .estimator import Odometry  # noqa: E402


VEHICLE_SYSID, VEHICLE_COMPID = 1, 1
OWN_SYSID, OWN_COMPID = 1, 191                 # MAV_COMP_ID_ONBOARD_COMPUTER
MAV_FRAME_LOCAL_NED, MAV_FRAME_BODY_FRD = 1, 12
MAX_DATAGRAMS_PER_POLL = 4096   # a flood of strangers must not keep poll() from returning
DRAIN_BUDGET_S = 0.05           # wall s drain() may spend reading a backlog (or a flood) per tick
RECEIVE_BUFFER = 4 << 20        # bytes asked of the kernel (capped at net.core.rmem_max): room for a
                                # stranger's flood, so that the vehicle's datagrams behind it survive

MISSION_TRANSFER = ("MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_ACK", "MISSION_COUNT",
                    "MISSION_ITEM_INT", "MISSION_ITEM")
# Streams of the vehicle this process never reads (_handle): switched off on our link once the
# vehicle is found (SET_MESSAGE_INTERVAL -1, as MAVSDK sets its rates), so neither side encodes or
# decodes them every tick (docs/performance.md). A ground station's link keeps them.
UNREAD_STREAMS = (mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, mavlink.MAVLINK_MSG_ID_ATTITUDE,
                  mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                  mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, mavlink.MAVLINK_MSG_ID_SYS_STATUS,
                  mavlink.MAVLINK_MSG_ID_SYSTEM_TIME)


class LinkError(RuntimeError):
    """The vehicle cannot be reached or stopped talking."""


@dataclass
class VehicleStatus:
    """What the vehicle last told us about itself."""

    heartbeat_wall: float | None = None     # wall time of the last vehicle HEARTBEAT
    armed: bool = False
    custom_mode: int | None = None
    landed_state: int | None = None
    t: float | None = None                  # simulated time of the newest telemetry (s)
    t_us: int | None = None
    telemetry_wall: float | None = None     # wall time of the newest telemetry
    sim_now_us: int | None = None           # the vehicle's clock from a TIMESYNC reply
    bad_packets: int = 0
    dropped: int = 0
    odometry: int = 0
    acks: dict = field(default_factory=dict)   # command id -> (result, wall time)
    home: tuple[float, float, float] | None = None   # HOME_POSITION lat, lon (deg), alt (m AMSL)
    applied: tuple | None = field(default=None, repr=False)   # ATTITUDE_TARGET: (thrust N, rates FLU)
    # MISSION_CURRENT (with PX4's mission_id extension, models.mavlink_ext): the stored plan as the
    # vehicle announces it, (mission_id, total); None before the first one
    mission: tuple[int, int] | None = None
    mission_seq: int | None = None

    @property
    def mode(self) -> str:
        return px4.mode_name(self.custom_mode)


def decode_odometry(msg) -> Odometry | None:
    """ODOMETRY (NED/FRD) -> Odometry (ENU/FLU). None for a child frame we do not understand.

    The conversions of models.frames (q_ned_frd_to_enu_flu, ned_to_enu, frd_to_flu) and
    models.quaternion.rotate written out on floats: the same operations in the same order, so
    the same bits (tests/test_offboard_link.py), without some twenty numpy calls per packet.
    Two packets a lockstep period, on the offboard's side of it: each numpy array built here
    costs about a microsecond, so the floats become one array at the end, in the filter's
    measurement order (Odometry.z), which StateEstimator.update takes as it is."""
    qw, qx, qy, qz = msg.q
    # finite on the wire <=> finite after the rotation (|products| <= 1.5 float32 max: no overflow)
    finite = math.isfinite(qw) and math.isfinite(qx) and math.isfinite(qy) and math.isfinite(qz)
    child = msg.child_frame_id
    if child == MAV_FRAME_BODY_FRD:
        if finite:
            qt = _q_ned_frd_to_enu_flu(float(qw), float(qx), float(qy), float(qz))
            # R(q) v: numpy's product (its BLAS sums with FMA: a Python sum is not the same bits)
            v = (_rot(qt) @ np.array((float(msg.vx), -float(msg.vy), -float(msg.vz)))).tolist()   # FRD -> FLU first
        else:
            qt, v = _NAN4, _NAN4[:3]
    elif child == MAV_FRAME_LOCAL_NED:
        qt = _q_ned_frd_to_enu_flu(float(qw), float(qx), float(qy), float(qz)) if finite else _NAN4
        v = (float(msg.vy), float(msg.vx), -float(msg.vz))
    else:
        return None
    # one array in the filter's measurement order p v w q; the Odometry's p, q, v, w are its views
    z = np.array((float(msg.y), float(msg.x), -float(msg.z), *v, float(msg.rollspeed), -float(msg.pitchspeed),
                  -float(msg.yawspeed), *qt))
    return Odometry(t=msg.time_usec * 1e-6, p=z[0:3], q=z[9:13], v=z[3:6], w=z[6:9], z=z)


_S = math.sqrt(0.5)
_NAN4 = (math.nan,) * 4


def _q_ned_frd_to_enu_flu(qw: float, qx: float, qy: float, qz: float) -> tuple[float, float, float, float]:
    """models.frames.q_ned_frd_to_enu_flu: conj(q_enu_to_ned) * q * conj(q_flu_to_frd), the two
    Hamilton products of models.quaternion.q_mul term by term (zeros included: the same bits)."""
    aw, ax, ay, az = 0.0, -_S, -_S, -0.0                  # conj of (0, s, s, 0)
    bw = aw * qw - ax * qx - ay * qy - az * qz
    bx = aw * qx + ax * qw + ay * qz - az * qy
    by = aw * qy - ax * qz + ay * qw + az * qx
    bz = aw * qz + ax * qy - ay * qx + az * qw
    cw, cx, cy, cz = 0.0, -1.0, -0.0, -0.0                # conj of (0, 1, 0, 0)
    ow = bw * cw - bx * cx - by * cy - bz * cz
    ox = bw * cx + bx * cw + by * cz - bz * cy
    oy = bw * cy - bx * cz + by * cw + bz * cx
    oz = bw * cz + bx * cy - by * cx + bz * cw
    return (ow, ox, oy, oz) if ow >= 0 else (-ow, -ox, -oy, -oz)


def _rot(q) -> np.ndarray:
    """models.quaternion.rot_matrix on floats (a C-ordered 3x3, as np.array of its rows)."""
    w, x, y, z = q
    return np.array((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
                     2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
                     2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y))).reshape(3, 3)


def _parse_url(url: str) -> tuple[str, str, int]:
    """``udpin:HOST:PORT`` (or ``udp:``) listens there; ``udpout:HOST:PORT`` sends to a vehicle
    listening there. (mode, host, port); LinkError for anything else."""
    parts = url.strip().split(":")
    if len(parts) == 3 and parts[0] in ("udpin", "udp", "udpout"):
        try:
            port = int(parts[2])
        except ValueError:
            port = -1
        if 0 <= port < 65536 and (port or parts[0] != "udpout"):
            return ("udpout" if parts[0] == "udpout" else "udpin"), parts[1] or "0.0.0.0", port
    raise LinkError(f"connection {url!r}: use udpin:HOST:PORT (listen there, as for PX4's offboard port "
                    f"14540) or udpout:HOST:PORT (send to a vehicle listening there)")


def _is_vehicle_heartbeat(msg) -> bool:
    return (msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == VEHICLE_SYSID
            and msg.get_srcComponent() == VEHICLE_COMPID)


class VehicleSocket:
    """A UDP socket bound to one vehicle, with pymavlink's MAVLink 2 encoder and parser (``mav``;
    this object is the encoder's file). The vehicle is the sender of the first datagram holding a
    HEARTBEAT from system 1 component 1 (``udpout:``: only from the configured address); from
    then on it is the only address read from and sent to. Nothing is sent before it is found."""

    def __init__(self, url: str):
        mode, host, port = _parse_url(url)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
        # udpout: the vehicle listens at HOST:PORT, and only that address may be the vehicle
        self._expected: tuple[str, int] | None = None
        try:
            if mode == "udpin":
                self.sock.bind((host, port))
            else:
                self._expected = (socket.gethostbyname(host), port)
                # loopback stays loopback: an ephemeral port open to the network is nobody's wish
                self.sock.bind(("127.0.0.1" if ipaddress.ip_address(self._expected[0]).is_loopback else "0.0.0.0", 0))
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"cannot open {url!r}: {exc}; check the connection string (udpin:HOST:PORT) and that "
                            "no other process holds that port") from exc
        self.vehicle_address: tuple[str, int] | None = None
        self.strangers = 0          # datagrams from any address but the vehicle's: dropped unread
        self.send_s = 0.0           # wall seconds in sendto (quadgp bench flight)
        # the common dialect, decoding MISSION_CURRENT with its mission_id extension
        self.mav = mavlink_ext.MAVLink(self, srcSystem=OWN_SYSID, srcComponent=OWN_COMPID)
        self.mav.robust_parsing = True
        self._poller = select.poll()
        self._poller.register(self.sock, select.POLLIN)

    def recv(self) -> list | None:
        """The messages of the next datagram from the vehicle ([] for a stranger's, None when
        nothing is waiting). A partial frame at the end stays in the parser (``mav.buf_len()``)."""
        try:
            data, sender = self.sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            return None
        allowed = self.vehicle_address or self._expected
        if allowed is not None and sender != allowed:
            self.strangers += 1
            return []
        msgs = wire.parse_datagram(data, self.mav)   # the tick's messages without pymavlink's parser
        if self.vehicle_address is None:
            if not any(_is_vehicle_heartbeat(m) for m in msgs):
                self.strangers += 1
                return []
            self.vehicle_address = sender
        return msgs

    def write(self, buf: bytes) -> None:
        """Every encoded message leaves here: to the vehicle, and only to it."""
        if self.vehicle_address is None:
            return
        t0 = time.perf_counter()
        try:
            self.sock.sendto(buf, self.vehicle_address)
        except OSError:
            pass   # the vehicle gone (ICMP port unreachable) or a full buffer: its silence tells
        self.send_s += time.perf_counter() - t0   # quadgp bench flight's stage timers

    def waiting(self) -> bool:
        """Something to read (a datagram, or an error recvfrom reports), without waiting."""
        return bool(self._poller.poll(0))

    def select(self, timeout: float) -> None:
        """Wait up to timeout wall seconds for a datagram to read."""
        try:
            select.select([self.sock], [], [], max(0.0, timeout))
        except InterruptedError:
            pass

    def reset_parser(self) -> None:
        mav = self.mav
        mav.buf, mav.buf_index = bytearray(), 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def close(self) -> None:
        self.sock.close()


class VehicleLink:
    """One MAVLink connection to the vehicle. See the module docstring."""

    def __init__(self, url: str = "udpin:0.0.0.0:14540", *, max_collective_thrust: float,
                 period: float = 0.02, tlog: str | None = None, drop_telemetry: float = 0.0,
                 seed: int = 0, on_text=None):
        if not 0.0 <= drop_telemetry < 1.0:
            raise ValueError(f"drop_telemetry must be in [0, 1), got {drop_telemetry}")
        self.udp = VehicleSocket(url)
        self.mav = self.udp.mav
        self.wait_s = 0.0            # wall seconds spent in select() (quadgp bench flight)
        self.url = url
        self.max_collective_thrust = float(max_collective_thrust)
        self.period_us = int(round(period * 1e6))
        self.status = VehicleStatus()
        self._drop = float(drop_telemetry)
        self._rng = np.random.default_rng(seed)
        # the last tick: 0 at the start, as a lockstep SITL starts with t_ack = 0 (its first sync
        # instant is then the first period)
        self._tick_us: int = 0
        # the latest simulated time we acknowledged (0 at the start, as the SITL's t_ack): a
        # keep-alive must repeat exactly this, since any later time lets the SITL run on
        self._acked_us: int = 0
        self._pending: list[Odometry] = []
        self._dropped: list[Odometry] = []           # lost on purpose (drop_telemetry), for the log
        self._mission_queue: deque = deque()         # mission-protocol replies for MissionClient
        self._heartbeat_due_us = 0
        self._on_text = on_text                 # callback(t, text) for STATUSTEXT and link notes
        self._tlog = None
        self._tlog_pending: list = []           # (wall us, a datagram's messages) received, not yet in the tlog
        if tlog:
            self._tlog = open(tlog, "wb")
            self.mav.set_send_callback(self._log_sent)

    # -- output ------------------------------------------------------------------------------
    def _log(self, msg, sent: bool, usec: int | None = None) -> None:
        # tlog record: 8-byte big-endian wall-clock microseconds, then the packet (pymavlink's
        # format); the two low bits tell directions apart as MAVProxy does (0 in, 3 out)
        usec = ((int(time.time() * 1e6) if usec is None else usec) & ~3) | (3 if sent else 0)
        self._tlog.write(struct.pack(">Q", usec) + msg.get_msgbuf())

    def _log_received(self) -> None:
        """The received messages' records, stamped when their datagram was read, written before
        the next sent one (in the file's order): a lockstep turn's reads are recorded after its
        ack has left, not before it."""
        pending, self._tlog_pending = self._tlog_pending, []
        for usec, msgs in pending:
            for m in msgs:
                if m.get_type() != "BAD_DATA":
                    self._log(m, sent=False, usec=usec)

    def _log_sent(self, msg) -> None:
        if self._tlog_pending:
            self._log_received()
        self._log(msg, sent=True)

    def _t_ms(self, t: float) -> int:
        return max(0, int(round(t * 1000)))

    def send_rates(self, t: float, thrust_n: float, rates_flu) -> None:
        """SET_ATTITUDE_TARGET at simulated time t (its time_boot_ms is the lockstep ack)."""
        # frames.flu_to_frd on floats: this is the turn's last work before the SITL may run on
        r0, r1, r2 = rates_flu.tolist() if isinstance(rates_flu, np.ndarray) else [float(c) for c in rates_flu]
        thrust = min(1.0, max(0.0, frames.thrust_to_normalized(thrust_n, self.max_collective_thrust)))
        t_ms = self._t_ms(t)
        self._acked_us = max(self._acked_us, t_ms * 1000)
        wire.send_set_attitude_target(   # mav.set_attitude_target_send without the message object
            self.mav, t_ms, VEHICLE_SYSID, VEHICLE_COMPID, 128, [1.0, 0.0, 0.0, 0.0], r0, -r1, -r2, thrust)

    def send_timesync_ack(self, t_us: int) -> None:
        """TIMESYNC with tc1 = 0: acknowledges simulated time t_us (docs/interfaces.md)."""
        self._acked_us = max(self._acked_us, int(t_us))
        wire.send_timesync(self.mav, 0, int(t_us) * 1000)

    def send_keepalive(self) -> None:
        """A lockstep keep-alive: TIMESYNC repeating the time last acknowledged, so the SITL stays
        frozen (its lockstep timeout restarts). Not the current tick: before our first ack the SITL
        waits at t = P with t_ack = 0, and an ack of P would let it run on by one period, at a
        moment set by wall-clock time (how long the MPC build took) instead of simulated time."""
        wire.send_timesync(self.mav, 0, self._acked_us * 1000)

    def send_command(self, command: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.status.acks.pop(command, None)
        self.mav.command_long_send(VEHICLE_SYSID, VEHICLE_COMPID, command, 0, *p[:7])

    def stop_unread_streams(self) -> None:
        """SET_MESSAGE_INTERVAL -1 for each of UNREAD_STREAMS (their COMMAND_ACKs are not waited for)."""
        for msg_id in UNREAD_STREAMS:
            self.send_command(px4.Cmd.SET_MESSAGE_INTERVAL, msg_id, -1)

    def send_heartbeat(self) -> None:
        self.mav.heartbeat_send(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                mavlink.MAV_STATE_ACTIVE)

    def heartbeat_if_due(self, t_us: int) -> None:
        """Our HEARTBEAT at 1 Hz simulated time (a companion's proof of life to the vehicle)."""
        if t_us >= self._heartbeat_due_us:
            self.send_heartbeat()
            self._heartbeat_due_us = t_us + 1_000_000

    # -- input -------------------------------------------------------------------------------
    def poll(self) -> bool:
        """Read what is waiting, up to MAX_DATAGRAMS_PER_POLL datagrams; decoded ODOMETRY packets
        (dropped ones left out) queue up until :meth:`take_odometry` or :meth:`wait_tick` hands them
        out. True when the socket is empty now (see :meth:`drain`)."""
        errors = 0
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                msgs = self._recv_datagram()
            except (OSError, struct.error, ValueError, TypeError, IndexError) as exc:
                # a malformed datagram must not take the process down: count it and go on
                self.status.bad_packets += 1
                self.udp.reset_parser()
                errors += 1
                if errors == 1:
                    self._note(self.status.t, f"bad MAVLink data ignored: {exc}")
                if errors > 100:
                    return False
                continue
            if msgs is None:
                return True
            for msg in msgs:
                odo = self._handle(msg)
                if odo is not None:
                    self._pending.append(odo)
            if not self.udp.waiting():
                return True     # empty (poll(0): 1 us less than a recvfrom raising BlockingIOError)
        return False

    def drain(self) -> None:
        """Read until the socket is empty (within DRAIN_BUDGET_S wall seconds, so that a flood cannot
        hold us): whatever piled up while we were busy (a slow step, a loaded machine, the kernel's
        4 MB queue) is read now, and the tick is taken from the newest telemetry, never from a stale
        one at the head of a backlog."""
        end = time.monotonic() + DRAIN_BUDGET_S
        while not self.poll() and time.monotonic() < end:
            pass

    def _recv_datagram(self) -> list | None:
        """The vehicle's messages of one datagram (None when nothing is waiting; a stranger's
        datagram gives none). A UDP datagram carries whole packets, so a partial packet left at
        its end is garbage: it is dropped instead of being glued to the next datagram (which
        would corrupt a good packet)."""
        found = self.udp.vehicle_address
        msgs = self.udp.recv()
        if msgs is None:
            return None
        if self.mav.buf_len() > 0:
            self.status.bad_packets += 1
            self.udp.reset_parser()
        if found is None and self.udp.vehicle_address is not None:
            host, port = self.udp.vehicle_address
            self._note(self.status.t, f"vehicle at {host}:{port}")
        if self._tlog is not None:      # written with the next message sent (_log_received)
            self._tlog_pending.append((int(time.time() * 1e6), msgs))
        return msgs

    def select(self, timeout: float) -> None:
        t0 = time.perf_counter()
        self.udp.select(timeout)
        self.wait_s += time.perf_counter() - t0

    def _handle(self, msg) -> Odometry | None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self.status.bad_packets += 1
            return None
        if msg.get_srcSystem() != VEHICLE_SYSID or msg.get_srcComponent() != VEHICLE_COMPID:
            return None
        st = self.status
        if mtype == "ODOMETRY":
            t_us = int(msg.time_usec)
            st.telemetry_wall = time.monotonic()
            # one draw per new packet only: repeats of an instant (a frozen SITL's keep-alive, sent
            # on wall-clock time) must not shift the seeded sequence
            new = st.t_us is None or t_us > st.t_us
            dropped = bool(self._drop) and new and self._rng.random() < self._drop
            try:
                odo = decode_odometry(msg)
            except (TypeError, ValueError):
                odo = None
            if odo is None:
                st.bad_packets += 1
                return None
            if new:
                st.t_us, st.t = t_us, t_us * 1e-6
            if dropped:
                st.dropped += 1
                self._dropped.append(odo)
                return None
            st.odometry += 1
            return odo
        if mtype == "HEARTBEAT":
            st.heartbeat_wall = time.monotonic()
            st.armed = bool(msg.base_mode & px4.MAV_MODE_FLAG_SAFETY_ARMED)
            if msg.base_mode & px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
                if st.custom_mode != msg.custom_mode and st.custom_mode is not None:
                    self._note(st.t, f"vehicle mode {px4.mode_name(msg.custom_mode)}")
                st.custom_mode = int(msg.custom_mode)
        elif mtype in MISSION_TRANSFER:
            self._mission_queue.append(msg)
        elif mtype == "ATTITUDE_TARGET":
            # the command the vehicle applies (its own controller when we do not stream)
            thrust = frames.normalized_to_thrust(msg.thrust, self.max_collective_thrust)
            rates = frames.frd_to_flu([msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate])
            if math.isfinite(thrust) and np.all(np.isfinite(rates)):
                st.applied = (thrust, rates)
        elif mtype == "HOME_POSITION":
            st.home = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
        elif mtype == "MISSION_CURRENT":
            st.mission = (int(getattr(msg, "mission_id", 0)), int(msg.total))
            st.mission_seq = int(msg.seq)
        elif mtype == "EXTENDED_SYS_STATE":
            st.landed_state = int(msg.landed_state)
        elif mtype == "COMMAND_ACK":
            st.acks[int(msg.command)] = (int(msg.result), time.monotonic())
        elif mtype == "STATUSTEXT":
            self._note(st.t, f"vehicle: {msg.text}")
        elif mtype == "TIMESYNC" and msg.tc1 > 0:
            st.sim_now_us = int(msg.tc1 // 1000)
        return None

    def _note(self, t, text: str) -> None:
        if self._on_text is not None:
            self._on_text(t, text)

    # -- waiting -----------------------------------------------------------------------------
    def wait_heartbeat(self, timeout: float) -> None:
        """Block until the vehicle's HEARTBEAT (wall timeout); LinkError with advice otherwise."""
        end = time.monotonic() + timeout
        while self.status.heartbeat_wall is None:
            self.poll()
            if time.monotonic() > end:
                raise LinkError(f"no HEARTBEAT from the vehicle (system 1, component 1) on {self.url} within "
                                f"{timeout:.0f} s: is the SITL running and sending to this port?")
            self.select(0.05)

    def try_tick(self) -> int | None:
        """Non-blocking: the new tick (us) if the telemetry has reached last tick + period, else None.
        The socket is drained first: in real time the tick is the period the newest telemetry is in
        (ticks that passed while we were busy are skipped, not waited for one by one)."""
        self.drain()
        t_us = self.status.t_us
        if t_us is not None and t_us >= self._tick_us + self.period_us:
            # ticks on the grid of the period: in lockstep the SITL syncs at t_ack + P, and acks on
            # the grid keep it there whichever packet of a burst was read first (determinism)
            self._tick_us = (int(t_us) // self.period_us) * self.period_us
            return self._tick_us
        return None

    def wait_tick(self, timeout: float) -> tuple[int, list[Odometry]]:
        """Wait until the telemetry reaches the next tick (last tick + period); return (tick_us,
        the odometry received meanwhile). Raises LinkError after ``timeout`` wall seconds of silence.

        If the vehicle is blocked waiting for us but its sync telemetry went missing, a TIMESYNC
        keep-alive makes it tell us its clock (its TIMESYNC reply), and we acknowledge that.
        """
        start = time.monotonic()
        nudged = False
        while True:
            tick = self.try_tick()
            if tick is not None:
                return tick, self.take_odometry()
            st = self.status
            now = time.monotonic()
            if now - start > timeout:
                raise LinkError(f"no telemetry from the vehicle for {timeout:.1f} s")
            if not nudged and now - start > 0.3 * timeout:
                nudged = True
                self.send_keepalive()
            if st.sim_now_us is not None and st.sim_now_us > self._tick_us:
                # the vehicle's clock is ahead of what we acknowledged: let it run to there
                self.send_timesync_ack(st.sim_now_us)
                st.sim_now_us = None
            self.select(0.02)

    def take_odometry(self) -> list[Odometry]:
        got, self._pending = self._pending, []
        return got

    def take_dropped(self) -> list[Odometry]:
        got, self._dropped = self._dropped, []
        return got

    def mission_connection(self) -> "MissionConnection":
        return MissionConnection(self)

    @property
    def tick_us(self) -> int:
        return self._tick_us

    def close(self) -> None:
        try:
            self.udp.close()
        finally:
            if self._tlog is not None:
                self._log_received()
                self._tlog.close()
                self._tlog = None


class MissionConnection:
    """What offboard.mission_client.MissionClient needs of a pymavlink connection (``mav`` for
    sending, ``recv_match`` for the replies), served from this link so that every packet still goes
    through one parser, the tlog and the telemetry handling while a mission transfer runs."""

    def __init__(self, link: VehicleLink):
        self.link = link
        self.mav = link.mav

    def recv_match(self, blocking: bool = False, timeout: float | None = None, **_):
        q = self.link._mission_queue
        self.link.poll()
        if not q and blocking:
            self.link.select(timeout or 0.0)
            self.link.poll()
        return q.popleft() if q else None
