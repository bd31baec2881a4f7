"""Both processes from the command line, in either order, in real time (issue #12, item 1).

What a person does with three terminals: ``python -m sitl`` (real time, not lockstep),
``python -m offboard --arm --connect ...`` and ``python -m tools.cli mission upload FILE --connect
...`` (= ``quadgp mission upload``), started as separate processes on a free port pair. Each
flight is a small square at 2.5 m/s flown to the landing: the offboard process exits 0, and the
SITL's truth log ends disarmed on the ground. A ground station listening on the GCS link (opened
once the upload process has gone) sees the vehicle announce the uploaded plan's id in
MISSION_CURRENT.mission_id and report every item reached, in order, while the companion flies it
in OFFBOARD.

Real time on a loaded 2-core machine: every wait is a generous wall-clock bound on something that
must happen (never a measure of speed); the flights are slow and short. The one margin given for
the load: the companion's ``link_timeout`` and the vehicle's ``COM_OF_LOSS_T`` are 2 s instead of
0.5 s and 1 s, so that a process starved of the CPU for a second by other jobs does not end the
flight (these tests are about starting order and missions, not real-time deadlines; with the
defaults, such a stall ends it as it should: link lost, or the vehicle's offboard failsafe).
"""
from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from models.mavlink_ext import MAVLink as ExtMAVLink, plan_id
from models.mission import Cmd, Frame, Home, MissionItem, enu_item, read_mission, write_mission
from offboard.flightlog import load_flight_log
from offboard.settings import DEFAULT_SETTINGS
from sitl.truth_log import load_truth_log
from processes import MavPeer
from tools.processes import REPO, free_udp_port, process_env, start_process, stop_process, wait_for_text

pytestmark = pytest.mark.timeout(420)

HOME = Home(47.397742, 8.545594, 488.0)       # the SITL's default home (sitl/settings.toml)
FLIGHT_TIMEOUT = 180.0                         # wall s for a ~35 s flight, on a loaded machine
LOAD_MARGIN_S = 2.0                            # link_timeout / COM_OF_LOSS_T here (module docstring)


def square_mission(path: Path, side: float, alt: float = 2.0, speed: float = 2.5) -> list[MissionItem]:
    """Take-off, DO_CHANGE_SPEED, a square of ``side`` m (east, then north) back to the start, land,
    in global relative-altitude frames (as QGC writes them)."""
    items = [enu_item(0, Cmd.NAV_TAKEOFF, (0, 0, alt), frame=Frame.GLOBAL_RELATIVE_ALT, home=HOME),
             MissionItem(1, Frame.MISSION, Cmd.DO_CHANGE_SPEED, param1=1.0, param2=speed, param3=-1.0)]
    for e, n in ((side, 0), (side, side), (0, side), (0, 0)):
        items.append(enu_item(len(items), Cmd.NAV_WAYPOINT, (e, n, alt), frame=Frame.GLOBAL_RELATIVE_ALT, home=HOME))
    items.append(enu_item(len(items), Cmd.NAV_LAND, (0, 0, 0), frame=Frame.GLOBAL_RELATIVE_ALT, home=HOME))
    write_mission(path, items, HOME)
    return read_mission(path)


