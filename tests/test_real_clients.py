"""Real ground-station software against the real SITL process: MAVProxy and MAVSDK-Python.

- MAVProxy (driven through its stdin, as a user types): `wp load` a QGC WPL 110 file, `wp list`
  and `wp save` it back, `arm throttle`, switch modes (MISSION, HOLD) with DO_SET_MODE, disarm.
- MAVSDK-Python (the gRPC API, mavsdk<4, whose wheel ships mavsdk_server): connect, telemetry
  (position, health), mission_raw upload and download, arm, offboard with set_attitude_rate, and
  mission_raw.mission_progress advancing while the vehicle climbs through the take-off item in
  OFFBOARD.

Both are dev dependencies (a missing one fails, not skips); every wait is bounded and every
child process is killed.
"""
from __future__ import annotations

import asyncio
import math
import os
import re
import shutil
import socket
import subprocess
import threading
import time
import warnings

os.environ["MAVLINK20"] = "1"

import pytest
from pymavlink import mavutil

from models.px4 import Cmd
from models.mission import Frame, MissionItem, global_item, read_mission, write_mission
from offboard.mission_client import MissionClient
from processes import sitl_process
from tools.processes import free_udp_port

MAVPROXY = shutil.which("mavproxy.py")

# Coordinates with at most 6 decimals: MAVProxy's `wp save` prints lat/lon with %f.
MISSION = [global_item(0, Cmd.NAV_TAKEOFF, 47.397742, 8.545594, 5.0, current=1),
           global_item(1, Cmd.NAV_WAYPOINT, 47.397800, 8.545700, 6.0, params=(0.0, 0.0, 0.0, math.nan)),
           MissionItem(2, Frame.MISSION, Cmd.NAV_RETURN_TO_LAUNCH, 0, 1)]


def assert_same_within_truncation(got: list[MissionItem], want: list[MissionItem]) -> None:
    """Equal, except that MAVProxy turns degrees into degE7 with int() (truncation), not round():
    47.3978 can arrive as 473977999. Allow that 1e-7 deg (1 cm), nothing else."""
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert abs(g.x - w.x) <= 1 and abs(g.y - w.y) <= 1, (g, w)
        assert MissionItem(**{**g.__dict__, "x": w.x, "y": w.y}) == w


