"""Missions against the real SITL process (`python -m sitl`), with pymavlink as the ground station.

One SITL process for the module (starting one costs a second or two of a shared 2-core box);
every test starts from a known stored mission, so the order does not matter.
Shown here: upload/download/clear round trips in both frames (also through `quadgp mission`),
and every rejection path of the mission protocol with the stored mission unchanged afterwards.
"""
from __future__ import annotations

import os
import time

os.environ["MAVLINK20"] = "1"

import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from models.mission import MissionItem, MissionResult, item_to_message, read_mission, write_mission
from offboard.mission_client import MissionClient, MissionRejected
from processes import sitl_process
from tools.processes import free_udp_port
from test_mission_protocol import REJECTIONS, bad_item, fence, mission_global, mission_local, rally
from tools.cli import main

WAIT = 5.0   # s: bound on every wait for the vehicle


class Gcs:
    """A pymavlink ground station on one of the SITL's links (which send to `port`)."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid, source_component=compid)
        self.url = f"udpin:127.0.0.1:{port}"
        hb = self.conn.wait_heartbeat(timeout=15)
        assert hb is not None, "no heartbeat from the SITL"
        self.client = MissionClient(self.conn, 1, 1, timeout=0.5, retries=5)

    def reopen(self) -> None:
        self.__init__(int(self.url.rsplit(":", 1)[1]))

    def send(self, m) -> None:
        self.conn.mav.send(m)

    def expect(self, *types: str, timeout: float = WAIT):
        """The next message of one of `types` from the vehicle (telemetry skipped)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            m = self.conn.recv_match(type=list(types), blocking=True, timeout=0.1)
            if m is not None and m.get_srcSystem() == 1:
                return m
        raise AssertionError(f"no {types} within {timeout} s")

    def drain(self) -> None:
        while self.conn.recv_match(blocking=False) is not None:
            pass


@pytest.fixture(scope="module")
def sitl():
    gcs_port, offboard_port = free_udp_port(), free_udp_port()
    with sitl_process(gcs_port=gcs_port, offboard_port=offboard_port, quiet=True) as proc:
        gcs = Gcs(gcs_port)
        other = Gcs(offboard_port, sysid=254)         # a second partner, on the offboard link
        yield proc, gcs, other
        assert proc.alive(), proc.stderr_text()
        gcs.conn.close()
        other.conn.close()


@pytest.fixture
def gcs(sitl):
    proc, gcs, other = sitl
    gcs.client.clear(255)
    gcs.drain()
    other.drain()
    return gcs


# --- round trips ------------------------------------------------------------------------------

@pytest.mark.parametrize("make", [mission_global, mission_local], ids=["global-relative-alt", "local-ned"])
def test_round_trip_pymavlink(gcs, make):
    items = make()
    assert gcs.client.upload(items) == MissionResult.ACCEPTED
    assert gcs.client.download() == items
    cur = gcs.expect("MISSION_CURRENT", timeout=3)       # progress stream knows the new mission
    assert cur.total == len(items)
    assert gcs.client.clear() == MissionResult.ACCEPTED
    assert gcs.client.download() == []


@pytest.mark.parametrize("mtype, make", [(1, fence), (2, rally)], ids=["fence", "rally"])
def test_fence_and_rally_round_trip(gcs, mtype, make):
    gcs.client.upload(mission_global())
    assert gcs.client.upload(make(), mtype) == MissionResult.ACCEPTED
    assert gcs.client.download(mtype) == make()
    assert gcs.client.download(0) == mission_global()
    gcs.client.clear(mtype)
    assert gcs.client.download(mtype) == [] and gcs.client.download(0) == mission_global()


@pytest.mark.parametrize("suffix, make", [(".waypoints", mission_global), (".plan", mission_local)],
                         ids=["waypoints-global", "plan-local"])
def test_round_trip_quadgp_mission(sitl, gcs, tmp_path, capsys, suffix, make):
    # `quadgp mission` binds the GCS port itself: lend it ours for the duration.
    gcs.conn.close()
    try:
        src, out = tmp_path / f"m{suffix}", tmp_path / f"back{suffix}"
        write_mission(src, make())
        assert main(["mission", "upload", str(src), "--connect", gcs.url]) == 0
        assert "MAV_MISSION_ACCEPTED" in capsys.readouterr().out
        assert main(["mission", "download", "-o", str(out), "--connect", gcs.url]) == 0
        assert read_mission(out) == make()
        assert main(["mission", "clear", "--connect", gcs.url]) == 0
        assert main(["mission", "download", "-o", str(out), "--connect", gcs.url]) == 0
        assert read_mission(out) == []
    finally:
        gcs.reopen()


