"""Bad input against the real SITL process: a fuzz storm on both links, and MAVLink 2 signing.

The storm mixes random bytes, truncated frames, frames with a bad CRC, well-framed unknown
message ids, valid messages addressed to another vehicle (which must change nothing) and valid
messages to us holding NaN/Inf. The vehicle must keep its heartbeat and ODOMETRY flowing during
and after, answer commands afterwards, and have changed nothing it was not asked to change.
"""
from __future__ import annotations

import math
import os
import random
import re
import struct
import time

os.environ["MAVLINK20"] = "1"

import pytest
from pymavlink.dialects.v20 import common as mav

from processes import MavPeer, sitl_process
from tools.processes import free_udp_port

PACKETS_PER_LINK = 6000


def _frames(rng: random.Random) -> list[bytes]:
    """Valid frames from another system, to mutate."""
    enc = mav.MAVLink(None, 255, 190)
    msgs = [
        mav.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3),
        mav.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0),
        mav.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.5),
        mav.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 5.0, 9),
        mav.MAVLink_mission_count_message(1, 1, 3, 0),
    ]
    return [m.pack(enc) for m in msgs]


def _malformed(rng: random.Random, frames: list[bytes], i: int) -> bytes:
    kind = i % 7
    f = frames[rng.randrange(len(frames))]
    if kind == 0:                                                  # random bytes
        return bytes(rng.randrange(256) for _ in range(rng.randrange(1, 280)))
    if kind == 1:                                                  # truncated frame
        return f[: rng.randrange(1, len(f))]
    if kind == 2:                                                  # bad CRC
        b = bytearray(f)
        b[-1 - rng.randrange(2)] ^= 1 + rng.randrange(255)
        return bytes(b)
    if kind == 3:                                                  # unknown message id, good framing
        payload = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
        msgid = 40000 + rng.randrange(10000)
        hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, i & 0xFF, 255, 190, msgid & 0xFFFF, msgid >> 16)
        return hdr + payload + bytes([rng.randrange(256), rng.randrange(256)])
    if kind == 4:                                                  # valid, but for vehicle 42 / component 99
        enc = mav.MAVLink(None, 255, 190)
        target = (42, 1) if rng.random() < 0.5 else (1, 99)
        m = rng.choice([
            mav.MAVLink_command_long_message(*target, 400, 0, 1, 21196, 0, 0, 0, 0, 0),       # force arm
            mav.MAVLink_param_set_message(*target, b"COM_OF_LOSS_T", 5.0, 9),
            mav.MAVLink_set_attitude_target_message(0, *target, 128, [1, 0, 0, 0], 0, 0, 0, 0.9),
            mav.MAVLink_command_long_message(*target, 176, 0, 1, 4, 2, 0, 0, 0, 0),           # takeoff mode
        ])
        return m.pack(enc)
    if kind == 5:                                                  # garbage inside a valid frame, to us
        enc = mav.MAVLink(None, 255, 190)
        nan = rng.choice([math.nan, math.inf, -math.inf, 1e38])
        m = rng.choice([
            mav.MAVLink_set_attitude_target_message(0, 1, 1, 128, [nan] * 4, nan, nan, nan, nan),
            mav.MAVLink_command_long_message(1, 1, 176, 0, nan, nan, nan, 0, 0, 0, 0),
            mav.MAVLink_command_long_message(1, 1, 511, 0, nan, nan, 0, 0, 0, 0, 0),
            mav.MAVLink_param_set_message(1, 1, b"MPC_XY_VEL_MAX", nan, 9),
            mav.MAVLink_command_long_message(1, 1, 512, 0, nan, 0, 0, 0, 0, 0, 0),
        ])
        return m.pack(enc)
    # two frames glued with garbage between them, and a frame starting mid-way
    return f[rng.randrange(1, len(f)):] + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30))) + f[:5]


def _stats(stderr: str, link: str) -> dict[str, int]:
    m = re.search(rf"{link}: (\d+) msgs, (\d+) bad, (\d+) unknown, (\d+) unsigned.*?, (\d+) handler errors",
                  stderr)
    assert m, stderr[-2000:]
    return dict(zip(("msgs", "bad", "unknown", "unsigned", "handler_errors"), map(int, m.groups())))


