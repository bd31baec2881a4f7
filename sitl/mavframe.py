"""MAVLink 2 frames of pymavlink's message classes, packed without building message objects.

pymavlink's ``MAVLink.send(msg)`` builds a header object, a bytearray, a CRC object and several
struct packs per message: about 30 us of Python per frame, against a few for the same bytes done
directly. The SITL sends ODOMETRY (and a handful of streams) every 10 ms on each link, so its
telemetry streams are framed here: the payload is packed once per tick with the message class's
own ``unpacker`` (struct format, MAVLink 2 trailing zeros stripped), and each link adds its header
(its own sequence number) and the CRC (pymavlink's x25crc with the class's CRC extra).
tests/test_sitl_tick.py checks the frames equal pymavlink's, byte for byte. Signing is left to
pymavlink (``Layout.message`` builds the object for a signed link).
"""
from __future__ import annotations

import inspect
import os
import struct

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mavlink  # noqa: E402  (as sitl.link)

from models import mavlink_ext  # noqa: E402

_MCRF4XX = getattr(mavlink, "mcrf4xx", None)   # None: pymavlink without fastcrc, its Python CRC
HEADER = struct.Struct("<BBBBBBBHB")    # MAVLink 2: magic, len, incompat, compat, seq, sys, comp, id
CRC = struct.Struct("<H")


class Layout:
    """One pymavlink message class: its field values (in the constructor's order, as its
    ``*_encode`` takes them) to a payload, and a payload to a frame."""

    def __init__(self, cls):
        self.cls = cls
        self.msg_id = cls.id
        self._extra = bytes((cls.crc_extra,))
        self._packer = cls.unpacker
        # wire order: fields sorted by type size (ordered_fieldnames), arrays flattened
        self._order = tuple((cls.fieldnames.index(name), length)
                            for name, length in zip(cls.ordered_fieldnames, cls.array_lengths))
        # that order as one tuple display, compiled once per class (``payload_reference`` walks it
        # field by field: a Python loop per frame, the largest part of the telemetry's cost)
        self._flat = eval("lambda a: (" + "".join(f"*a[{i}], " if n else f"a[{i}], " for i, n in self._order) + ")")
        self._id = (cls.id & 0xFFFF, cls.id >> 16)
        # the constructor's defaults (MAVLink 2 extension fields), for args that stop before them
        params = list(inspect.signature(cls.__init__).parameters.values())[1:]
        self._defaults = tuple(p.default for p in params)
        self._required = sum(p.default is inspect.Parameter.empty for p in params)

    def payload(self, args) -> bytes:
        """The MAVLink 2 payload of the message with these constructor-order field values."""
        if len(args) < len(self._defaults):
            args = self._completed(args)
        data = self._packer.pack(*self._flat(args))
        return data.rstrip(b"\0") or data[:1]    # as pymavlink: trailing zeros off, at least one byte

    def _completed(self, args) -> tuple:
        """Field values that stop before the extension fields, with the constructor's defaults."""
        if len(args) < self._required:
            raise TypeError(f"{self.cls.msgname}: {len(args)} field values, needs at least {self._required}")
        return tuple(args) + self._defaults[len(args):]

    def payload_reference(self, args) -> bytes:
        """``payload`` with the wire order walked field by field (the definition)."""
        if len(args) < len(self._defaults):
            args = self._completed(args)
        flat = []
        for i, length in self._order:
            if length:
                flat.extend(args[i])
            else:
                flat.append(args[i])
        data = self._packer.pack(*flat)
        return data.rstrip(b"\0") or data[:1]

    def frame(self, payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
        """An unsigned MAVLink 2 frame of the payload."""
        lo, hi = self._id
        head = HEADER.pack(253, len(payload), 0, 0, seq, sysid, compid, lo, hi)
        body = head[1:] + payload + self._extra
        if _MCRF4XX is not None:      # the C CRC pymavlink's x25crc itself calls (fastcrc)
            crc = _MCRF4XX(body, 0xFFFF)
        else:
            crc = mavlink.x25crc(body).crc
        return head + payload + CRC.pack(crc)

    def message(self, args):
        """The pymavlink message object (for a link pymavlink must sign)."""
        return self.cls(*args)


LAYOUTS: dict[int, Layout] = {}


def layout(msg_id: int) -> Layout:
    """The (cached) layout of a message id of the SITL's dialect: the class models.mavlink_ext
    extends where it does (MISSION_CURRENT with its plan ids, as the SITL sends it), else pymavlink's."""
    if msg_id not in LAYOUTS:
        LAYOUTS[msg_id] = Layout(mavlink_ext.EXTENDED.get(msg_id) or mavlink.mavlink_map[msg_id])
    return LAYOUTS[msg_id]