class Console:
    """A child process driven through stdin, its output searched like pexpect does (no tty needed)."""

    def __init__(self, argv: list[str], cwd, env):
        self.proc = subprocess.Popen(argv, cwd=cwd, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT)
        self.text = ""
        self.mark = 0
        self.eof = False
        self._cond = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        while True:
            chunk = os.read(self.proc.stdout.fileno(), 4096)
            if not chunk:
                with self._cond:
                    self.eof = True
                    self._cond.notify_all()
                return
            with self._cond:
                self.text += chunk.decode(errors="replace")
                self._cond.notify_all()

    def send(self, line: str) -> None:
        self.proc.stdin.write((line + "\n").encode())
        self.proc.stdin.flush()

    def expect(self, pattern: str, timeout: float = 10.0) -> re.Match:
        """The first match of `pattern` in the output after the previous match."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                m = rx.search(self.text, self.mark)
                if m:
                    self.mark = m.end()
                    return m
                left = deadline - time.monotonic()
                if left <= 0 or self.eof:
                    raise AssertionError(f"no {pattern!r} within {timeout} s (exited: {self.eof}); "
                                         f"output:\n{self.text[-3000:]}")
                self._cond.wait(min(left, 0.2))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(10)


def mavproxy(cwd, gcs_port: int) -> "Console":
    """MAVProxy on the GCS link, as a user starts it, once it has seen the vehicle."""
    env = dict(os.environ, HOME=str(cwd), PYTHONUNBUFFERED="1", MAVLINK20="1")
    mp = Console([MAVPROXY, f"--master=udpin:127.0.0.1:{gcs_port}", "--no-state",
                  "--default-modules=wp,mode,arm,cmdlong,param"], cwd=cwd, env=env)
    try:
        mp.expect(r"Detected vehicle 1:1", timeout=20)
    except BaseException:
        mp.close()
        raise
    return mp


def test_mavproxy_wp_load_list_arm_modes(tmp_path):
    assert MAVPROXY, "mavproxy.py is not on PATH: MAVProxy is a dev dependency (pip install -e .[dev])"
    gcs_port, offboard_port = free_udp_port(), free_udp_port()
    wp = tmp_path / "mission.waypoints"
    write_mission(wp, MISSION)
    with sitl_process(gcs_port=gcs_port, offboard_port=offboard_port, quiet=True) as sitl:
        mp = mavproxy(tmp_path, gcs_port)
        try:
            mp.expect(r"Mode LOITER")                              # PX4 AUTO.LOITER decoded as LOITER
            mp.send(f"wp load {wp.name}")
            mp.expect(r"Loaded 3 waypoints")
            mp.expect(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED")
            mp.send("wp list")
            mp.expect(r"Requesting 3 waypoints")
            mp.expect(r"22 6 47\.3977420000 8\.5455940000 5\.0+ .*cur=1")
            mp.expect(r"16 6 47\.397(8000|7999)\d+ 8\.545(7000|6999)\d+ 6\.0+ ")
            mp.expect(r"20 2 0\.0+ 0\.0+ 0\.0+ ")
            mp.send("wp save saved.waypoints")
            mp.expect(r"Saved 3 waypoints")
            assert_same_within_truncation(read_mission(tmp_path / "saved.waypoints"), MISSION)
            mp.send("arm throttle")
            mp.expect(r"COMPONENT_ARM_DISARM: ACCEPTED")
            mp.expect(r"\bARMED")
            mp.send("long DO_SET_MODE 1 4 4")                      # `mode MISSION` is broken for PX4 in MAVProxy
            mp.expect(r"DO_SET_MODE: ACCEPTED")
            mp.expect(r"Mode MISSION")
            mp.send("long DO_SET_MODE 1 4 3")
            mp.expect(r"Mode LOITER")
            mp.send("disarm force")
            mp.expect(r"DISARMED")
            mp.send("exit")      # MAVProxy may linger after exit (its module threads): close() kills it
        finally:
            mp.close()
        # The vehicle really stores what MAVProxy loaded: read it back over the other link.
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{offboard_port}", source_system=253)
        try:
            assert conn.wait_heartbeat(timeout=10) is not None
            assert_same_within_truncation(MissionClient(conn, timeout=0.5).download(), MISSION)
        finally:
            conn.close()
        assert sitl.alive(), sitl.stderr_text()


# A QGC WPL 110 file as MAVProxy, QGC and Mission Planner write it: line 0 is the home position in
# MAV_FRAME_GLOBAL (0) with its AMSL altitude, current = 1. PX4 stores frame-0 items, and so must we.
WPL_WITH_HOME = """QGC WPL 110
0\t1\t0\t16\t0.000000\t0.000000\t0.000000\t0.000000\t47.397742\t8.545594\t{home_alt:.6f}\t1
1\t0\t3\t22\t0.000000\t0.000000\t0.000000\t0.000000\t47.397742\t8.545594\t5.000000\t1
2\t0\t3\t16\t0.000000\t0.000000\t0.000000\t0.000000\t47.397800\t8.545700\t6.000000\t1
3\t0\t2\t20\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t0.000000\t1
"""


def test_mavproxy_wp_load_of_a_file_with_a_frame_0_home_line(tmp_path):
    """`wp load` of a WPL file whose line 0 is the home in frame 0 (AMSL): accepted, and listed and
    saved back identically (issue #12; it was refused with "item 0: frame 0 not supported")."""
    assert MAVPROXY, "mavproxy.py is not on PATH: MAVProxy is a dev dependency (pip install -e .[dev])"
    gcs_port, offboard_port = free_udp_port(), free_udp_port()
    wp = tmp_path / "home.waypoints"
    wp.write_text(WPL_WITH_HOME.format(home_alt=488.0))
    with sitl_process(gcs_port=gcs_port, offboard_port=offboard_port, quiet=True) as sitl:
        mp = mavproxy(tmp_path, gcs_port)
        try:
            mp.send(f"wp load {wp.name}")
            mp.expect(r"Loaded 4 waypoints")
            mp.expect(r"Got MISSION_ACK: TYPE_MISSION: ACCEPTED")
            mp.send("wp list")
            mp.expect(r"Requesting 4 waypoints")
            mp.expect(r"16 0 47\.39774(20000|19999)\d* 8\.54559(40000|39999)\d* 488\.0+ ")
            mp.send("wp save saved.waypoints")
            mp.expect(r"Saved 4 waypoints")
            mp.send("exit")
        finally:
            mp.close()
        want = [line.split("\t") for line in wp.read_text().splitlines()[1:]]
        got = [line.split("\t") for line in (tmp_path / "saved.waypoints").read_text().splitlines()[1:]]
        assert len(got) == len(want) == 4
        for g, w in zip(got, want):
            assert [int(v) for v in g[:4]] == [int(v) for v in w[:4]], (g, w)       # seq, current, frame, command
            # values as MAVProxy prints them; lat/lon within its int() truncation to degE7 (1e-7 deg)
            assert all(abs(float(a) - float(b)) <= 1.01e-7 for a, b in zip(g[4:], w[4:])), (g, w)
        assert sitl.alive(), sitl.stderr_text()


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _import_mavsdk():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)   # "renamed to mavsdk-grpc": same API
        try:
            import mavsdk
        except ImportError as e:   # a dev dependency: missing is a broken install, not a skip
            raise AssertionError("mavsdk<4 is a dev dependency: pip install -e .[dev]") from e
        return mavsdk