# --- every rejection leaves the stored mission unchanged -------------------------------------

def start_upload(gcs: Gcs, n: int, first: MissionItem) -> None:
    gcs.send(mav.MAVLink_mission_count_message(1, 1, n, 0))
    assert gcs.expect("MISSION_REQUEST_INT").seq == 0
    gcs.send(item_to_message(first, 1, 1))
    assert gcs.expect("MISSION_REQUEST_INT").seq == 1


def assert_unchanged(gcs: Gcs, old) -> None:
    assert gcs.client.download() == old
    assert gcs.client.upload(mission_global()) == MissionResult.ACCEPTED    # and the next upload works


@pytest.mark.parametrize("what, item, result", REJECTIONS, ids=[r[0] for r in REJECTIONS])
def test_rejected_item(gcs, what, item, result):
    old = mission_local()
    gcs.client.upload(old)
    start_upload(gcs, 3, bad_item(0, current=1))
    gcs.send(item_to_message(item, 1, 1))
    ack = gcs.expect("MISSION_ACK")
    assert (ack.type, ack.mission_type) == (result, 0), what
    assert_unchanged(gcs, old)


def test_rejected_float_item_and_bad_sequence_past_count(gcs):
    old = mission_local()
    gcs.client.upload(old)
    gcs.send(mav.MAVLink_mission_count_message(1, 1, 1, 0))
    gcs.expect("MISSION_REQUEST_INT")
    gcs.send(mav.MAVLink_mission_item_message(1, 1, 0, 3, 16, 1, 1, 0, 0, 0, 0, float("nan"), 8.5, 10.0, 0))
    assert gcs.expect("MISSION_ACK").type == MissionResult.INVALID_PARAM5_X
    gcs.send(mav.MAVLink_mission_count_message(1, 1, 1, 0))
    gcs.expect("MISSION_REQUEST_INT")
    gcs.send(item_to_message(bad_item(4, current=1), 1, 1))
    assert gcs.expect("MISSION_ACK").type == MissionResult.INVALID_SEQUENCE
    assert_unchanged(gcs, old)


def test_too_many_items_and_unsupported_type(gcs):
    old = mission_global()
    gcs.client.upload(old)
    gcs.send(mav.MAVLink_mission_count_message(1, 1, 60000, 0))
    assert gcs.expect("MISSION_ACK").type == MissionResult.NO_SPACE
    with pytest.raises(MissionRejected, match="MAV_MISSION_UNSUPPORTED"):
        gcs.client.upload([], 7)
    gcs.send(mav.MAVLink_mission_request_list_message(1, 1, 7))
    assert gcs.expect("MISSION_ACK").type == MissionResult.UNSUPPORTED
    assert_unchanged(gcs, old)


def test_incomplete_fence_polygon(gcs):
    gcs.client.upload(fence(), 1)
    half = [MissionItem(**{**f.__dict__, "param1": 4.0}) for f in fence()[:3]]
    with pytest.raises(MissionRejected, match="INVALID_PARAM1") as e:
        gcs.client.upload(half, 1)
    assert e.value.result == MissionResult.INVALID_PARAM1
    assert gcs.client.download(1) == fence()


def test_second_partner_denied_and_first_upload_completes(sitl, gcs):
    _, _, other = sitl
    old, new = mission_local(), mission_global()
    gcs.client.upload(old)
    start_upload(gcs, len(new), new[0])
    other.send(mav.MAVLink_mission_count_message(1, 1, 2, 0))
    assert other.expect("MISSION_ACK").type == MissionResult.DENIED
    other.send(mav.MAVLink_mission_clear_all_message(1, 1, 255))
    assert other.expect("MISSION_ACK").type == MissionResult.DENIED
    for it in new[1:]:
        gcs.send(item_to_message(it, 1, 1))
        r = gcs.expect("MISSION_REQUEST_INT", "MISSION_ACK")
    assert r.get_type() == "MISSION_ACK" and r.type == MissionResult.ACCEPTED
    assert gcs.client.download() == new


