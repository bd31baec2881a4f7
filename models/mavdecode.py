"""Whole MAVLink 2 frames decoded as pymavlink decodes them, without its byte-at-a-time parser.

Both processes receive a handful of small messages every lockstep period (the SITL the
offboard's SET_ATTITUDE_TARGET or TIMESYNC ack, the offboard the TIMESYNC replies,
MISSION_CURRENT, MISSION_ITEM_REACHED, ATTITUDE_TARGET, ...). pymavlink's ``parse_buffer`` runs
each datagram through a parser state machine (``parse_char``: slices, a header unpack, a second
call to find nothing left) before ``MAVLink.decode``, which itself builds the CRC over a copied
bytearray in Python objects: some 50-70 us per message, most of a SITL period's link work.

A UDP datagram of the SITL or the offboard process holds whole frames. :func:`split` finds them
(None when the datagram is not exactly a sequence of MAVLink 2 frames: garbage, truncation,
MAVLink 1; the caller then hands the datagram to pymavlink whole, as before), and
:meth:`FrameDecoder.decode` turns one clean frame (unsigned, no incompatibility flags, a message
of its table, the CRC right) into the object ``MAVLink.decode`` builds: the same class, field
values, ``_msgbuf``, ``_payload``, ``_crc``, ``_header``, ``_signed``, and the parser's counters
and callback as ``parse_char`` keeps them. Anything else returns None and goes to pymavlink, so
a bad CRC is pymavlink's BAD_DATA, counted where it was. A link that checks signatures
(``mav.signing.secret_key`` set) is pymavlink's alone. tests/test_mavdecode.py compares every
message of the tables against pymavlink's decode bit for bit on random payloads.
"""
from __future__ import annotations

import os
import struct

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common  # noqa: E402

_MCRF4XX = getattr(common, "mcrf4xx", None)   # the C CRC pymavlink's x25crc calls (fastcrc), if installed
MAGIC_V2 = common.PROTOCOL_MARKER_V2
HEADER, CRC, SIGNATURE = 10, 2, 13
_HEADER = struct.Struct("<BBBBBBBHB")


def split(data: bytes) -> list[tuple[int, int, int, int]] | None:
    """(start, end, msg id, incompat flags) of each MAVLink 2 frame filling ``data`` exactly, or
    None if it is not such a sequence (then pymavlink's parser takes the datagram whole)."""
    out, i, n = [], 0, len(data)
    while i < n:
        if data[i] != MAGIC_V2 or i + HEADER > n:
            return None
        flags = data[i + 2]
        end = i + HEADER + data[i + 1] + CRC + (SIGNATURE if flags & common.MAVLINK_IFLAG_SIGNED else 0)
        if end > n:
            return None
        out.append((i, end, data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16, flags))
        i = end
    return out


def crc16(body: bytes) -> int:
    """CRC-16/MCRF4XX of ``body`` (the frame after its magic byte, plus the CRC extra), as x25crc."""
    if _MCRF4XX is not None:
        return _MCRF4XX(body, 0xFFFF)
    return common.x25crc(body).crc


class _Kind:
    """One message class: how MAVLink.decode turns its unpacked payload into constructor args."""

    __slots__ = ("cls", "unpacker", "size", "extra", "fields", "strings")

    def __init__(self, cls):
        self.cls = cls
        self.unpacker = cls.unpacker
        self.size = cls.unpacker.size
        self.extra = bytes((cls.crc_extra,))
        lengths, orders = cls.lengths, cls.orders
        # per constructor argument: (position in the unpacked tuple, count; 0 for a scalar or a
        # char array, which struct returns as one bytes value), as MAVLink.decode groups them
        self.fields = []
        for order in orders:
            tip, count = sum(lengths[:order]), lengths[order]
            self.fields.append((tip, count if count > 1 else 0))
        self.strings = "s" in cls.unpacker.format
        if sum(lengths) == len(lengths):      # no arrays: decode indexes by orders directly
            self.fields = [(orders[i], 0) for i in range(len(orders))]


