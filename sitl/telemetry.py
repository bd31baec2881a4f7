"""What the vehicle says, and when: per-link message streams scheduled by simulated time.

Each link has its own table of stream intervals (settings [streams], changed at run time by
SET_MESSAGE_INTERVAL as in PX4). The main loop calls `Telemetry.tick(t_us, snapshot)` at every
sensor tick; a stream is due when its next due time has come, and the next due time advances by
the interval (not from "now"), so the average rate is exact even when the interval is not a
multiple of the tick. The encoders read wire-frame values only (sitl.link.WireState): no frame
conversion here.

Cost per tick (docs/performance.md, "The SITL tick"): the streams are framed by sitl.mavframe
(encoders in ``FRAMED`` return the message's field values; the payload is packed once per
snapshot and shared by the links, each link adds its header and CRC), and a snapshot's
VehicleStatus is built only when a stream that reads it falls due (``Snapshot.status``).
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

from models.mission import Home
from models.px4 import MAV_AUTOPILOT_PX4, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV_MODE_FLAG_SAFETY_ARMED, MAV_TYPE_QUADROTOR

from .link import Endpoint, WireState
from .link import mavlink as mav
from .mavframe import layout

FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255   # reports itself as PX4 1.15.0 release
CAPABILITIES = (mav.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | mav.MAV_PROTOCOL_CAPABILITY_MISSION_INT | mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mav.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | mav.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)

# SYS_STATUS sensor bits the SITL has (MAVSDK derives its health flags from these)
SENSORS = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
           | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
           | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
           | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
           | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
           | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | mav.MAV_SYS_STATUS_AHRS
           | mav.MAV_SYS_STATUS_PREARM_CHECK)
SENSORS_NAV = (mav.MAV_SYS_STATUS_SENSOR_3D_GYRO | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | mav.MAV_SYS_STATUS_SENSOR_3D_MAG | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
               | mav.MAV_SYS_STATUS_SENSOR_GPS | mav.MAV_SYS_STATUS_AHRS | mav.MAV_SYS_STATUS_PREARM_CHECK)


@dataclass
class VehicleStatus:
    """Everything the streams need from the vehicle at one instant."""
    armed: bool
    custom_mode: int
    system_status: int
    landed_state: int
    healthy: bool
    mission_seq: int
    mission_total: int
    mission_state: int
    mission_mode: int
    target: dict              # ATTITUDE_TARGET fields of the applied command (sitl.link)
    plan_ids: tuple[int, int, int] = (0, 0, 0)   # mission, fence, rally ids (MISSION_CURRENT extensions)


class Snapshot:
    """One instant for the encoders: time, the wire state (None before the first measurement) and
    the vehicle status, given as a VehicleStatus or as a function building it when first read (most
    ticks send only ODOMETRY, which does not read it)."""

    __slots__ = ("t_us", "ws", "_status")

    def __init__(self, t_us: int, ws: WireState | None, status):
        self.t_us, self.ws, self._status = t_us, ws, status

    @property
    def status(self) -> VehicleStatus:
        if callable(self._status):
            self._status = self._status()
        return self._status


class StreamError(ValueError):
    pass


# Streams framed by sitl.mavframe: their encoders return the message's field values (the order of
# pymavlink's *_encode), not a message object; the rest are rare and go through pymavlink.
FRAMED = frozenset((mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_ODOMETRY, mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
                    mav.MAVLINK_MSG_ID_ATTITUDE, mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
                    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mav.MAVLINK_MSG_ID_GPS_RAW_INT,
                    mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mav.MAVLINK_MSG_ID_SYS_STATUS,
                    mav.MAVLINK_MSG_ID_SYSTEM_TIME, mav.MAVLINK_MSG_ID_ATTITUDE_TARGET,
                    mav.MAVLINK_MSG_ID_MISSION_CURRENT))
_COVARIANCES: dict = {}


def _covariances(sigma) -> tuple[list[float], list[float]]:
    """ODOMETRY's pose and velocity covariances (upper-right triangles of 6x6, row-major: diagonal
    at 0, 6, 11, 15, 18, 20) for the sigmas (position, attitude, velocity, rate); cached per sigma."""
    got = _COVARIANCES.get(sigma)
    if got is None:
        sp, sa, sv, sr = sigma
        pose = [0.0] * 21
        vel = [0.0] * 21
        for i, (a, b) in zip((0, 6, 11, 15, 18, 20), ((sp, sv), (sp, sv), (sp, sv), (sa, sr), (sa, sr), (sa, sr))):
            pose[i], vel[i] = a * a, b * b
        if len(_COVARIANCES) > 64:
            _COVARIANCES.clear()
        got = _COVARIANCES[sigma] = (pose, vel)
    return got


def _hz_to_interval(value, sensor_rate: int) -> int:
    """Settings value (Hz or "sensor") -> interval in us; 0 = off."""
    if value == "sensor":
        return int(round(1e6 / sensor_rate))
    hz = float(value)
    if not math.isfinite(hz) or hz < 0:
        raise StreamError(f"stream rate {value!r}: use a rate in Hz >= 0 or \"sensor\"")
    return 0 if hz == 0 else int(round(1e6 / hz))


@dataclass
class StreamTable:
    """Intervals (us, 0 = off) and next due times of one link's streams."""
    defaults: dict[int, int]
    interval: dict[int, int] = field(default_factory=dict)
    due: dict[int, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.interval = dict(self.defaults)
        self.due = {m: 0 for m in self.defaults}

    def set_interval(self, msg_id: int, interval_us: int, t_us: int) -> None:
        """SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, > 0 interval."""
        if interval_us == -1:
            self.interval[msg_id] = 0
        elif interval_us == 0:
            self.interval[msg_id] = self.defaults[msg_id]
        else:
            self.interval[msg_id] = int(interval_us)
        self.due[msg_id] = t_us

    def take_due(self, t_us: int) -> list[int]:
        out = []
        for m, iv in self.interval.items():
            if iv and t_us >= self.due[m]:
                out.append(m)
                nxt = self.due[m] + iv
                # an interval shorter than the tick: once per tick, never a backlog
                self.due[m] = nxt if nxt > t_us else t_us + 1
        return out


class Telemetry:
    def __init__(self, links: list[Endpoint], stream_rates: dict, sensor_rate: int, home: Home):
        self.home = home
        self.boot_unix_us = int(time.time() * 1e6)
        self._enc = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mav.MAVLINK_MSG_ID_ODOMETRY: self._odometry,
            mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mav.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position,
            mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position,
            mav.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw,
            mav.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mav.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mav.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            mav.MAVLINK_MSG_ID_MISSION_CURRENT: self._mission_current,
            mav.MAVLINK_MSG_ID_ATTITUDE_TARGET: self._attitude_target,
            mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        defaults = {}
        for name, value in stream_rates.items():
            msg_id = getattr(mav, f"MAVLINK_MSG_ID_{name}", None)
            if msg_id not in self._enc:
                raise StreamError(f"[streams] {name}: not a stream the SITL can send; known: "
                                  f"{', '.join(sorted(mav.mavlink_map[m].msgname for m in self._enc))}")
            defaults[msg_id] = _hz_to_interval(value, sensor_rate)
        self.tables = {id(link): StreamTable(defaults) for link in links}
        self.links = links
        self._payloads: tuple[Snapshot | None, dict] = (None, {})   # packed once per snapshot

    # -- scheduling ----------------------------------------------------------------------------
    def tick(self, snap: Snapshot) -> None:
        for link in self.links:
            for msg_id in self.tables[id(link)].take_due(snap.t_us):
                self.send(link, msg_id, snap)

    def knows(self, msg_id: int) -> bool:
        return msg_id in self._enc

    def streamable(self, msg_id: int) -> bool:
        return msg_id in self.tables[id(self.links[0])].defaults

    def set_interval(self, link: Endpoint, msg_id: int, interval_us: int, t_us: int) -> None:
        self.tables[id(link)].set_interval(msg_id, interval_us, t_us)

    def send(self, link: Endpoint, msg_id: int, snap: Snapshot) -> bool:
        """Send one message now (a stream falling due, or REQUEST_MESSAGE). False if it has no data yet."""
        if msg_id in FRAMED:
            return self._send_framed(link, msg_id, snap)
        msg = self._enc[msg_id](link.mav, snap)
        if msg is None:
            return False
        link.send(msg)
        return True

    def _send_framed(self, link: Endpoint, msg_id: int, snap: Snapshot) -> bool:
        of, cache = self._payloads
        if of is not snap:
            cache = {}
            self._payloads = (snap, cache)
        got = cache.get(msg_id)
        if got is None:
            args = self._enc[msg_id](None, snap)      # the values now (the status is this instant's)
            if args is None:
                return False
            lay = layout(msg_id)
            # a deferred link (the SITL's ground station) packs its own streams' payloads later
            got = (lay, None if link.deferred else lay.payload(args), args)
            if got[1] is not None:
                cache[msg_id] = got
        link.send_payload(*got)
        return True

    def send_all(self, msg_id: int, snap: Snapshot) -> None:
        """Send one message now on every link (MISSION_CURRENT after a change, as PX4)."""
        for link in self.links:
            self.send(link, msg_id, snap)

    def send_fields_all(self, msg_id: int, args) -> None:
        """One message of these field values (its ``*_encode`` arguments) on every link, framed as
        the streams are (the payload packed once, each link its header and CRC): the same frames as
        ``broadcast`` of its encoder, without two pymavlink message objects (MISSION_ITEM_REACHED:
        one every other lockstep period of the lemniscate)."""
        lay = layout(msg_id)
        payload = lay.payload(args)
        for link in self.links:
            link.send_payload(lay, payload, args)

    def broadcast(self, msg_factory) -> None:
        """Send a message built per link (encoders need the link's own MAVLink object)."""
        for link in self.links:
            link.send(msg_factory(link.mav))

    def statustext(self, severity: int, text: str) -> None:
        data = text.encode("ascii", "replace")[:50]
        self.broadcast(lambda m: m.statustext_encode(severity, data))

    # -- encoders ------------------------------------------------------------------------------
    @staticmethod
    def _heartbeat(m, s: Snapshot):
        st = s.status
        base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (MAV_MODE_FLAG_SAFETY_ARMED if st.armed else 0)
        return (MAV_TYPE_QUADROTOR, MAV_AUTOPILOT_PX4, base, st.custom_mode, st.system_status, 3)

    @staticmethod
    def _odometry(m, s: Snapshot):
        w = s.ws
        if w is None:
            return None
        pose, vel = _covariances(w.sigma)
        x, y, z = w.pos_ned
        vx, vy, vz = w.vel_frd
        p, q, r = w.rates_frd
        return (w.t_us, mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, x, y, z, w.q_ned_frd,
                vx, vy, vz, p, q, r, pose, vel, 0, mav.MAV_ESTIMATOR_TYPE_MOCAP, 100)

    @staticmethod
    def _attitude_quaternion(m, s: Snapshot):
        w = s.ws
        if w is None:
            return None
        return (w.t_us // 1000, *w.q_ned_frd, *w.rates_frd)

    @staticmethod
    def _attitude(m, s: Snapshot):
        w = s.ws
        if w is None:
            return None
        return (w.t_us // 1000, *w.euler, *w.rates_frd)

    @staticmethod
    def _local_position(m, s: Snapshot):
        w = s.ws
        if w is None:
            return None
        return (w.t_us // 1000, *w.pos_ned, *w.vel_ned)

    @staticmethod
    def _global_position(m, s: Snapshot):
        w = s.ws
        if w is None:
            return None
        vx, vy, vz = (int(round(c * 100)) for c in w.vel_ned)
        hdg = int(round(math.degrees(w.euler[2]) * 100)) % 36000
        return (w.t_us // 1000, w.lat_e7, w.lon_e7, w.alt_mm, w.relative_alt_mm, vx, vy, vz, hdg)

    @staticmethod
    def _gps_raw(m, s: Snapshot):
        w = s.ws
        if w is None:
            return None
        vel = int(round(math.hypot(w.vel_ned[0], w.vel_ned[1]) * 100))
        cog = int(round(math.degrees(math.atan2(w.vel_ned[1], w.vel_ned[0])) * 100)) % 36000
        fix = 3 if s.status.healthy else 0
        return (w.t_us, fix, w.lat_e7, w.lon_e7, w.alt_mm, 80, 120, vel, cog, 12)

    def _home_position(self, m, s: Snapshot):
        h = self.home
        return m.home_position_encode(int(round(h.lat * 1e7)), int(round(h.lon * 1e7)), int(round(h.alt * 1000)),
                                      0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, s.t_us)

    @staticmethod
    def _extended_sys_state(m, s: Snapshot):
        return (mav.MAV_VTOL_STATE_UNDEFINED, s.status.landed_state)

    @staticmethod
    def _sys_status(m, s: Snapshot):
        health = SENSORS if s.status.healthy else SENSORS & ~SENSORS_NAV
        return (SENSORS, SENSORS, health, 0, 16000, -1, 100, 0, 0, 0, 0, 0, 0)

    def _system_time(self, m, s: Snapshot):
        return (self.boot_unix_us + s.t_us, s.t_us // 1000)

    @staticmethod
    def _mission_current(m, s: Snapshot):
        st = s.status
        # with the MAVLink 2 extensions mission_id, fence_id, rally_points_id (models.mavlink_ext's
        # MissionCurrent, the class sitl.mavframe frames it with), as PX4; sent with every item
        # reached in OFFBOARD, before the sync's frames leave
        return (st.mission_seq, st.mission_total, st.mission_state, st.mission_mode, *(int(i) for i in st.plan_ids))

    @staticmethod
    def _attitude_target(m, s: Snapshot):
        t = s.status.target
        return tuple(t[name] for name in mav.MAVLink_attitude_target_message.fieldnames)

    @staticmethod
    def _autopilot_version(m, s: Snapshot):
        return m.autopilot_version_encode(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                          0, 0, 0x5154474F51554144)  # uid: "QUADGPQT"-ish, non-zero
