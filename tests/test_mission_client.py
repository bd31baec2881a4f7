"""offboard.mission_client against sitl.mission_protocol over real UDP sockets (no SITL process).

A small vehicle thread owns a pymavlink `udpin:` endpoint and a MissionServer; it can drop
chosen messages so the client's and the server's retries are exercised on a real wire.
"""
from __future__ import annotations

import os
import socket
import threading
import time

os.environ["MAVLINK20"] = "1"

import pytest
from pymavlink import mavutil

from models.px4 import Cmd
from models.mission import MissionResult, global_item, local_item
from offboard.mission_client import MissionClient, MissionError, MissionRejected, MissionTimeout
from sitl.mission_protocol import MissionServer


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakeVehicle(threading.Thread):
    """A MissionServer behind a udpin endpoint; `drop(msg) -> bool` loses inbound messages."""

    def __init__(self, port: int, drop=None, **server_kw):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=1, source_component=1)
        self.server = MissionServer(sysid=1, compid=1, **server_kw)
        self.drop = drop or (lambda m: False)
        self.stop = threading.Event()
        self.received: list[str] = []

    def run(self) -> None:
        while not self.stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.01)
            if m is not None and m.get_type() != "BAD_DATA":
                self.received.append(m.get_type())
                if not self.drop(m):
                    self.server.handle(m, self.conn.mav.send)
            self.server.tick()

    def close(self) -> None:
        self.stop.set()
        self.join(timeout=5)
        self.conn.close()


@pytest.fixture
def link():
    made = []

    def make(drop=None, timeout=0.3, **server_kw):
        port = free_port()
        vehicle = FakeVehicle(port, drop, **server_kw)
        vehicle.start()
        gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        made.append((vehicle, gcs))
        return vehicle, MissionClient(gcs, timeout=timeout, retries=3)
    yield make
    for vehicle, gcs in made:
        vehicle.close()
        gcs.close()


MISSION = [global_item(0, Cmd.NAV_TAKEOFF, 47.3977420, 8.5455940, 10.0, current=1),
           global_item(1, Cmd.NAV_WAYPOINT, 47.398, 8.546, 12.0),
           global_item(2, Cmd.NAV_LAND, 47.3977, 8.5456, 0.0)]
LOCAL = [local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -5.0, current=1), local_item(1, Cmd.NAV_WAYPOINT, 12.5, -3.25, -6.0)]


@pytest.mark.parametrize("items", [MISSION, LOCAL])
def test_upload_download_clear(link, items):
    vehicle, client = link()
    assert client.upload(items) == MissionResult.ACCEPTED
    assert vehicle.server.items(0) == items
    assert client.download() == items
    assert client.clear() == MissionResult.ACCEPTED
    assert vehicle.server.items(0) == [] and client.download() == []


def test_rejection_names_the_result_and_keeps_the_mission(link):
    vehicle, client = link()
    client.upload(MISSION)
    bad = MISSION[:1] + [global_item(1, 31000, 47.398, 8.546, 12.0)]
    with pytest.raises(MissionRejected, match=r"MAV_MISSION_UNSUPPORTED \(3\)") as e:
        client.upload(bad)
    assert e.value.result == MissionResult.UNSUPPORTED
    assert client.download() == MISSION


def test_lost_messages_are_recovered_by_retries(link):
    lost = {"MISSION_COUNT": 1, "MISSION_ITEM_INT": 2, "MISSION_REQUEST_LIST": 1, "MISSION_REQUEST_INT": 1}

    def drop(m):
        if lost.get(m.get_type(), 0) > 0:
            lost[m.get_type()] -= 1
            return True
        return False
    vehicle, client = link(drop)
    assert client.upload(MISSION) == MissionResult.ACCEPTED
    assert client.download() == MISSION
    assert all(v == 0 for v in lost.values())


def test_silent_vehicle_times_out_with_advice(link):
    vehicle, client = link(drop=lambda m: m.get_type().startswith("MISSION"), timeout=0.1)
    t0 = time.monotonic()
    with pytest.raises(MissionTimeout, match="is the vehicle running"):
        client.upload(MISSION)
    assert vehicle.received.count("MISSION_COUNT") == 4        # first send + 3 retries
    with pytest.raises(MissionTimeout):
        client.download()
    assert time.monotonic() - t0 < 30


def test_on_wait_hook_runs_and_bad_items_are_refused_locally(link):
    vehicle, client = link()
    calls = []
    client.on_wait = lambda: calls.append(1)
    client.upload(MISSION)
    assert calls
    with pytest.raises(MissionError, match="renumber"):
        client.upload([MISSION[1]])
