"""The SITL's MAVLink endpoints, and the one place in sitl/ where frames convert (via models.frames).

An endpoint is a UDP socket with its own MAVLink 2 encoder/parser (sequence numbers, signing),
bound to one partner (docs/sitl.md "Links and partners"):
- ``udpout:HOST:PORT`` sends to HOST:PORT unsolicited, as PX4 SITL does, and its partner is
  whoever answers *from* HOST:PORT; datagrams from any other address are strangers;
- ``udpin:HOST:PORT`` (or ``udp:``) binds HOST:PORT; its partner is the first address that
  claims the link, and replies go there.
A datagram claims the link when it holds a MAVLink message with a plausible partner identity
(:meth:`Endpoint.claims`); the lock holds until the partner has been silent for
``partner_timeout`` wall seconds. While it holds, other addresses' datagrams are counted and
dropped unread: never parsed, never answered. Sockets bind to loopback unless the connection
string names another address.

Every datagram is parsed on its own and every failure is caught and counted: a malformed packet
can cost the SITL a few microseconds, never its loop. Inside sitl/ everything is ENU/FLU; the
helpers at the bottom turn measurements into wire (NED/FRD) values and wire setpoints and
DO_REPOSITION points back into internal ones (mission item positions and headings convert in
models.mission and models.frames).
"""
from __future__ import annotations

import ipaddress
import math
import os
import socket
import time
from dataclasses import dataclass, field

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402  (after MAVLINK20)

from models import frames  # noqa: E402
from models import mavdecode  # noqa: E402
from models import quaternion as quat  # noqa: E402
from models.mission import Home  # noqa: E402
from models.px4 import Severity  # noqa: E402

from .mavframe import Layout  # noqa: E402

SYSID, COMPID = 1, 1
MAX_DATAGRAMS_PER_POLL = 256   # bound the work per loop so a flood cannot starve the simulation
MAX_DATAGRAM = 1200            # bytes of frames per UDP datagram (below any loopback/LAN MTU)
RECEIVE_BUFFER = 4 << 20       # bytes asked of the kernel (capped at net.core.rmem_max): room for a
                               # stranger's flood, so that the partner's datagrams behind it survive
PARTNER_TIMEOUT_S = 5.0        # default silence (wall s) after which a partner's lock lapses
AUTOPILOT_COMPID = 1           # MAV_COMP_ID_AUTOPILOT1: a vehicle, never a ground station or companion
# HEARTBEAT types that may claim each link: the ground station's link takes a ground station; the
# offboard (API) link also a companion computer (MAVSDK on it says GCS, quadgp's offboard process
# and MAVSDK's companion mode say ONBOARD_CONTROLLER)
PARTNER_TYPES = {"gcs": (mavlink.MAV_TYPE_GCS,),
                 "offboard": (mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_ONBOARD_CONTROLLER)}


_DECODER = mavdecode.FrameDecoder(mavdecode.SITL_IDS)


class LinkError(ValueError):
    """A connection string the SITL cannot use."""


@dataclass(frozen=True)
class Address:
    mode: str          # "udpout" | "udpin"
    host: str
    port: int


def parse_connection(text: str) -> Address:
    """pymavlink-style ``udpout:HOST:PORT`` / ``udpin:HOST:PORT`` / ``udp:HOST:PORT``."""
    parts = text.strip().split(":")
    if len(parts) != 3 or parts[0] not in ("udpout", "udpin", "udp"):
        raise LinkError(f"connection {text!r}: use udpout:HOST:PORT (send there; the partner "
                        f"answers from there) or udpin:HOST:PORT (listen there)")
    mode, host, port_text = parts
    try:
        port = int(port_text)
        mode = "udpin" if mode == "udp" else mode
        # udpin:HOST:0 lets the OS pick the port (tests); a destination needs a real one
        if not (0 if mode == "udpin" else 1) <= port < 65536:
            raise ValueError
    except ValueError:
        raise LinkError(f"connection {text!r}: port {port_text!r} is not a number in 1..65535") from None
    return Address(mode, host or "127.0.0.1", port)


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(socket.gethostbyname(host)).is_loopback
    except (OSError, ValueError):
        return False


class _Writer:
    """The file object pymavlink's encoder writes packed frames to."""

    def __init__(self, endpoint: "Endpoint"):
        self._ep = endpoint

    def write(self, buf: bytes) -> None:
        self._ep._queue(buf)


