"""models.mavdecode: whole frames decoded as pymavlink decodes them, bit for bit (random
payloads of every message the SITL and the offboard process decode this way, trimmed and
extended payloads, NaN), and everything it does not take left to pymavlink (bad CRC, signed
frames, unknown ids, garbage, truncation)."""
from __future__ import annotations

import math
import os

import numpy as np

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common  # noqa: E402

from models import mavdecode, mavlink_ext  # noqa: E402


class _Null:
    def write(self, buf):
        pass


def _parser(ext: bool = False):
    mav = (mavlink_ext.MAVLink if ext else common.MAVLink)(_Null(), srcSystem=255, srcComponent=0)
    mav.robust_parsing = True
    return mav


def _frame(msg_id: int, payload: bytes, seq: int = 7, sysid: int = 1, compid: int = 191, extra=None) -> bytes:
    cls = common.mavlink_map[msg_id]
    head = mavdecode._HEADER.pack(253, len(payload), 0, 0, seq, sysid, compid, msg_id & 0xFFFF, msg_id >> 16)
    crc = mavdecode.crc16(head[1:] + payload + bytes((cls.crc_extra if extra is None else extra,)))
    return head + payload + bytes((crc & 0xFF, crc >> 8))


def _same(a, b) -> bool:
    if isinstance(a, list):
        return isinstance(b, list) and len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, float):
        return isinstance(b, float) and (math.copysign(1, a) == math.copysign(1, b)) and (a == b or (a != a and b != b))
    return type(a) is type(b) and a == b


def _check_equal(fast, ref) -> None:
    assert type(fast) is type(ref)
    for name in ref.get_fieldnames():
        assert _same(getattr(fast, name), getattr(ref, name)), name
    for attr in ("_signed", "_crc"):
        assert getattr(fast, attr) == getattr(ref, attr), attr
    assert bytes(fast._msgbuf) == bytes(ref._msgbuf) and bytes(fast._payload) == bytes(ref._payload)
    assert type(fast._msgbuf) is type(ref._msgbuf)
    assert vars(fast._header) == vars(ref._header)
    assert fast.get_srcSystem() == ref.get_srcSystem() and fast.get_seq() == ref.get_seq()


IDS = sorted(set(mavdecode.SITL_IDS) | set(mavdecode.OFFBOARD_IDS))


def test_every_table_message_decodes_as_pymavlink_bit_for_bit():
    rng = np.random.default_rng(5)
    for ext in (False, True):
        decoder = mavdecode.FrameDecoder(IDS, mavlink_ext.EXTENDED if ext else None)
        for msg_id in IDS:
            cls = decoder.kinds[msg_id].cls
            size = cls.unpacker.size
            for k in range(60):
                n = size if k % 3 == 0 else int(rng.integers(1, size + 8))   # trimmed, or with unknown extensions
                payload = bytearray(rng.integers(0, 256, n, dtype=np.uint8).tobytes())
                if k % 4 == 0:
                    payload[-1] = 0 if n > 1 else payload[-1]   # a trailing zero as sent untrimmed
                frame = _frame(msg_id, bytes(payload), seq=k % 256)
                ref_mav, fast_mav = _parser(ext), _parser(ext)
                (ref,) = ref_mav.parse_buffer(frame)
                (got,) = mavdecode.parse_frames(frame, fast_mav, decoder)
                if ref.get_type() == "BAD_DATA":      # a value the message class refuses: pymavlink's verdict
                    assert got.get_type() == "BAD_DATA" and bytes(got.data) == bytes(ref.data)
                    continue
                _check_equal(got, ref)
                assert (fast_mav.total_packets_received, fast_mav.total_bytes_received) == \
                       (ref_mav.total_packets_received, ref_mav.total_bytes_received)
    assert "MISSION_CURRENT" in [common.mavlink_map[i].msgname for i in IDS]


def test_what_it_does_not_take_is_pymavlinks():
    decoder = mavdecode.FrameDecoder(IDS)
    mav = _parser()
    ts = mav.timesync_encode(0, 123456).pack(mav)
    sat = mav.set_attitude_target_encode(5, 1, 1, 128, [1.0, 0, 0, 0], 0.1, math.nan, 0.3, 0.5).pack(mav)
    text = mav.statustext_encode(6, b"hello").pack(mav)            # not in the tables
    bad = bytearray(ts)
    bad[-1] ^= 0xFF
    signed = bytearray(sat)
    signed[2] |= 1
    cases = {"good": bytes(ts + sat + text), "bad_crc": bytes(sat + bad), "signed": bytes(signed) + bytes(13),
             "truncated": bytes(ts + sat)[:-3], "garbage": b"\xfd\x05garbage" * 3, "v1": b"\xfe" + bytes(ts)[1:],
             "wrong_extra": _frame(common.MAVLINK_MSG_ID_TIMESYNC, bytes(16), extra=0)}
    for name, data in cases.items():
        ref = _parser().parse_buffer(data) or []
        got = mavdecode.parse_frames(data, _parser(), decoder)
        assert [m.get_type() for m in got] == [m.get_type() for m in ref], name
        for g, r in zip(got, ref):
            if r.get_type() != "BAD_DATA" and not r.get_type().startswith("UNKNOWN"):
                _check_equal(g, r)
    assert [m.get_type() for m in mavdecode.parse_frames(cases["bad_crc"], _parser(), decoder)] == \
           ["SET_ATTITUDE_TARGET", "BAD_DATA"]
    # a link that checks signatures is pymavlink's alone
    signing = _parser()
    signing.signing.secret_key = bytes(32)
    assert decoder.decode(signing, bytes(ts), common.MAVLINK_MSG_ID_TIMESYNC, 0) is None