class FrameDecoder:
    """Decodes clean frames of the message ids given (see the module docstring). ``extended``:
    message classes that replace the dialect's for some ids (models.mavlink_ext.EXTENDED for a
    ``mavlink_ext.MAVLink``, which decodes those)."""

    def __init__(self, msg_ids, extended: dict | None = None):
        classes = dict(common.mavlink_map)
        classes.update(extended or {})
        self.kinds = {i: _Kind(classes[i]) for i in msg_ids}

    def decode(self, mav, frame: bytes, msg_id: int, flags: int):
        """The message of one whole frame (``split``'s msg id and flags), or None: pymavlink's turn."""
        kind = self.kinds.get(msg_id)
        if kind is None or flags or mav.signing.secret_key is not None:
            return None
        crc = frame[-2] | frame[-1] << 8
        if crc16(frame[1:-CRC] + kind.extra) != crc:
            return None
        payload = frame[HEADER:-CRC]
        if len(payload) < kind.size:
            payload = payload + bytes(kind.size - len(payload))
        t = kind.unpacker.unpack(payload[:kind.size])
        args = [t[tip] if not count or isinstance(t[tip], bytes) else list(t[tip:tip + count])
                for tip, count in kind.fields]
        if kind.strings:
            args = [a.rstrip(b"\x00") if isinstance(a, bytes) else a for a in args]
        try:
            m = kind.cls(*args)
        except Exception:  # noqa: BLE001 -- a value the class refuses: pymavlink's BAD_DATA verdict
            return None
        msgbuf = bytearray(frame)
        _, mlen, incompat, compat, seq, sysid, compid, _, _ = _HEADER.unpack_from(frame)
        m._signed = False
        m._msgbuf = msgbuf
        m._payload = msgbuf[6:-CRC]
        m._crc = crc
        m._header = common.MAVLink_header(msg_id, incompat, compat, mlen, seq, sysid, compid)
        # what parse_char keeps around decode
        mav.total_bytes_received += len(frame)
        mav.total_packets_received += 1
        if mav.callback is not None and mav.callback_args is not None and mav.callback_kwargs is not None:
            mav.callback(m, *mav.callback_args, **mav.callback_kwargs)
        return m


def parse_frames(data: bytes, mav, decoder: FrameDecoder, special=None) -> list:
    """The messages of one datagram, in order: clean frames of ``decoder``'s table decoded here,
    every other frame by ``mav.parse_buffer``; the whole datagram by it when it does not split
    into frames. ``special(frame, msg_id, flags)``: a caller's own decoder tried first (offboard's
    ODOMETRY); its ``False`` hands the *whole datagram* to pymavlink (its errors are pymavlink's)."""
    frames = split(data)
    if frames is None:
        return mav.parse_buffer(data) or []
    pieces = []
    for start, end, msg_id, flags in frames:
        frame = data[start:end]
        got = special(frame, msg_id, flags) if special is not None else None
        if got is False:       # before any frame reached a parser: no counter counts twice
            return mav.parse_buffer(data) or []
        pieces.append((got, frame, msg_id, flags))
    out: list = []
    for got, frame, msg_id, flags in pieces:
        if got is None:
            got = decoder.decode(mav, frame, msg_id, flags)
            if got is None:
                out.extend(mav.parse_buffer(frame) or [])
                continue
        out.append(got)
    return out


# What each process decodes here: the messages it receives every lockstep period or in bursts
# (the mission transfer); anything rarer stays pymavlink's.
SITL_IDS = (common.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET, common.MAVLINK_MSG_ID_TIMESYNC,
            common.MAVLINK_MSG_ID_HEARTBEAT, common.MAVLINK_MSG_ID_COMMAND_LONG,
            common.MAVLINK_MSG_ID_MISSION_ITEM_INT, common.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
            common.MAVLINK_MSG_ID_MISSION_COUNT, common.MAVLINK_MSG_ID_MISSION_ACK,
            common.MAVLINK_MSG_ID_MISSION_REQUEST_LIST)
OFFBOARD_IDS = (common.MAVLINK_MSG_ID_TIMESYNC, common.MAVLINK_MSG_ID_HEARTBEAT,
                common.MAVLINK_MSG_ID_MISSION_CURRENT, common.MAVLINK_MSG_ID_MISSION_ITEM_REACHED,
                common.MAVLINK_MSG_ID_ATTITUDE_TARGET, common.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
                common.MAVLINK_MSG_ID_HOME_POSITION, common.MAVLINK_MSG_ID_COMMAND_ACK,
                common.MAVLINK_MSG_ID_MISSION_ITEM_INT, common.MAVLINK_MSG_ID_MISSION_REQUEST_INT,
                common.MAVLINK_MSG_ID_MISSION_COUNT, common.MAVLINK_MSG_ID_MISSION_ACK)
