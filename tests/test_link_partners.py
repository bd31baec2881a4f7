"""One partner per link, against real processes: a stranger on the same machine (127.0.0.1 only)
sprays, speaks first and fuzzes, and the flights and the ground station do not notice.

- A stranger sprays 20,000 datagrams at each of the three ports of a flight (the SITL's offboard
  and GCS sockets, the offboard process's port): valid foreign HEARTBEATs (another vehicle, a
  ground station, a companion, even "system 1 component 1"), commands, setpoints, parameter and
  mission writes, lockstep acks, and junk, from the moment the companion has found its vehicle to
  the landing. Lemniscate at 5 m/s, lockstep and real time: the flights complete, their RMS stays
  within 1.2 x the clean flight's (lockstep: the same to the bit), the stranger receives nothing.
- A stranger speaks first to a fresh SITL: the companion (offboard.link.VehicleLink) still finds
  its vehicle and is answered, a ground station still gets telemetry without gaps above 0.5 s.
- 10^5 fuzzed datagrams per SITL port: a ground station's telemetry has no gap above 0.5 s and
  no handler raised.

Telemetry gaps are measured in the vehicle's own clock (ODOMETRY.time_usec as received), which
counts what never arrived, not how busy this machine is (no test asserts wall-clock speed).
The SITL's sockets are ephemeral ports: found from /proc (Linux), as `ss -uanp` would.
"""
from __future__ import annotations

import math
import os
import random
import re
import socket
import struct
import threading
import time
from pathlib import Path

os.environ["MAVLINK20"] = "1"

import pytest
from pymavlink.dialects.v20 import common as mav

from offboard.link import VehicleLink
from models.params import load_params
from processes import MavPeer, sitl_process
from tools.processes import free_udp_port
from tools.evaluation import evaluate_flight
from tools.fly_cmd import FlightSetup, open_flight

pytestmark = pytest.mark.timeout(400)

SPEED = 5.0
SPRAY_PER_PORT = 20_000
FUZZ_PER_PORT = 100_000


