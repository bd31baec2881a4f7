"""MAVLink 2 extension fields that pymavlink 2.4.50's bundled common dialect lacks, and PX4's plan id.

Both wings use this one module: the SITL to encode MISSION_CURRENT as PX4 1.14+ sends it, the
offboard link to decode it.

- :class:`MissionCurrent`: MISSION_CURRENT (42) with the upstream extensions ``mission_id``,
  ``fence_id``, ``rally_points_id`` (uint32 each, after ``mission_mode``). Extension fields are
  appended to the payload and are not part of CRC_EXTRA, so the message keeps id 42 and
  CRC_EXTRA 28: peers with the old dialect read the first fields and drop the rest, peers with
  the new one read everything; a short payload (an older vehicle) decodes with the ids 0.
- :class:`MAVLink`: pymavlink's common ``MAVLink`` whose decoder returns the extended classes
  (nothing in pymavlink is patched: other decoders in the process are unaffected).
- :func:`plan_id`: the id of a stored plan (mission, fence or rally list) as PX4 computes it for
  ``MISSION_CURRENT.mission_id`` / ``MISSION_ACK.opaque_id``: a CRC32 (the MAVLink FTP / PX4
  ``crc32part`` variant: reflected polynomial 0xEDB88320, start 0, no final xor) over every item,
  in seq order, of (frame u8, command u16, autocontinue u8, param1..4 f32, x, y, z), with x, y as
  the int32 of MISSION_ITEM_INT and z f32, little-endian and packed. It changes whenever the
  plan does; an empty plan is 0.
"""
from __future__ import annotations

import math
import os
import struct
from typing import Iterable

os.environ.setdefault("MAVLINK20", "1")   # before pymavlink: MAVLink 2 framing
from pymavlink.dialects.v20 import common  # noqa: E402


class MissionCurrent(common.MAVLink_mission_current_message):
    """MISSION_CURRENT with ``mission_id``, ``fence_id`` and ``rally_points_id``."""

    fieldnames = ["seq", "total", "mission_state", "mission_mode", "mission_id", "fence_id", "rally_points_id"]
    ordered_fieldnames = list(fieldnames)
    fieldtypes = ["uint16_t", "uint16_t", "uint8_t", "uint8_t", "uint32_t", "uint32_t", "uint32_t"]
    native_format = bytearray(b"<HHBBIII")
    orders = list(range(7))
    lengths = [1] * 7
    array_lengths = [0] * 7
    unpacker = struct.Struct("<HHBBIII")

    def __init__(self, seq: int, total: int = 0, mission_state: int = 0, mission_mode: int = 0,
                 mission_id: int = 0, fence_id: int = 0, rally_points_id: int = 0):
        super().__init__(seq, total, mission_state, mission_mode)
        self._fieldnames = MissionCurrent.fieldnames
        self.mission_id = int(mission_id)
        self.fence_id = int(fence_id)
        self.rally_points_id = int(rally_points_id)

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        payload = self.unpacker.pack(self.seq, self.total, self.mission_state, self.mission_mode,
                                     self.mission_id, self.fence_id, self.rally_points_id)
        if force_mavlink1:   # MAVLink 1 has no extensions
            payload = payload[:common.MAVLink_mission_current_message.unpacker.size]
        return self._pack(mav, self.crc_extra, payload, force_mavlink1=force_mavlink1)


EXTENDED = {MissionCurrent.id: MissionCurrent}


def _extended(m, msgbuf: bytearray):
    """The extended message of a base one decoded from msgbuf (header and CRC state kept)."""
    cls = EXTENDED[m.get_msgId()]
    headerlen = 6 if msgbuf[0] == common.PROTOCOL_MARKER_V1 else 10
    payload = bytes(msgbuf[headerlen:headerlen + msgbuf[1]])
    payload = payload[:cls.unpacker.size].ljust(cls.unpacker.size, b"\0")   # MAVLink 2 trims trailing zeros
    out = cls(*cls.unpacker.unpack(payload))
    for attr in ("_signed", "_link_id", "_msgbuf", "_payload", "_crc", "_header"):
        if hasattr(m, attr):
            setattr(out, attr, getattr(m, attr))
    return out


class MAVLink(common.MAVLink):
    """pymavlink's common-dialect encoder/parser, decoding the extended messages of this module."""

    def decode(self, msgbuf: bytearray):
        m = super().decode(msgbuf)
        if m.get_msgId() in EXTENDED and m.get_type() != "BAD_DATA":
            return _extended(m, msgbuf)
        return m


# -- plan ids ----------------------------------------------------------------------------------

def _crc32_table() -> list[int]:
    table = []
    for n in range(256):
        c = n
        for _ in range(8):
            c = (c >> 1) ^ 0xEDB88320 if c & 1 else c >> 1
        table.append(c)
    return table


_TABLE = _crc32_table()
_ITEM = struct.Struct("<BHBffffIIf")


def crc32_part(data: bytes, crc: int = 0) -> int:
    """CRC32 as MAVLink FTP and PX4's crc32part: reflected 0xEDB88320, no inversion."""
    for b in data:
        crc = _TABLE[(crc ^ b) & 0xFF] ^ (crc >> 8)
    return crc


def _wire_xy(item, v) -> int:
    """x or y as MISSION_ITEM_INT carries it (degE7 for global frames, as stored; m * 1e4 for local),
    as the uint32 of its bytes."""
    from models.mission import GLOBAL_FRAMES
    if item.frame in GLOBAL_FRAMES:
        return int(v) & 0xFFFFFFFF
    v = float(v)
    return (int(round(v * 1e4)) if math.isfinite(v) else 0) & 0xFFFFFFFF


def plan_id(items: Iterable) -> int:
    """PX4's id of a plan: CRC32 over the items' (frame, command, autocontinue, params 1-7); 0 if empty."""
    crc = 0
    for it in items:
        crc = crc32_part(_ITEM.pack(int(it.frame) & 0xFF, int(it.command) & 0xFFFF, int(it.autocontinue) & 0xFF,
                                    float(it.param1), float(it.param2), float(it.param3), float(it.param4),
                                    _wire_xy(it, it.x), _wire_xy(it, it.y), float(it.z)), crc)
    return crc