@dataclass
class LinkStats:
    datagrams: int = 0
    messages: int = 0
    bad: int = 0            # undecodable: bad prefix, CRC, length, truncated
    unknown: int = 0        # valid framing, message id this dialect does not know
    rejected_unsigned: int = 0
    send_errors: int = 0
    strangers: int = 0      # datagrams from an address that is not (and may not become) the partner
    unclaimed: int = 0      # valid messages of datagrams that did not claim a free link: dropped
    extra: dict = field(default_factory=dict)


class Endpoint:
    """``deferred``: messages are kept as given and framed (sequence numbers, CRC; a framed
    stream's payload packed) at the next ``flush``, in the order given, so the same bytes leave.
    The SITL defers its ground-station link: flushed after the offboard link, its encoding then
    runs while the lockstep peer takes its turn instead of before the sync's frames leave."""

    def __init__(self, name: str, connection: str, signing_key: bytes | None = None,
                 partner_timeout: float = PARTNER_TIMEOUT_S, clock=time.monotonic, deferred: bool = False):
        self.name = name
        self.address = parse_connection(connection)
        a = self.address
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
        # udpout: the configured destination, the only address a partner may answer from
        self.configured: tuple[str, int] | None = None
        try:
            if a.mode == "udpin":
                self.sock.bind((a.host, a.port))
            else:
                # "bound to loopback unless the user asks otherwise": a non-loopback destination is
                # the user asking for the network
                self.sock.bind(("127.0.0.1" if _is_loopback(a.host) else "0.0.0.0", 0))
                self.configured = (socket.gethostbyname(a.host), a.port)
        except OSError as exc:
            self.sock.close()
            raise LinkError(f"{name} link {connection!r}: {exc}; pick another port or address") from exc
        self.destination: tuple[str, int] | None = self.configured   # udpin: nobody until claimed
        self.partner: tuple[str, int] | None = None
        self.partner_id: tuple[int, int] | None = None      # (system, component) that claimed it
        self.partner_timeout = float(partner_timeout)
        self._clock = clock
        self._heard = -math.inf                 # wall time of the partner's latest valid message
        self._stranger_told = False
        self.notes: list[tuple[int, str]] = []  # (severity, text) for the vehicle to announce
        self._out: list[bytes] = []
        self._out_len = 0
        self.mav = mavlink.MAVLink(_Writer(self), srcSystem=SYSID, srcComponent=COMPID)
        self.mav.robust_parsing = True
        self.stats = LinkStats()
        self.signed = signing_key is not None
        if signing_key is not None:
            self._setup_signing(signing_key)
        # (message object, None) or (layout, payload or None, args) to frame at the next flush;
        # None: framed at once (a signed link too: its signatures read the moment's timestamp)
        self._later: list | None = [] if deferred and not self.signed else None

    # -- signing -----------------------------------------------------------------------------
    def _setup_signing(self, key: bytes) -> None:
        s = self.mav.signing
        s.secret_key = key
        s.sign_outgoing = True
        s.link_id = 0 if self.name == "offboard" else 1
        # MAVLink signing timestamps: 10 us units since 2015-01-01
        s.timestamp = int((time.time() - 1420070400) * 100000)
        # Only HEARTBEAT may come unsigned (it commands nothing); everything else is dropped.
        s.allow_unsigned_callback = lambda _mav, msg_id: msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT

    # -- I/O ---------------------------------------------------------------------------------
    def fileno(self) -> int:
        return self.sock.fileno()

    def _queue(self, buf: bytes) -> None:
        self._out.append(buf)
        self._out_len += len(buf)
        if self._out_len >= MAX_DATAGRAM:
            self.flush()

    def flush(self) -> None:
        """Send what is queued, several frames per datagram as PX4 does: a send costs far more
        than its bytes on a loaded machine, and every MAVLink parser takes a datagram of frames."""
        if self._later:
            self._frame_later()
        if not self._out:
            return
        chunk: list[bytes] = []
        size = 0
        for buf in self._out:
            if chunk and size + len(buf) > MAX_DATAGRAM:
                self._sendto(b"".join(chunk))
                chunk, size = [], 0
            chunk.append(buf)
            size += len(buf)
        self._sendto(b"".join(chunk))
        self._out.clear()
        self._out_len = 0

    def _sendto(self, data: bytes) -> None:
        if self.destination is None:
            return  # udpin before anyone talked: nobody to send to
        try:
            self.sock.sendto(data, self.destination)
        except OSError:
            # nobody listening (ICMP port unreachable) or a full buffer: telemetry is best effort
            self.stats.send_errors += 1

    @property
    def deferred(self) -> bool:
        return self._later is not None

    def _frame_later(self) -> None:
        """Frame what a deferred link was given, in order (``flush``)."""
        later, self._later = self._later, None      # framing queues at once, auto-flush included
        try:
            for what, payload, *args in later:
                if args:
                    self.send_payload(what, payload if payload is not None else what.payload(args[0]), args[0])
                else:
                    self.mav.send(what)
        finally:
            later.clear()
            self._later = later

    def send(self, msg) -> None:
        """Queue a message; it leaves with the next flush() (the main loop flushes every pass)."""
        if self._later is not None:
            self._later.append((msg, None))
            return
        self.mav.send(msg)

    def send_payload(self, layout: Layout, payload: bytes | None, args) -> None:
        """Queue a message given as its packed payload (sitl.mavframe; ``args`` its field values,
        for a link pymavlink must sign; payload None: to be packed from them): the same frame as
        ``send`` of the message, built directly, with this link's sequence number and counters."""
        if self._later is not None:
            self._later.append((layout, payload, args))
            return
        if payload is None:
            payload = layout.payload(args)
        mav = self.mav
        if mav.signing.sign_outgoing or mav.send_callback is not None:
            mav.send(layout.message(args))
            return
        buf = layout.frame(payload, mav.seq, mav.srcSystem, mav.srcComponent)
        self._queue(buf)
        mav.seq = (mav.seq + 1) % 256
        mav.total_packets_sent += 1
        mav.total_bytes_sent += len(buf)

    def poll(self) -> list:
        """Read the pending datagrams; return the partner's valid, known messages in arrival order."""
        out = []
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, sender = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                # e.g. ECONNREFUSED reported for an earlier send: not a received packet
                self.stats.send_errors += 1
                continue
            self.stats.datagrams += 1
            bound = self.bound()
            stranger = sender != self.partner if bound else not self._may_claim(sender)
            if stranger:
                # a stranger: counted, never parsed (so it costs no parser state and commands
                # nothing) and never answered
                self.stats.strangers += 1
                self._tell_stranger(sender)
                continue
            msgs = self._parse(data)
            if not bound:
                if not any(self.claims(m) for m in msgs):
                    self.stats.unclaimed += len(msgs)
                    continue
                self._bind(sender, msgs)
            if msgs:
                self._heard = self._clock()
                out.extend(msgs)
        return out

    # -- the partner -------------------------------------------------------------------------
    def bound(self) -> bool:
        """True while a partner holds the link (it spoke within partner_timeout)."""
        return self.partner is not None and self._clock() - self._heard < self.partner_timeout

    def _may_claim(self, sender: tuple[str, int]) -> bool:
        # udpout: the user named the partner's address; udpin: whoever claims first
        return self.configured is None or sender == self.configured

    def claims(self, msg) -> bool:
        """Whether a message may bind a free link to its sender: a plausible partner identity.
        A vehicle's autopilot component (another vehicle, or our own frames looped back) is
        nobody's partner; with signing, only a signed message counts (HEARTBEAT is accepted
        unsigned, but it commands nothing and must not win a link either); a HEARTBEAT claims
        only with a partner type for this link; any other message claims if it is for us (its
        target system is ours or broadcast, or it names no target, as TIMESYNC)."""
        if msg.get_srcComponent() == AUTOPILOT_COMPID:
            return False
        if self.signed and not getattr(msg, "_signed", False):
            return False
        if msg.get_type() == "HEARTBEAT":
            return msg.type in PARTNER_TYPES.get(self.name, PARTNER_TYPES["gcs"])
        return getattr(msg, "target_system", 0) in (0, SYSID)

    def _bind(self, sender: tuple[str, int], msgs: list) -> None:
        first = next(m for m in msgs if self.claims(m))
        ident = (first.get_srcSystem(), first.get_srcComponent())
        if sender != self.partner or ident != self.partner_id:
            # a new partner (not the same one speaking again after a pause): say so, and tell
            # about the next stranger again. STATUSTEXT holds 50 characters:
            # "offboard link: partner 127.0.0.1:14540 (1/191)"
            self.notes.append((Severity.INFO, f"{self.name} link: partner {sender[0]}:{sender[1]} "
                                              f"({ident[0]}/{ident[1]})"))
            self._stranger_told = False
        self.partner, self.partner_id, self.destination = sender, ident, sender

    def _tell_stranger(self, sender: tuple[str, int]) -> None:
        if self._stranger_told:
            return
        self._stranger_told = True    # once per partner: a flood must not become a STATUSTEXT flood
        self.notes.append((Severity.WARNING, f"{self.name} link: ignored stranger {sender[0]}:{sender[1]}"))

    def take_notes(self) -> list[tuple[int, str]]:
        got, self.notes = self.notes, []
        return got

    def _parse(self, data: bytes) -> list:
        mav = self.mav
        try:
            # the offboard's setpoints and acks (and the mission transfer) without pymavlink's
            # byte-at-a-time parser, decoded as it decodes them (models.mavdecode)
            msgs = mavdecode.parse_frames(data, mav, _DECODER)
        except Exception:  # noqa: BLE001  -- any parser failure is one bad packet, never a crash
            msgs = []
            self.stats.bad += 1
        finally:
            # a datagram is a unit: leftovers of a truncated frame must not swallow the next one
            if mav.buf_len():
                mav.buf = bytearray()
                mav.buf_index = 0
                mav.expected_length = mavlink.HEADER_LEN_V1 + 2
                self.stats.bad += 1
        good = []
        for m in msgs:
            t = m.get_type()
            if t == "BAD_DATA":
                # pymavlink's verdict on an unsigned or wrongly signed frame reads "Invalid signature"
                if "signature" in str(getattr(m, "reason", "")).lower():
                    self.stats.rejected_unsigned += 1
                else:
                    self.stats.bad += 1
            elif t == "UNKNOWN" or t.startswith("UNKNOWN_"):
                self.stats.unknown += 1
            else:
                good.append(m)
        self.stats.messages += len(good)
        return good

    def close(self) -> None:
        self.flush()
        self.sock.close()