class Terminals:
    """The processes of one test, their files in one folder; always stopped."""

    def __init__(self, out: Path):
        self.out = out
        self.offboard_port, self.gcs_port = free_udp_port(), free_udp_port()
        self.sitl = self.offboard = None
        self.gcs: MavPeer | None = None
        self.gcs_messages: list = []

    def start_sitl(self) -> None:
        cmd = [sys.executable, "-m", "sitl", f"--offboard=udpout:127.0.0.1:{self.offboard_port}",
               f"--gcs=udpout:127.0.0.1:{self.gcs_port}", f"--truth-log={self.out / 'truth.npz'}",
               f"--param=COM_OF_LOSS_T={LOAD_MARGIN_S}"]
        self.sitl = start_process(cmd, self.out / "sitl.log")
        wait_for_text(self.out / "sitl.log", "ready", self.sitl, "sitl", timeout=60)

    def start_offboard(self, *extra: str, arm: bool = True) -> None:
        settings = self.out / "offboard.toml"
        text = DEFAULT_SETTINGS.read_text()
        assert "\nlink_timeout = 0.5 " in text
        settings.write_text(text.replace("\nlink_timeout = 0.5 ", f"\nlink_timeout = {LOAD_MARGIN_S} "))
        cmd = [sys.executable, "-m", "offboard", f"--connect=udpin:127.0.0.1:{self.offboard_port}",
               "--controller=nominal", f"--settings={settings}", f"--log={self.out / 'flight.npz'}", *extra] \
            + (["--arm"] if arm else [])
        self.offboard = start_process(cmd, self.out / "offboard.log", self.out / "offboard.out")
        wait_for_text(self.out / "offboard.log", "listening on", self.offboard, "offboard", timeout=120)

    def offboard_says(self, text: str, timeout: float = 60.0) -> None:
        wait_for_text(self.out / "offboard.log", text, self.offboard, "offboard", timeout=timeout)

    def upload(self, path: Path) -> None:
        """The third terminal: `quadgp mission upload FILE` on the GCS link, to its end."""
        self.close_gcs()
        r = subprocess.run([sys.executable, "-m", "tools.cli", "mission", "upload", str(path),
                            f"--connect=udpin:127.0.0.1:{self.gcs_port}"], cwd=REPO, env=process_env(),
                           capture_output=True, text=True, timeout=90)
        assert r.returncode == 0, f"upload failed ({r.returncode}):\n{r.stdout}\n{r.stderr}"
        assert "accepted" in r.stdout

    def open_gcs(self) -> None:
        """A ground station on the GCS link that decodes MISSION_CURRENT's mission_id extension."""
        self.gcs = MavPeer(self.gcs_port)
        self.gcs.conn.mav = ExtMAVLink(self.gcs.conn, srcSystem=255, srcComponent=190)
        self.gcs.conn.mav.robust_parsing = True
        self.gcs.mav = self.gcs.conn.mav

    def close_gcs(self) -> None:
        if self.gcs is not None:
            self.gcs.close()
            self.gcs = None

    def listen(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while self.gcs is not None and time.monotonic() < end:
            m = self.gcs.recv(0.05)
            if m is not None and m.get_type() in ("MISSION_CURRENT", "MISSION_ITEM_REACHED", "HEARTBEAT"):
                self.gcs_messages.append(m)

    def wait_offboard(self, timeout: float = FLIGHT_TIMEOUT) -> int:
        end = time.monotonic() + timeout
        while self.offboard.poll() is None and time.monotonic() < end:
            self.listen(0.2) if self.gcs is not None else time.sleep(0.2)
        if self.offboard.poll() is None:
            raise AssertionError(f"the offboard process did not finish within {timeout:g} s:" + self.logs())
        return self.offboard.returncode

    def log(self, name: str) -> str:
        return (self.out / f"{name}.log").read_text(errors="replace")[-3000:]

    def logs(self) -> str:
        return "\n--- offboard.log ---\n" + self.log("offboard") + "\n--- sitl.log ---\n" + self.log("sitl")

    def stop(self) -> None:
        self.close_gcs()
        stop_process(self.offboard)
        stop_process(self.sitl)


@pytest.fixture
def terminals(tmp_path):
    t = Terminals(tmp_path)
    try:
        yield t
    finally:
        t.stop()


def _flown_and_landed(t: Terminals, items: list[MissionItem]) -> dict:
    """Exit 0, the flight log's last download is these items, the vehicle landed and disarmed."""
    code = t.wait_offboard()
    assert code == 0, f"offboard exit {code}:" + t.logs()
    stop_process(t.sitl)                       # writes the truth log
    log = load_flight_log(t.out / "flight.npz")
    texts = [e["text"] for e in log["events"]]
    downloads = [x for x in texts if x.startswith("mission downloaded")]
    assert downloads and downloads[-1].endswith(f"(plan id 0x{plan_id(items):08x})"), downloads
    assert any(x == "landed and disarmed" for x in texts)
    truth = load_truth_log(t.out / "truth.npz")
    assert not truth["armed"][-1], "still armed at the end"
    assert abs(truth["x"][-1, 2]) < 0.05, f"not on the ground at the end: z = {truth['x'][-1, 2]:.2f} m"
    return {"log": log, "truth": truth, "events": texts}


def _progress_reported(t: Terminals, items: list[MissionItem]) -> None:
    """The GCS saw the plan's id, every item reached in order, and the mission complete."""
    cur = [m for m in t.gcs_messages if m.get_type() == "MISSION_CURRENT"]
    assert cur, "no MISSION_CURRENT on the GCS link"
    assert all(m.mission_id == plan_id(items) and m.total == len(items) for m in cur), \
        {(m.mission_id, m.total) for m in cur}
    reached = [int(m.seq) for m in t.gcs_messages if m.get_type() == "MISSION_ITEM_REACHED"]
    assert reached == list(range(len(items))), reached
    assert cur[-1].mission_state == 5 and cur[-1].seq == len(items) - 1   # MISSION_STATE_COMPLETE


def _reaches(truth: dict, east: float, north: float, alt: float, tol: float = 0.3) -> bool:
    d = np.linalg.norm(truth["x"][:, 0:3] - np.array([east, north, alt]), axis=1)
    return bool(d.min() < tol)


def test_sitl_first_then_upload_then_offboard(terminals):
    """Terminal 1: the vehicle, running (and sending) for a while; 2: the upload; 3: the companion."""
    t = terminals
    items = square_mission(t.out / "square.plan", side=3.0)
    t.start_sitl()
    time.sleep(5.0)                               # the vehicle has been sending to nobody
    t.upload(t.out / "square.plan")
    t.open_gcs()
    t.start_offboard()
    r = _flown_and_landed(t, items)
    assert "waiting for one to be uploaded" not in "\n".join(r["events"])
    _progress_reported(t, items)
    assert _reaches(r["truth"], 3.0, 3.0, 2.0)


def test_offboard_first_waits_for_vehicle_and_mission(terminals):
    """The companion first: it waits for the vehicle, then (saying so once) for a mission; then the
    upload arrives and is flown."""
    t = terminals
    items = square_mission(t.out / "square.plan", side=3.0)
    t.start_offboard()
    time.sleep(2.0)
    t.start_sitl()
    t.offboard_says("waiting for one to be uploaded")
    time.sleep(2.0)                               # it really waits
    assert t.offboard.poll() is None
    t.upload(t.out / "square.plan")
    t.open_gcs()
    r = _flown_and_landed(t, items)
    assert sum("waiting for one to be uploaded" in x for x in r["events"]) == 1
    _progress_reported(t, items)
    assert _reaches(r["truth"], 3.0, 3.0, 2.0)


def test_new_upload_before_takeoff_replaces_the_reference(terminals):
    """Upload A, the companion downloads it and waits for a ground station to arm; upload B (another
    shape): the companion replaces A with B; arm from the GCS: B is flown, not A."""
    t = terminals
    a = square_mission(t.out / "a.plan", side=3.0)
    b = square_mission(t.out / "b.plan", side=2.0, alt=2.5)
    t.start_sitl()
    t.start_offboard(arm=False)
    t.offboard_says("waiting for one to be uploaded")
    t.upload(t.out / "a.plan")
    t.offboard_says(f"plan id 0x{plan_id(a):08x}")
    t.offboard_says("waiting for a ground station to arm")
    t.upload(t.out / "b.plan")
    t.offboard_says("mission replaced before take-off")
    t.offboard_says(f"plan id 0x{plan_id(b):08x}")
    t.open_gcs()
    t.gcs.wait("HEARTBEAT", timeout=10)           # the vehicle's address known: now it can answer
    assert t.gcs.command(400, 1.0) == 0           # MAV_CMD_COMPONENT_ARM_DISARM: accepted
    r = _flown_and_landed(t, b)
    ref = r["log"]["ref_x"][:, 0:3]

    def ref_through(e, n, alt):
        return float(np.linalg.norm(ref - np.array([e, n, alt]), axis=1).min()) < 0.05
    assert all(ref_through(e, n, 2.5) for e, n in ((2, 0), (2, 2), (0, 2), (0, 0))), "the reference misses B's corners"
    assert not ref_through(3, 3, 2.0), "the reference still holds A"
    assert _reaches(r["truth"], 2.0, 2.0, 2.5) and not _reaches(r["truth"], 3.0, 3.0, 2.0, tol=0.5)


def test_mission_timeout_and_ctrl_c_end_the_wait(terminals):
    """--mission-timeout S: no upload within S s -> exit 2 with what to do. Without it the wait has
    no end, but Ctrl-C ends it (exit 130, the vehicle untouched: disarmed)."""
    import signal
    t = terminals
    t.start_sitl()
    t.start_offboard("--mission-timeout=3")
    code = t.wait_offboard(timeout=90)
    assert code == 2
    text = t.log("offboard")
    assert "no mission was uploaded within --mission-timeout 3 s" in text and "quadgp mission upload" in text
    t.start_offboard()                              # the same port again: the vehicle's partner
    t.offboard_says("waiting for one to be uploaded")
    time.sleep(1.0)
    t.offboard.send_signal(signal.SIGINT)
    assert t.wait_offboard(timeout=30) == 130
    assert "interrupted (vehicle disarmed)" in t.log("offboard")
