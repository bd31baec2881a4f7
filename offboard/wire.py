"""The offboard link's message work per tick: ODOMETRY decoded, the turn's ack encoded, here.

Two ODOMETRY frames arrive every 20 ms tick and are nearly all the offboard link reads. pymavlink's
generic path (a byte-at-a-time parser state machine, then ``decode``: the full 233-byte payload
unpacked, 42 covariance floats regrouped, a message object built) costs more than the rest of
the tick's link work. Here a clean ODOMETRY frame (MAVLink 2, no incompatibility flags: unsigned)
is checked the same way (length, CRC-16/MCRF4XX with the message's CRC extra: models.mavdecode.crc16,
pymavlink's ``x25crc`` without its object) and only the fields the link reads are unpacked into an
:class:`OdometryFrame` that answers what offboard.link asks of a pymavlink message. Every other
frame goes to pymavlink's parser one frame at a time, and a datagram that does not split cleanly into frames (garbage, a
truncated frame, MAVLink 1, a bad ODOMETRY CRC) goes to it whole, exactly as before, so every
error is counted where it was. tests/test_offboard_link.py checks the fields against pymavlink's.

Sending: SET_ATTITUDE_TARGET and TIMESYNC (every lockstep turn ends with one) are packed with the
message classes' own ``struct`` layouts and framed as pymavlink's ``MAVLink.send`` frames them
(zero trim, sequence number, CRC, send callback), the same bytes without a message object.
"""
from __future__ import annotations

import struct

from pymavlink.dialects.v20 import common as mavlink

from models import mavdecode, mavlink_ext
from models.mavdecode import MAGIC_V2

ODOMETRY_ID = mavlink.MAVLINK_MSG_ID_ODOMETRY
_ODO = mavlink.MAVLink_odometry_message
# the wire layout this decoder knows (pymavlink's, fields sorted by size): a change fails here, loudly
if _ODO.unpacker.format != "<Qfff4fffffff21f21fBBBBb":
    raise ImportError(f"offboard.wire: pymavlink's ODOMETRY layout changed ({_ODO.unpacker.format}); update the decoder")
_HEAD = struct.Struct("<Qfff4fffffff")          # time_usec, x y z, q[4], vx vy vz, roll/pitch/yaw speed
_PAYLOAD = _ODO.unpacker.size                   # 233 bytes; MAVLink 2 drops trailing zeros on the wire
_FRAME_ID_AT, _CHILD_AT = 228, 229              # after the two 21-float covariances
_CRC_EXTRA = bytes([_ODO.crc_extra])
HEADER, CRC = mavdecode.HEADER, mavdecode.CRC


class OdometryFrame:
    """A decoded ODOMETRY: the fields offboard.link reads (``decode_odometry``, ``_handle``, the
    tlog), with pymavlink's names and values (floats widened from float32 as struct does)."""

    __slots__ = ("time_usec", "x", "y", "z", "q", "vx", "vy", "vz", "rollspeed", "pitchspeed", "yawspeed",
                 "frame_id", "child_frame_id", "_sys", "_comp", "_buf")

    def __init__(self, frame: bytes):
        payload = frame[HEADER:-CRC]
        if len(payload) < _PAYLOAD:
            payload = payload + bytes(_PAYLOAD - len(payload))
        (self.time_usec, self.x, self.y, self.z, q0, q1, q2, q3, self.vx, self.vy, self.vz,
         self.rollspeed, self.pitchspeed, self.yawspeed) = _HEAD.unpack_from(payload)
        self.q = [q0, q1, q2, q3]
        self.frame_id, self.child_frame_id = payload[_FRAME_ID_AT], payload[_CHILD_AT]
        self._sys, self._comp, self._buf = frame[5], frame[6], frame

    def get_type(self) -> str:
        return "ODOMETRY"

    def get_srcSystem(self) -> int:   # noqa: N802 -- pymavlink's name
        return self._sys

    def get_srcComponent(self) -> int:   # noqa: N802
        return self._comp

    def get_msgbuf(self) -> bytes:
        return self._buf


def _odometry(frame: bytes, msg_id: int, flags: int):
    """models.mavdecode.parse_frames' special decoder: a clean ODOMETRY decoded here, False for
    an ODOMETRY that is not (the datagram then goes to pymavlink whole), None for other frames."""
    if msg_id != ODOMETRY_ID:
        return None
    m = decode_odometry_frame(frame) if flags == 0 else None
    return False if m is None else m