# ------------------------------------------------------------------------------------------
# Frame conversions: internal (ENU world, FLU body) <-> wire (NED world, FRD body).
# ------------------------------------------------------------------------------------------

@dataclass(slots=True)
class WireState:
    """One measurement in wire frames, ready for the telemetry encoders (no conversion there).
    Never changed once built (the tick's snapshot and the encoders share it); not ``frozen`` only
    because a frozen dataclass's constructor costs 3 us more, and one is built every tick."""
    t_us: int
    pos_ned: tuple[float, float, float]
    vel_ned: tuple[float, float, float]
    vel_frd: tuple[float, float, float]
    q_ned_frd: tuple[float, float, float, float]
    rates_frd: tuple[float, float, float]
    euler: tuple[float, float, float]      # roll, pitch, yaw of FRD in NED, rad
    lat_e7: int
    lon_e7: int
    alt_mm: int                             # AMSL
    relative_alt_mm: int                    # above home
    sigma: tuple[float, float, float, float]  # position, attitude, velocity, rate


_S = math.sqrt(0.5)   # models.frames' ENU->NED quaternion (0, S, S, 0)


def as_floats(a) -> list:
    """A measurement vector as Python floats: ``tolist`` of a numpy array (the same values as
    float() of each element, a tenth of the cost), float() of anything else."""
    return a.tolist() if isinstance(a, np.ndarray) else [float(c) for c in a]