def test_cancelled_upload(gcs):
    old = mission_local()
    gcs.client.upload(old)
    start_upload(gcs, 6, mission_global()[0])
    gcs.send(mav.MAVLink_mission_ack_message(1, 1, MissionResult.OPERATION_CANCELLED, 0))
    assert_unchanged(gcs, old)


def test_abandoned_upload_is_re_requested_then_dropped(gcs):
    old = mission_local()
    gcs.client.upload(old)
    start_upload(gcs, 6, mission_global()[0])
    t0 = time.monotonic()
    re_requests = 0
    while True:                                   # stay silent: the vehicle re-requests, then gives up
        m = gcs.expect("MISSION_REQUEST_INT", "MISSION_ACK", timeout=5)
        if m.get_type() == "MISSION_ACK":
            break
        assert m.seq == 1
        re_requests += 1
    assert m.type == MissionResult.OPERATION_CANCELLED
    assert re_requests == 5 and 1.0 < time.monotonic() - t0 < 4.0
    assert_unchanged(gcs, old)


def test_count_zero_clears(gcs):
    gcs.client.upload(mission_global())
    assert gcs.client.upload([]) == MissionResult.ACCEPTED
    assert gcs.client.download() == []


def test_missions_in_lockstep_frozen_and_with_the_wait_hook():
    """Lockstep: a frozen SITL still serves the mission protocol, and MissionClient's on_wait hook
    (TIMESYNC acks, as the offboard process sends) advances simulated time during a transfer."""
    gcs_port, offboard_port = free_udp_port(), free_udp_port()
    with sitl_process(gcs_port=gcs_port, offboard_port=offboard_port, lockstep=True, lockstep_timeout=60,
                      quiet=True) as proc:
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{offboard_port}", source_system=1, source_component=191)
        try:
            assert conn.wait_heartbeat(timeout=10) is not None
            sim_us = [0]

            def on_message(m):
                if m.get_type() == "ODOMETRY":
                    sim_us[0] = max(sim_us[0], int(m.time_usec))
            frozen = MissionClient(conn, timeout=0.5, on_message=on_message)
            assert frozen.upload(mission_global()) == MissionResult.ACCEPTED
            assert frozen.download() == mission_global()
            t_frozen = sim_us[0]
            assert t_frozen <= 20_000          # no ack sent: time stood at the first sync instant
            acked = [0]

            def on_wait():
                if sim_us[0] > acked[0]:
                    conn.mav.timesync_send(0, sim_us[0] * 1000)
                    acked[0] = sim_us[0]
            hooked = MissionClient(conn, timeout=0.5, on_message=on_message, on_wait=on_wait)
            for _ in range(10):
                assert hooked.download() == mission_global()
            assert sim_us[0] > t_frozen + 100_000
        finally:
            conn.close()
        assert proc.alive(), proc.stderr_text()


def test_set_current_and_garbage_on_the_link(gcs):
    items = mission_global()
    gcs.client.upload(items)
    gcs.send(mav.MAVLink_mission_set_current_message(1, 1, 3))
    assert gcs.expect("MISSION_CURRENT", timeout=3).seq in (0, 3)      # the stream may be first
    assert gcs.expect("MISSION_CURRENT", timeout=3).seq == 3
    assert [it.current for it in gcs.client.download()] == [0, 0, 0, 1, 0, 0]
    # Malformed MAVLink: garbage, a frame with a bad CRC, a truncated mission item. The vehicle
    # drops them; the stored mission and the protocol are untouched.
    sitl_addr = next(iter(gcs.conn.clients))      # where the SITL sends from (pymavlink udpin)
    packet = bytearray(item_to_message(bad_item(0, command=31000), 1, 1).pack(mav.MAVLink(None, 255, 190)))
    bad_crc = bytes(packet[:-2]) + bytes([packet[-2] ^ 0xFF, packet[-1]])
    for junk in (b"\x00" * 40, b"\xfd" + bytes(range(60)), bad_crc, bytes(packet[:len(packet) // 2])):
        gcs.conn.port.sendto(junk, sitl_addr)
    assert gcs.client.download() == [it.with_seq(it.seq, current=int(it.seq == 3)) for it in items]
    assert gcs.client.upload(mission_local()) == MissionResult.ACCEPTED