def decode_odometry_frame(frame: bytes) -> OdometryFrame | None:
    """The frame (one unsigned MAVLink 2 ODOMETRY, whole) decoded, or None if its CRC is wrong."""
    crc = mavdecode.crc16(frame[1:-CRC] + _CRC_EXTRA)    # pymavlink's x25crc, without its object
    if crc != (frame[-2] | frame[-1] << 8):
        return None
    return OdometryFrame(frame)


# the other messages of a tick (TIMESYNC replies, MISSION_CURRENT, MISSION_ITEM_REACHED, ...) and
# of the mission transfer, decoded as pymavlink's MAVLink.decode (with models.mavlink_ext's
# MISSION_CURRENT, as offboard.link's parser) without its byte-at-a-time parser
_DECODER = mavdecode.FrameDecoder(mavdecode.OFFBOARD_IDS, mavlink_ext.EXTENDED)


def parse_datagram(data: bytes, mav) -> list:
    """The messages of one datagram: clean ODOMETRY frames decoded here, the other messages of
    models.mavdecode.OFFBOARD_IDS by it, every other frame by ``mav`` (pymavlink's
    ``MAVLink.parse_buffer``); the whole datagram by it when it does not split into frames or
    an ODOMETRY frame is not clean (so its errors are pymavlink's)."""
    return mavdecode.parse_frames(data, mav, _DECODER, _odometry)


# -- sending -------------------------------------------------------------------------------------
# The two messages of a lockstep turn's end (SET_ATTITUDE_TARGET on every control tick, TIMESYNC
# on idle ticks) encoded without building a pymavlink message object: pymavlink's MAVLink.send
# (MAVLink_message._pack) step by step, so the same bytes leave (tests/test_offboard_link.py).
_HEADER_V2 = struct.Struct("<BBBBBBBHB")
_CRC16 = struct.Struct("<H")
_SETPOINT = mavlink.MAVLink_set_attitude_target_message
_TIMESYNC = mavlink.MAVLink_timesync_message


class EncodedFrame:
    """What a send callback (offboard.link's tlog) reads of a sent message."""

    __slots__ = ("_buf", "_type")

    def __init__(self, buf: bytes, mtype: str):
        self._buf, self._type = buf, mtype

    def get_msgbuf(self) -> bytes:
        return self._buf

    def get_type(self) -> str:
        return self._type


def _send(mav, msg_cls, payload: bytes, mtype: str) -> None:
    """mav.send(message) for a message of ``msg_cls`` whose packed payload is ``payload`` (an
    unsigned link: the callers leave signing to pymavlink)."""
    plen = len(payload)
    while plen > 1 and payload[plen - 1] == 0:    # MAVLink 2 trims trailing zero bytes
        plen -= 1
    msg_id = msg_cls.id
    body = _HEADER_V2.pack(MAGIC_V2, plen, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                           msg_id & 0xFFFF, msg_id >> 16) + payload[:plen]
    buf = body + _CRC16.pack(mavdecode.crc16(body[1:] + bytes([msg_cls.crc_extra])))
    mav.file.write(buf)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)
    if mav.send_callback is not None and mav.send_callback_args is not None and mav.send_callback_kwargs is not None:
        mav.send_callback(EncodedFrame(buf, mtype), *mav.send_callback_args, **mav.send_callback_kwargs)


def send_set_attitude_target(mav, time_boot_ms: int, target_system: int, target_component: int, type_mask: int,
                             q, roll_rate: float, pitch_rate: float, yaw_rate: float, thrust: float) -> None:
    """``mav.set_attitude_target_send(...)``, the same bytes."""
    if mav.signing.sign_outgoing:
        mav.set_attitude_target_send(time_boot_ms, target_system, target_component, type_mask, q, roll_rate,
                                     pitch_rate, yaw_rate, thrust)
        return
    _send(mav, _SETPOINT, _SETPOINT.unpacker.pack(time_boot_ms, q[0], q[1], q[2], q[3], roll_rate, pitch_rate,
                                                  yaw_rate, thrust, target_system, target_component, type_mask),
          "SET_ATTITUDE_TARGET")


def send_timesync(mav, tc1: int, ts1: int) -> None:
    """``mav.timesync_send(tc1, ts1)``, the same bytes."""
    if mav.signing.sign_outgoing:
        mav.timesync_send(tc1, ts1)
        return
    _send(mav, _TIMESYNC, _TIMESYNC.unpacker.pack(tc1, ts1), "TIMESYNC")