def wire_state(t_us: int, p, q, v, w, sigma, home: Home) -> WireState:
    """The measurement in wire frames. Scalar Python floats: the same operations in the same order
    as ``wire_state_reference`` (models.frames, models.quaternion on numpy arrays, whose per-call
    overhead on 3- and 4-vectors was most of the cost); tests/test_sitl_tick.py checks they are equal."""
    px, py, pz = as_floats(p)
    qw, qx, qy, qz = as_floats(q)
    vx, vy, vz = as_floats(v)
    # frames.q_enu_flu_to_ned_frd: (0, S, S, 0) * q * (0, 1, 0, 0), w kept >= 0
    S = _S
    aw = 0.0 * qw - S * qx - S * qy - 0.0 * qz
    ax = 0.0 * qx + S * qw + S * qz - 0.0 * qy
    ay = 0.0 * qy - S * qz + S * qw + 0.0 * qx
    az = 0.0 * qz + S * qy - S * qx + 0.0 * qw
    nw = aw * 0.0 - ax * 1.0 - ay * 0.0 - az * 0.0
    nx = aw * 1.0 + ax * 0.0 + ay * 0.0 - az * 0.0
    ny = aw * 0.0 - ax * 0.0 + ay * 0.0 + az * 1.0
    nz = aw * 0.0 + ax * 0.0 - ay * 1.0 + az * 0.0
    if not nw >= 0:
        nw, nx, ny, nz = -nw, -nx, -ny, -nz
    # quat.rotate_inv(q, v) = R(q)^T v, then FLU -> FRD
    bx = (1 - 2 * (qy * qy + qz * qz)) * vx + 2 * (qx * qy + qw * qz) * vy + 2 * (qx * qz - qw * qy) * vz
    by = 2 * (qx * qy - qw * qz) * vx + (1 - 2 * (qx * qx + qz * qz)) * vy + 2 * (qy * qz + qw * qx) * vz
    bz = 2 * (qx * qz + qw * qy) * vx + 2 * (qy * qz - qw * qx) * vy + (1 - 2 * (qx * qx + qy * qy)) * vz
    # quat.to_euler of the wire quaternion
    roll = math.atan2(2 * (nw * nx + ny * nz), 1 - 2 * (nx * nx + ny * ny))
    sp = 2 * (nw * ny - nz * nx)
    pitch = math.asin(-1.0 if sp < -1.0 else 1.0 if sp > 1.0 else sp)
    yaw = math.atan2(2 * (nw * nz + nx * ny), 1 - 2 * (ny * ny + nz * nz))
    wx, wy, wz = as_floats(w)
    lat, lon, alt = frames.enu_to_geodetic((px, py, pz), home.lat, home.lon, home.alt)
    return WireState(
        t_us=t_us,
        pos_ned=(py, px, -pz),
        vel_ned=(vy, vx, -vz),
        vel_frd=(bx, -by, -bz),
        q_ned_frd=(nw, nx, ny, nz),
        rates_frd=(wx, -wy, -wz),
        euler=(roll, pitch, yaw),
        lat_e7=int(round(lat * 1e7)),
        lon_e7=int(round(lon * 1e7)),
        alt_mm=int(round(alt * 1000)),
        relative_alt_mm=int(round((alt - home.alt) * 1000)),
        sigma=sigma,
    )