async def _first(stream, pred=lambda v: True):
    async for v in stream:
        if pred(v):
            return v


async def _mavsdk_session(grpc_port: int) -> dict:
    from mavsdk import System
    from mavsdk.mission_raw import MissionItem as RawItem
    from mavsdk.offboard import AttitudeRate
    from mavsdk.telemetry import FlightMode
    out: dict = {}
    drone = System(mavsdk_server_address="127.0.0.1", port=grpc_port)
    await drone.connect()
    await _first(drone.core.connection_state(), lambda s: s.is_connected)
    out["position"] = await _first(drone.telemetry.position())
    out["health"] = await _first(drone.telemetry.health(), lambda h: h.is_global_position_ok and h.is_home_position_ok)
    raw = [RawItem(it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1, it.param2, it.param3,
                   it.param4, int(it.x), int(it.y), it.z, it.mission_type) for it in MISSION]
    await drone.mission_raw.upload_mission(raw)
    out["downloaded"] = await drone.mission_raw.download_mission()
    await drone.action.arm()
    out["armed"] = await _first(drone.telemetry.armed(), bool)
    await drone.offboard.set_attitude_rate(AttitudeRate(0.0, 0.0, 0.0, 0.5))
    await drone.offboard.start()
    out["mode"] = await _first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.OFFBOARD)
    # Collective thrust 0.5 is above hover: the vehicle flies the rate setpoints and climbs.
    out["climbed"] = await _first(drone.telemetry.position(), lambda p: p.relative_altitude_m > 1.0)
    # In OFFBOARD the vehicle reports mission progress as in MISSION mode (sitl/mission_progress.py):
    # item 0 (take-off to 5 m) is done once within NAV_ACC_RAD (2 m) of its altitude
    # (one subscription: the stream speaks on changes, a second one could miss the step to 1)
    out["progress"] = []
    async for p in drone.mission_raw.mission_progress():
        out["progress"].append((p.current, p.total))
        if p.current >= 1:
            break
    out["at_progress1"] = await _first(drone.telemetry.position())
    await drone.offboard.stop()
    out["after_stop"] = await _first(drone.telemetry.flight_mode(), lambda m: m == FlightMode.HOLD)
    return out


def test_mavsdk_connect_telemetry_mission_arm_offboard(tmp_path):
    mavsdk = _import_mavsdk()
    server_bin = os.path.join(os.path.dirname(mavsdk.__file__), "bin", "mavsdk_server")
    assert os.access(server_bin, os.X_OK), f"{server_bin}: the mavsdk<4 wheel ships mavsdk_server; reinstall it"
    gcs_port, offboard_port, grpc_port = free_udp_port(), free_udp_port(), free_tcp_port()
    with sitl_process(gcs_port=gcs_port, offboard_port=offboard_port, quiet=True) as sitl:
        server = subprocess.Popen([server_bin, "-p", str(grpc_port), f"udpin://127.0.0.1:{offboard_port}"],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            out = asyncio.run(asyncio.wait_for(_mavsdk_session(grpc_port), timeout=60))
        finally:
            server.kill()
            server.wait(10)
        assert sitl.alive(), sitl.stderr_text()
    pos = out["position"]
    assert pos.latitude_deg == pytest.approx(47.397742, abs=1e-5) and abs(pos.relative_altitude_m) < 0.5
    assert out["health"].is_armable
    got = out["downloaded"]
    assert [(g.seq, g.frame, g.command, g.x, g.y) for g in got] == [(it.seq, it.frame, it.command, it.x, it.y)
                                                                    for it in MISSION]
    assert [g.z for g in got] == [it.z for it in MISSION]
    assert out["armed"] and out["climbed"].relative_altitude_m > 1.0
    assert out["progress"][-1] == (1, len(MISSION)) and out["at_progress1"].relative_altitude_m > 2.5
    assert all(total == len(MISSION) and cur in (0, 1) for cur, total in out["progress"])