# -- the stranger -----------------------------------------------------------------------------
def udp_addresses(pid: int) -> list[tuple[str, int]]:
    """The local addresses of a process's UDP sockets (from /proc, as `ss -uanp` finds them)."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    out = []
    with open("/proc/net/udp") as f:
        for line in f.readlines()[1:]:
            col = line.split()
            if col[9] in inodes:
                ip_hex, port_hex = col[1].split(":")
                out.append((socket.inet_ntoa(struct.pack("<I", int(ip_hex, 16))), int(port_hex, 16)))
    return out


def sitl_sockets(pid: int, timeout: float = 20.0) -> list[tuple[str, int]]:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        got = udp_addresses(pid)
        if len(got) >= 2:
            return got
        time.sleep(0.05)
    raise AssertionError(f"the SITL (pid {pid}) opened no two UDP sockets within {timeout} s")


def _valid() -> list[bytes]:
    """Valid frames of every identity a stranger may pose as, for the vehicle and for the companion."""
    def enc(sysid, compid):
        return mav.MAVLink(None, sysid, compid)
    nan = math.nan
    armed = mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mav.MAV_MODE_FLAG_SAFETY_ARMED
    frames = []
    for sysid, compid in ((200, 190), (1, 191), (200, 1), (245, 190)):
        e = enc(sysid, compid)
        frames += [m.pack(e) for m in (
            mav.MAVLink_heartbeat_message(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3),
            mav.MAVLink_heartbeat_message(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0, 4),
            mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, armed, 6 << 16, 4, 3),
            mav.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0),     # force disarm
            mav.MAVLink_command_long_message(1, 1, 176, 0, 1, 4, 6, 0, 0, 0, 0),         # AUTO.LAND
            mav.MAVLink_command_long_message(1, 1, 21, 0, 0, 0, 0, nan, nan, nan, nan),  # NAV_LAND
            mav.MAVLink_set_attitude_target_message(0, 1, 1, 128, [1, 0, 0, 0], 3.0, -3.0, 0, 0.0),
            mav.MAVLink_set_mode_message(1, mav.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, (4 << 16) | (3 << 24)),
            mav.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 9.0, 9),
            mav.MAVLink_mission_clear_all_message(1, 1, 0),
            mav.MAVLink_mission_count_message(1, 1, 3, 0),
            mav.MAVLink_timesync_message(0, 10**15),                                   # a lockstep ack far ahead
            mav.MAVLink_timesync_message(0, 0),
        )]
    # the vehicle's identity, at the companion: a vehicle somewhere else, armed, in another mode
    e = enc(1, 1)
    frames += [mav.MAVLink_odometry_message(10**9, 1, 12, 50.0, -50.0, -20.0, [0.0, 1.0, 0.0, 0.0], 9, 9, 9, 3, 3, 3,
                                            [nan] * 21, [nan] * 21, 0, 0, 0).pack(e),
               mav.MAVLink_command_ack_message(176, 4).pack(e),
               mav.MAVLink_statustext_message(2, b"stranger").pack(e)]
    return frames


def datagram_pool(seed: int, n: int = 2000) -> list[bytes]:
    """Valid foreign frames (alone and several per datagram) and junk: random bytes, truncated
    frames, bad CRCs, unknown message ids."""
    rng = random.Random(seed)
    valid = _valid()
    pool = []
    for i in range(n):
        kind = i % 6
        f = rng.choice(valid)
        if kind in (0, 1):
            pool.append(f)
        elif kind == 2:
            pool.append(b"".join(rng.choice(valid) for _ in range(rng.randrange(2, 6))))
        elif kind == 3:
            pool.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 300))))
        elif kind == 4:
            pool.append(f[: rng.randrange(1, len(f))])
        else:
            b = bytearray(f)
            b[-1 - rng.randrange(2)] ^= 1 + rng.randrange(255)
            pool.append(bytes(b))
    return pool


class Stranger:
    """Sprays datagrams from its own sockets at targets (a thread), and counts every datagram
    that comes back to any of them."""

    def __init__(self, seed: int = 0, sockets: int = 2):
        self.pool = datagram_pool(seed)
        self.socks = []
        for _ in range(sockets):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.bind(("127.0.0.1", 0))
            s.setblocking(False)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            self.socks.append(s)
        self.sent = 0
        self.received = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _collect(self) -> None:
        for s in self.socks:
            while True:
                try:
                    s.recvfrom(65535)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    continue        # ICMP port unreachable for an earlier send: not a datagram
                self.received += 1

    def send(self, targets, count_per_target: int, batch: int = 50, pause: float = 0.0) -> None:
        """Blocking: count_per_target datagrams to each target, `batch` at a time."""
        i = 0
        while i < count_per_target and not self._stop.is_set():
            for _ in range(batch):
                d = self.pool[(self.sent + i) % len(self.pool)]
                for t in targets:
                    try:
                        self.socks[i % len(self.socks)].sendto(d, t)
                    except OSError:
                        pass   # a full buffer or a closed port (ECONNREFUSED): spraying goes on
                    self.sent += 1
                i += 1
            self._collect()
            if pause:
                time.sleep(pause)

    def start(self, targets, count_per_target: int, pause: float) -> None:
        self._thread = threading.Thread(target=self.send, args=(targets, count_per_target, 50, pause), daemon=True)
        self._thread.start()

    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def stop(self) -> None:
        if not self.socks:
            return
        self._stop.set()
        if self._thread is not None:
            self._thread.join(30)
        time.sleep(0.2)
        self._collect()
        for s in self.socks:
            s.close()
        self.socks = []


# -- flights ----------------------------------------------------------------------------------
def _wait_text(path: Path, text: str, proc, timeout: float = 120.0) -> None:
    end = time.monotonic() + timeout
    while text not in path.read_text(errors="replace"):
        assert proc.poll() is None, path.read_text(errors="replace")[-2000:]
        assert time.monotonic() < end, f"no {text!r} in {path} within {timeout} s"
        time.sleep(0.02)


def fly(tmp: Path, name: str, lockstep: bool, spray: bool) -> dict:
    """The 5 m/s lemniscate (nominal MPC, seed 1); with spray, a stranger at all three ports from
    'vehicle found' to the end. The summary, with the stranger's counts."""
    p_off = free_udp_port()
    setup = FlightSetup(out=tmp / name, max_speed=SPEED, controller="nominal", seed=1, lockstep=lockstep,
                        offboard_port=p_off, timeout=240.0)
    stranger = Stranger(seed=7) if spray else None
    flight, _ = open_flight(setup)
    with flight:
        flight.start()
        if stranger is not None:
            # from the moment the companion has its vehicle: before that a stranger posing as the
            # vehicle would win a udpin link, as it would with PX4 and MAVSDK (docs/offboard.md)
            _wait_text(flight.paths.offboard_log, "vehicle found", flight.offboard)
            targets = sitl_sockets(flight.sitl.pid) + [("127.0.0.1", p_off)]
            # paced to end within the flight (lockstep flies faster than real time: about 6x since the
            # compiled per-tick paths, when a 0.008 s pause outlasted the flight)
            stranger.start(targets, SPRAY_PER_PORT, pause=0.003 if lockstep else 0.04)
        try:
            code = flight.wait(setup.timeout)
        finally:
            if stranger is not None:
                stranger.stop()
    s = evaluate_flight(flight.paths.log, flight.paths.truth, flight.paths.offboard_out).summary()
    s["offboard_exit_code"] = code
    s["sitl_log"] = flight.paths.sitl_log.read_text(errors="replace")
    if stranger is not None:
        s["stranger_sent"], s["stranger_received"] = stranger.sent, stranger.received
    return s