def wire_state_reference(t_us: int, p, q, v, w, sigma, home: Home) -> WireState:
    """The numpy form of ``wire_state`` (models.frames and models.quaternion, the definitions)."""
    q_w = frames.q_enu_flu_to_ned_frd(q)
    v_ned = frames.enu_to_ned(v)
    # velocity in the body frame (ODOMETRY child frame BODY_FRD, as PX4 streams it)
    v_frd = frames.flu_to_frd(quat.rotate_inv(q, v))
    lat, lon, alt = frames.enu_to_geodetic(p, home.lat, home.lon, home.alt)
    return WireState(
        t_us=t_us,
        pos_ned=tuple(frames.enu_to_ned(p).tolist()),
        vel_ned=tuple(v_ned.tolist()),
        vel_frd=tuple(v_frd.tolist()),
        q_ned_frd=tuple(q_w.tolist()),
        rates_frd=tuple(frames.flu_to_frd(w).tolist()),
        euler=tuple(quat.to_euler(q_w).tolist()),
        lat_e7=int(round(lat * 1e7)),
        lon_e7=int(round(lon * 1e7)),
        alt_mm=int(round(alt * 1000)),
        relative_alt_mm=int(round((alt - home.alt) * 1000)),
        sigma=sigma,
    )


@dataclass(frozen=True)
class RateSetpoint:
    """An accepted offboard setpoint in internal terms."""
    thrust_n: float
    rates_flu: tuple[float, float, float] | None      # None: attitude setpoint
    q_enu_flu: tuple[float, float, float, float] | None
    yaw_rate_flu: float = 0.0


MAX_BODY_RATE = 35.0   # rad/s; beyond this a setpoint is garbage, not a manoeuvre


class SetpointError(ValueError):
    """A SET_ATTITUDE_TARGET that must not be applied (NaN, Inf, out of range, unsupported mask)."""