def test_fuzz_both_links_vehicle_keeps_flowing():
    rng = random.Random(20261212)
    frames = _frames(rng)
    po, pg = free_udp_port(), free_udp_port()
    off, gcs = MavPeer(po, 1, 191), MavPeer(pg)
    try:
        with sitl_process(offboard_port=po, gcs_port=pg, speed=1) as proc:
            for peer in (off, gcs):
                peer.wait("HEARTBEAT", 20)
                peer.wait("ODOMETRY", 10)                       # now the peer knows the SITL's address
            seen = {"HEARTBEAT": 0, "ODOMETRY": 0}
            gcs_heartbeats = 0
            odo_times = []
            sent = 0
            for batch in range(PACKETS_PER_LINK // 100):
                for peer in (off, gcs):
                    for i in range(100):
                        peer.send_raw(_malformed(rng, frames, batch * 100 + i))
                        sent += 1
                    while (m := peer.recv(0.0)) is not None:      # the vehicle keeps talking meanwhile
                        if m.get_type() in seen:
                            seen[m.get_type()] += 1
                            if m.get_type() == "ODOMETRY" and peer is gcs:
                                odo_times.append(m.time_usec)
                            if m.get_type() == "HEARTBEAT" and peer is gcs and odo_times:
                                gcs_heartbeats += 1
                time.sleep(0.05)    # pace the storm so it lasts seconds and most of it is parsed, not dropped
            assert sent >= 10_000
            during = dict(seen)
            assert during["ODOMETRY"] > 0 and proc.alive(), proc.stderr_text()[-2000:]
            # after the storm: still streaming, and heartbeats per simulated second as configured
            gcs.drain()
            t0 = gcs.wait("ODOMETRY", 10).time_usec
            hb = 0
            while True:
                m = gcs.recv(2.0)
                assert m is not None, "the vehicle went quiet after the storm"
                if m.get_type() == "HEARTBEAT":
                    hb += 1
                    assert m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED == 0   # nobody armed it
                if m.get_type() == "ODOMETRY" and m.time_usec - t0 >= 3_000_000:
                    break
            assert hb in (3, 4)
            assert gcs.command(31999) == mav.MAV_RESULT_UNSUPPORTED
            gcs.mav.param_request_read_send(1, 1, b"COM_OF_LOSS_T", -1)
            assert gcs.wait("PARAM_VALUE", 10, cond=lambda m: m.param_id == "COM_OF_LOSS_T").param_value == 1.0
            gcs.mav.param_request_read_send(1, 1, b"MPC_XY_VEL_MAX", -1)
            assert gcs.wait("PARAM_VALUE", 10, cond=lambda m: m.param_id == "MPC_XY_VEL_MAX").param_value == 12.0
            assert proc.terminate() == 0
            err = proc.stderr_text()
        # the heartbeat kept coming during the storm (1 per simulated second, within 10 %)
        span = (odo_times[-1] - odo_times[0]) / 1e6
        assert span > 2.5 and int(span) <= gcs_heartbeats <= int(span) + 1, (span, gcs_heartbeats)
        assert len(odo_times) >= 0.9 * 100 * span          # ODOMETRY at 100 Hz throughout
        for link in ("offboard", "gcs"):
            s = _stats(err, link)
            assert s["bad"] + s["unknown"] > PACKETS_PER_LINK * 0.4, s    # parsed and counted, not dropped
            assert s["handler_errors"] == 0, s                          # no message reached a failing handler
        assert "Armed" not in err
    finally:
        off.close()
        gcs.close()


KEY = bytes(range(32))


def test_signing_only_signed_commands_and_setpoints(tmp_path):
    key_file = tmp_path / "key.hex"
    key_file.write_text(KEY.hex() + "\n")
    po, pg = free_udp_port(), free_udp_port()
    plain, signed, wrong = MavPeer(pg), None, None
    off = MavPeer(po, 1, 191)
    try:
        with sitl_process(offboard_port=po, gcs_port=pg, speed=1, signing_key=key_file) as proc:
            hb = plain.wait("HEARTBEAT", 20)
            assert hb._signed is False    # pymavlink without a key does not check, but the frame is signed:
            assert hb.get_msgbuf()[2] & mav.MAVLINK_IFLAG_SIGNED
            # unsigned: dropped, no ACK, vehicle stays disarmed
            plain.drain()
            plain.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
            with pytest.raises(AssertionError):
                plain.wait("COMMAND_ACK", 2.0)
            # unsigned setpoints are no proof of life: OFFBOARD is refused even to a signed command
            off.wait("HEARTBEAT", 10)                        # the offboard peer knows where to send
            for _ in range(5):
                off.mav.set_attitude_target_send(0, 1, 1, 128, [1, 0, 0, 0], 0, 0, 0, 0.3)
            plain.close()
            signed = MavPeer(pg)
            signed.conn.setup_signing(KEY, sign_outgoing=True)
            signed.wait("HEARTBEAT", 10, cond=lambda m: m._signed)   # verified with the key
            assert signed.command(176, 1, 6, 0) == mav.MAV_RESULT_TEMPORARILY_REJECTED
            assert signed.command(400, 1) == 0
            signed.wait("HEARTBEAT", 10, cond=lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            # a wrong key is as good as none
            signed.close()
            signed = None
            wrong = MavPeer(pg)
            wrong.conn.setup_signing(bytes(32), sign_outgoing=True, allow_unsigned_callback=lambda *a: True)
            wrong.wait("HEARTBEAT", 10)
            wrong.drain()
            wrong.mav.command_long_send(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)   # forced disarm attempt
            with pytest.raises(AssertionError):
                wrong.wait("COMMAND_ACK", 2.0)
            wrong.wait("HEARTBEAT", 10, cond=lambda m: m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
            assert proc.terminate() == 0
            err = proc.stderr_text()
        s_gcs, s_off = _stats(err, "gcs"), _stats(err, "offboard")
        assert s_gcs["unsigned"] >= 2 and s_off["unsigned"] >= 5
    finally:
        for p in (plain, signed, wrong, off):
            if p is not None:
                p.close()