def _stats(stderr: str, link: str) -> dict[str, int]:
    m = re.search(rf"{link}: (\d+) msgs, (\d+) bad, (\d+) unknown, (\d+) unsigned.*?, (\d+) handler errors, "
                  rf"(\d+) stranger datagrams", stderr)
    assert m, stderr[-2000:]
    return dict(zip(("msgs", "bad", "unknown", "unsigned", "handler_errors", "strangers"), map(int, m.groups())))


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "real-time"])
def test_a_stranger_spraying_during_a_flight_changes_nothing(tmp_path, lockstep):
    clean = fly(tmp_path, "clean", lockstep, spray=False)
    sprayed = fly(tmp_path, "sprayed", lockstep, spray=True)
    print(f"\n{'lockstep' if lockstep else 'real time'}: RMS clean {clean['rms_error'] * 1e3:.2f} mm, "
          f"sprayed {sprayed['rms_error'] * 1e3:.2f} mm; stranger sent {sprayed['stranger_sent']}, "
          f"received {sprayed['stranger_received']}")
    for s in (clean, sprayed):
        assert s["offboard_exit_code"] == 0, s["events"]
        assert any("landed and disarmed" in e for e in s["events"]), s["events"]
    assert sprayed["stranger_sent"] >= 3 * SPRAY_PER_PORT * 0.99, sprayed["stranger_sent"]
    assert sprayed["stranger_received"] == 0
    assert sprayed["rms_error"] <= 1.2 * clean["rms_error"], (sprayed["rms_error"], clean["rms_error"])
    if lockstep:
        # lockstep is deterministic and a stranger's datagrams are dropped unread: the same flight
        assert sprayed["rms_error"] == clean["rms_error"]
    off, gcs = _stats(sprayed["sitl_log"], "offboard"), _stats(sprayed["sitl_log"], "gcs")
    assert off["strangers"] > 0 and gcs["strangers"] > 0 and off["handler_errors"] == gcs["handler_errors"] == 0
    assert "ignored stranger" in sprayed["sitl_log"]
    assert not any("vehicle: offboard link: partner" in e and "(1/191)" not in e for e in sprayed["events"])


class GapMeter:
    """The largest gap (s, the vehicle's clock) between the ODOMETRY packets a peer receives."""

    def __init__(self, peer: MavPeer):
        self.peer = peer
        self.last: float | None = None
        self.gap = 0.0
        self.texts: list[str] = []

    def read(self, sim_seconds: float, wall_timeout: float = 60.0) -> None:
        t0 = None
        end = time.monotonic() + wall_timeout
        while time.monotonic() < end:
            m = self.peer.recv(0.5)
            if m is None:
                continue
            if m.get_type() == "STATUSTEXT":
                self.texts.append(m.text)
            if m.get_type() != "ODOMETRY":
                continue
            t = m.time_usec * 1e-6
            if self.last is not None:
                self.gap = max(self.gap, t - self.last)
            self.last = t
            t0 = t if t0 is None else t0
            if t - t0 >= sim_seconds:
                return
        raise AssertionError(f"less than {sim_seconds} s of telemetry in {wall_timeout} s")