def decode_attitude_target(msg, max_collective_thrust: float) -> RateSetpoint:
    """SET_ATTITUDE_TARGET (wire) -> RateSetpoint (internal). Body rates + thrust (type_mask 128),
    or attitude + thrust (rates ignored, bits 1|2 set)."""
    mask = int(msg.type_mask)
    thrust = float(msg.thrust)
    if mask & 64:
        raise SetpointError("THROTTLE_IGNORE set: a multicopter setpoint needs thrust")
    if not math.isfinite(thrust) or not 0.0 <= thrust <= 1.0:
        raise SetpointError(f"thrust {thrust!r} outside 0..1")
    thrust_n = frames.normalized_to_thrust(thrust, max_collective_thrust)
    if mask & 128:
        if mask & 3:
            raise SetpointError(f"type_mask {mask}: attitude and roll/pitch rate both ignored")
        r0, r1, r2 = float(msg.body_roll_rate), float(msg.body_pitch_rate), 0.0 if mask & 4 else float(msg.body_yaw_rate)
        # every lockstep period: written out (abs(NaN or inf) <= limit is False, as "not finite")
        if not (abs(r0) <= MAX_BODY_RATE and abs(r1) <= MAX_BODY_RATE and abs(r2) <= MAX_BODY_RATE):
            raise SetpointError(f"body rates {[r0, r1, r2]!r} not finite or beyond {MAX_BODY_RATE} rad/s")
        return RateSetpoint(thrust_n, (r0, -r1, -r2), None)   # frames.frd_to_flu on floats
    q = [float(c) for c in msg.q]
    n = math.sqrt(sum(c * c for c in q)) if all(math.isfinite(c) for c in q) else math.nan
    if not (abs(n - 1.0) < 0.05):
        raise SetpointError(f"attitude quaternion {q!r} not a unit quaternion")
    yaw_rate = 0.0 if mask & 4 else float(msg.body_yaw_rate)
    if not (math.isfinite(yaw_rate) and abs(yaw_rate) <= MAX_BODY_RATE):
        raise SetpointError(f"yaw rate {yaw_rate!r} not finite or out of range")
    q_int = frames.q_ned_frd_to_enu_flu(np.asarray(q) / n)
    return RateSetpoint(thrust_n, None, tuple(q_int.tolist()), -yaw_rate)


def attitude_target_fields(t_us: int, thrust_n: float, rates_flu, max_collective_thrust: float) -> dict:
    """The applied command as ATTITUDE_TARGET fields (wire frames). In every VehicleStatus: FLU ->
    FRD on floats (frames.flu_to_frd negates y and z), as ``attitude_target_fields_reference``."""
    r0, r1, r2 = (float(c) for c in rates_flu)
    return dict(time_boot_ms=t_us // 1000, type_mask=128, q=[1.0, 0.0, 0.0, 0.0],
                body_roll_rate=r0, body_pitch_rate=-r1, body_yaw_rate=-r2,
                thrust=frames.thrust_to_normalized(thrust_n, max_collective_thrust))


def attitude_target_fields_reference(t_us: int, thrust_n: float, rates_flu, max_collective_thrust: float) -> dict:
    """The numpy form of ``attitude_target_fields`` (the definition)."""
    r = frames.flu_to_frd(rates_flu)
    return dict(time_boot_ms=t_us // 1000, type_mask=128, q=[1.0, 0.0, 0.0, 0.0],
                body_roll_rate=float(r[0]), body_pitch_rate=float(r[1]), body_yaw_rate=float(r[2]),
                thrust=frames.thrust_to_normalized(thrust_n, max_collective_thrust))


# DO_REPOSITION ------------------------------------------------------------------------------
GLOBAL_ALT_FRAMES = (0, 3, 5, 6)        # GLOBAL, GLOBAL_RELATIVE_ALT and their _INT variants
RELATIVE_ALT_FRAMES = (3, 6)


def reposition_target_enu(lat: float, lon: float, alt: float, relative: bool, home: Home) -> np.ndarray:
    """DO_REPOSITION's point (deg, deg, m AMSL or above home) in the internal frame; NaN = keep."""
    up = alt if relative else alt - home.alt
    if math.isnan(lat) or math.isnan(lon):
        return np.array([math.nan, math.nan, up])
    e, n, _ = frames.geodetic_to_enu(lat, lon, home.alt, home.lat, home.lon, home.alt)
    return np.array([e, n, up])
