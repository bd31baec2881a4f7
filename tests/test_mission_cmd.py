"""`quadgp mission ...` (tools/mission_cmd.py) against a MissionServer behind a real UDP link.

The stand-in vehicle does what the SITL's GCS link does: `udpout:` to the ground station's port
with a 5 Hz heartbeat, answering mission messages with a MissionServer. (The same commands
against the real SITL process are in test_sitl_missions.py.)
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
from models.mission import Frame, MissionItem, global_item, local_item, read_mission, read_mission_file, write_mission
from sitl.mission_protocol import MissionServer
from tools.cli import main


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class GcsLinkVehicle(threading.Thread):
    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
        self.server = MissionServer(sysid=1, compid=1)
        self.stop = threading.Event()

    def run(self) -> None:
        next_hb = 0.0
        while not self.stop.is_set():
            if time.monotonic() >= next_hb:
                self.conn.mav.heartbeat_send(2, 12, 1, 0, 3)
                next_hb = time.monotonic() + 0.2
            m = self.conn.recv_match(blocking=True, timeout=0.01)
            if m is not None and m.get_type() != "BAD_DATA":
                self.server.handle(m, self.conn.mav.send)
            self.server.tick()

    def close(self) -> None:
        self.stop.set()
        self.join(timeout=5)
        self.conn.close()


@pytest.fixture
def vehicle():
    port = free_port()
    v = GcsLinkVehicle(port)
    v.start()
    v.url = f"udpin:127.0.0.1:{port}"
    yield v
    v.close()


MISSION = [global_item(0, Cmd.NAV_TAKEOFF, 47.3977420, 8.5455940, 10.0, current=1),
           global_item(1, Cmd.NAV_WAYPOINT, 47.398, 8.546, 12.0),
           MissionItem(2, Frame.MISSION, Cmd.NAV_RETURN_TO_LAUNCH)]
FENCE = [global_item(0, Cmd.NAV_FENCE_CIRCLE_INCLUSION, 47.3977, 8.5456, 0.0, params=(80, 0, 0, 0),
                     frame=Frame.GLOBAL, mission_type=1)]


def cli(*argv) -> int:
    return main(["mission", *argv])


def test_upload_download_clear_waypoints(vehicle, tmp_path, capsys):
    src, out = tmp_path / "m.waypoints", tmp_path / "back.waypoints"
    write_mission(src, MISSION)
    assert cli("upload", str(src), "--connect", vehicle.url) == 0
    assert "MAV_MISSION_ACCEPTED (0): accepted" in capsys.readouterr().out
    assert vehicle.server.items(0) == MISSION
    assert cli("download", "-o", str(out), "--connect", vehicle.url) == 0
    assert read_mission(out) == MISSION
    assert cli("clear", "--connect", vehicle.url) == 0
    assert vehicle.server.items(0) == []


def test_plan_with_fence_round_trip(vehicle, tmp_path):
    src, out = tmp_path / "m.plan", tmp_path / "back.plan"
    write_mission(src, MISSION + FENCE)
    assert cli("upload", str(src), "--connect", vehicle.url) == 0
    assert vehicle.server.items(1) == FENCE
    assert cli("download", "-o", str(out), "--connect", vehicle.url) == 0
    assert read_mission_file(out) == {0: MISSION, 1: FENCE, 2: []}
    assert cli("clear", "--type", "all", "--connect", vehicle.url) == 0
    assert vehicle.server.items(0) == vehicle.server.items(1) == []


def test_rejection_is_reported_in_words_and_mission_kept(vehicle, tmp_path, capsys):
    good, bad = tmp_path / "good.waypoints", tmp_path / "bad.waypoints"
    write_mission(good, MISSION)
    assert cli("upload", str(good), "--connect", vehicle.url) == 0
    write_mission(bad, [local_item(0, Cmd.NAV_TAKEOFF, 0, 0, -5, current=1), local_item(1, Cmd.NAV_WAYPOINT, 1, 1, 4.0)])
    capsys.readouterr()
    assert cli("upload", str(bad), "--connect", vehicle.url) == 1
    err = capsys.readouterr().err
    assert "MAV_MISSION_INVALID_PARAM7 (12)" in err and "vehicle says" in err and "below home" in err
    assert vehicle.server.items(0) == MISSION


def test_broken_file_is_refused_before_connecting(tmp_path, capsys):
    bad = tmp_path / "broken.waypoints"
    bad.write_text("QGC WPL 110\n0\t1\t3\t16\t0\t0\t0\n")
    assert cli("upload", str(bad), "--connect", "udpin:127.0.0.1:9") == 2
    assert "broken.waypoints:2" in capsys.readouterr().err


def test_no_vehicle_says_what_to_do(tmp_path, capsys):
    assert cli("clear", "--connect", f"udpin:127.0.0.1:{free_port()}", "--heartbeat-timeout", "0.3") == 1
    assert "is the SITL running" in capsys.readouterr().err


def test_check_offline(tmp_path, capsys):
    good, bad = tmp_path / "good.plan", tmp_path / "bad.waypoints"
    write_mission(good, MISSION + FENCE)
    assert cli("check", str(good)) == 0
    write_mission(bad, [MissionItem(0, Frame.GLOBAL_RELATIVE_ALT, 31000, 1)])
    assert cli("check", str(bad)) == 1
    assert "MAV_MISSION_UNSUPPORTED" in capsys.readouterr().out


def test_survey_plan_passes_check_and_uploads_every_item(vehicle, tmp_path, capsys):
    """A QGC survey (a ComplexItem of 22 transect waypoints, camera triggers every 30 m): `mission
    check` passes, and the upload stores the flattened items."""
    import json
    from tests.test_mission_files import qgc_survey_plan
    path = tmp_path / "survey.plan"
    path.write_text(json.dumps(qgc_survey_plan()))
    assert cli("check", str(path)) == 0
    out = capsys.readouterr().out
    assert "mission: 47 items: ok" in out and "planned home: 47.3977420, 8.5455940, 488 m AMSL" in out
    assert cli("upload", str(path), "--connect", vehicle.url) == 0
    stored = vehicle.server.items(0)
    assert len(stored) == 47 and stored == read_mission(path)
    assert sum(it.command == Cmd.DO_SET_CAM_TRIGG_DIST for it in stored) == 22


def test_wpl_home_line_file_loads(vehicle, tmp_path, capsys):
    """Line 0 (frame 0, AMSL) is the planned home, as QGC reads it; --wpl-line0 item uploads it
    too, as MAVProxy does, and the vehicle accepts the frame-0 item."""
    from tests.test_mission_files import HOME_LINE_WPL
    path = tmp_path / "mp.waypoints"
    path.write_text(HOME_LINE_WPL)
    assert cli("upload", str(path), "--connect", vehicle.url) == 0
    assert "line 0" in capsys.readouterr().out
    assert [it.command for it in vehicle.server.items(0)] == [22, 16, 177, 21]
    assert cli("upload", str(path), "--wpl-line0", "item", "--connect", vehicle.url) == 0
    stored = vehicle.server.items(0)
    assert len(stored) == 5 and stored[0].frame == Frame.GLOBAL and stored[0].z == 488.0


def test_check_refuses_amsl_below_planned_home(tmp_path, capsys):
    path = tmp_path / "low.waypoints"
    path.write_text("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\t47.3977420\t8.5455940\t488.0\t1\n"
                    "1\t0\t0\t16\t0\t0\t0\t0\t47.3980000\t8.5460000\t480.0\t1\n")
    assert cli("check", str(path)) == 1
    assert "8.0 m below the planned home" in capsys.readouterr().out