def test_a_stranger_speaking_first_does_not_capture_the_links():
    po, pg = free_udp_port(), free_udp_port()
    stranger = Stranger(seed=3)
    link = gcs = None
    try:
        with sitl_process(offboard_port=po, gcs_port=pg, speed=1) as proc:
            targets = sitl_sockets(proc.pid)
            stranger.send(targets, 2000)               # before anyone else: every identity, and junk
            time.sleep(0.5)
            stranger.start(targets, 10**9, pause=0.01)   # and it keeps talking
            # the companion, as the offboard process opens it, finds its vehicle and is answered
            link = VehicleLink(f"udpin:127.0.0.1:{po}",
                               max_collective_thrust=load_params("hummingbird").max_collective_thrust)
            link.wait_heartbeat(10.0)
            assert link.udp.vehicle_address in targets
            link.send_command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
            end = time.monotonic() + 10.0
            while mav.MAV_CMD_REQUEST_MESSAGE not in link.status.acks:
                assert time.monotonic() < end, "the vehicle did not answer its companion"
                link.poll()
                link.select(0.05)
            assert link.status.acks[mav.MAV_CMD_REQUEST_MESSAGE][0] == 0
            # a ground station gets its telemetry without gaps and is answered
            gcs = MavPeer(pg)
            gcs.wait("HEARTBEAT", 10)
            assert gcs.command(31999) == mav.MAV_RESULT_UNSUPPORTED
            meter = GapMeter(gcs)
            meter.read(3.0)
            print(f"\nstranger first: largest GCS telemetry gap {meter.gap * 1e3:.0f} ms, stranger sent {stranger.sent}")
            assert meter.gap < 0.5
            stranger.stop()
            assert stranger.received == 0
            assert proc.terminate() == 0
            err = proc.stderr_text()
        assert _stats(err, "offboard")["strangers"] > 0 and _stats(err, "gcs")["strangers"] > 0
    finally:
        stranger.stop()
        for p in (link, gcs):
            if p is not None:
                p.close()


def test_fuzzing_every_sitl_port_leaves_the_ground_station_its_telemetry():
    po, pg = free_udp_port(), free_udp_port()
    off, gcs = MavPeer(po, 1, 191), MavPeer(pg)
    stranger = Stranger(seed=11)
    try:
        with sitl_process(offboard_port=po, gcs_port=pg, speed=1) as proc:
            gcs.wait("HEARTBEAT", 20)
            assert gcs.command(31999) == mav.MAV_RESULT_UNSUPPORTED          # the GCS has its link
            off.wait("HEARTBEAT", 10)
            off.mav.timesync_send(0, 1)                                      # the companion its own
            targets = sitl_sockets(proc.pid)
            stranger.start(targets, FUZZ_PER_PORT, pause=0.001)
            meter = GapMeter(gcs)
            while stranger.running():
                meter.read(0.2)
            sent = stranger.sent
            stranger.stop()
            meter.read(1.0)
            print(f"\nfuzz: {sent} datagrams, largest GCS telemetry gap {meter.gap * 1e3:.0f} ms, "
                  f"stranger received {stranger.received}")
            assert sent >= 2 * FUZZ_PER_PORT * 0.99
            assert meter.gap < 0.5
            assert stranger.received == 0
            assert gcs.command(31999) == mav.MAV_RESULT_UNSUPPORTED
            # told once per link, not once per datagram
            for name in ("gcs", "offboard"):
                assert len([t for t in meter.texts if t.startswith(f"{name} link: ignored stranger")]) == 1, meter.texts
            assert proc.terminate() == 0
            err = proc.stderr_text()
        for name in ("offboard", "gcs"):
            s = _stats(err, name)
            assert s["handler_errors"] == 0 and s["strangers"] > 0, s
    finally:
        stranger.stop()
        off.close()
        gcs.close()
