"""Helpers for tests that run real processes: a `python -m sitl` that always dies (tools.processes
launches it; free ports come from tools.processes.free_udp_port), MAVLink peers, a lockstep driver.

    with sitl_process(offboard_port=p1, gcs_port=p2, lockstep=True, seed=3) as proc:
        ...

Options become command-line flags (underscores -> dashes, True -> bare flag, lists -> repeated
flag). `offboard_port` / `gcs_port` are shorthands for ``--offboard udpout:127.0.0.1:PORT``.
The process is killed (SIGTERM, then SIGKILL) when the block ends, whatever happened; its stderr
goes to a temporary file whose text is available as `proc.stderr_text()`.
"""
from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import tempfile
from pathlib import Path

from tools.processes import free_udp_port, sitl_command, start_process, stop_process


class SitlProcess:
    def __init__(self, popen: subprocess.Popen, stderr_path: Path):
        self.popen = popen
        self.stderr_path = stderr_path

    @property
    def pid(self) -> int:
        return self.popen.pid

    def stderr_text(self) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")
        except OSError:
            return ""

    def alive(self) -> bool:
        return self.popen.poll() is None

    def terminate(self, timeout: float = 5.0) -> int | None:
        """SIGTERM, wait up to timeout, then SIGKILL. Returns the exit code."""
        return stop_process(self.popen, timeout)


@contextlib.contextmanager
def sitl_process(**options):
    fd, path = tempfile.mkstemp(prefix="sitl-", suffix=".stderr")
    os.close(fd)
    proc = SitlProcess(start_process(sitl_command(**options), Path(path)), Path(path))
    try:
        yield proc
    finally:
        proc.terminate()
        with contextlib.suppress(OSError):
            os.unlink(path)


# -- a pymavlink peer (ground station or offboard side) for tests ------------------------------

class MavPeer:
    """A pymavlink endpoint listening on 127.0.0.1:port (the SITL's udpout sends there)."""

    def __init__(self, port: int, sysid: int = 255, compid: int = 190):
        os.environ["MAVLINK20"] = "1"
        from pymavlink import mavutil
        self.mavutil = mavutil
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=sysid,
                                               source_component=compid, dialect="common")
        self.mav = self.conn.mav
        # a test that looks away for a few seconds must not lose the vehicle's answers to a full buffer
        self.conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.seen: list = []          # observer hook: every message recv() returned, when record=True
        self.record = False

    def close(self) -> None:
        self.conn.close()

    def recv(self, timeout: float = 0.0):
        """One message, or None after timeout wall seconds (0: only what is already here)."""
        import time as _time
        end = _time.monotonic() + timeout
        while True:
            m = self.conn.recv_msg()
            if m is not None and m.get_type() != "BAD_DATA":
                if self.record:
                    self.seen.append(m)
                return m
            left = end - _time.monotonic()
            if left <= 0:
                return None
            self.conn.select(min(left, 0.05))

    @property
    def remote(self) -> tuple[str, int]:
        """The SITL's address on this link (known once it has sent us something)."""
        clients = self.conn.clients
        assert len(clients) == 1, f"expected one sender on this link, got {clients}"
        return next(iter(clients))

    def send_raw(self, data: bytes) -> None:
        self.conn.port.sendto(data, self.remote)

    def drain(self) -> int:
        """Discard what is queued (a socket nobody read for a while holds stale telemetry)."""
        n = 0
        while self.conn.recv_msg() is not None:
            n += 1
        return n

    def wait(self, kind: str | tuple, timeout: float = 10.0, cond=None):
        """The next message of that type (and satisfying cond); AssertionError after timeout."""
        import time as _time
        kinds = (kind,) if isinstance(kind, str) else tuple(kind)
        end = _time.monotonic() + timeout
        while _time.monotonic() < end:
            m = self.recv(end - _time.monotonic())
            if m is not None and m.get_type() in kinds and (cond is None or cond(m)):
                return m
        raise AssertionError(f"no {kinds} within {timeout} s")

    def command(self, command: int, *params: float, timeout: float = 5.0, use_int: bool = False) -> int:
        """Send COMMAND_LONG (or COMMAND_INT) to 1/1 and return the COMMAND_ACK result."""
        p = list(params) + [0.0] * (7 - len(params))
        self.drain()
        if use_int:
            self.mav.command_int_send(1, 1, 0, command, 0, 0, p[0], p[1], p[2], p[3], int(p[4]), int(p[5]), p[6])
        else:
            self.mav.command_long_send(1, 1, command, 0, *p)
        ack = self.wait("COMMAND_ACK", timeout, cond=lambda m: m.command == command)
        return int(ack.result)


class LockstepDriver:
    """Plays the offboard side of the lockstep protocol (docs/interfaces.md): at each sync instant
    (the ODOMETRY of t_ack + P) it acknowledges with a TIMESYNC, or through `before_ack(t_us)`
    (which sends e.g. a SET_ATTITUDE_TARGET carrying the ack). It stops only at sync instants,
    before acking, so whatever the test sends next lands while the SITL is frozen: deterministic.
    A ground-station peer is drained up to the same instant; its messages collect in
    `gcs_messages`."""

    def __init__(self, offboard: MavPeer, gcs: MavPeer | None = None, period_us: int = 20_000):
        self.off, self.gcs = offboard, gcs
        self.period_us = period_us
        self.t_us = 0          # latest ODOMETRY time seen on the offboard link
        self.t_ack_us = 0
        self.at_sync = False   # the SITL is frozen at t_us, waiting for our ack
        self.gcs_messages: list = []
        self.before_ack = None

    def _drain_gcs(self, t_us: int, wall_timeout: float = 2.0) -> None:
        """Collect the ground station's messages up to and including the tick at t_us."""
        if self.gcs is None:
            return
        import time as _time
        end = _time.monotonic() + wall_timeout
        while _time.monotonic() < end:
            m = self.gcs.recv(0.05)
            if m is None:
                continue
            self.gcs_messages.append(m)
            if m.get_type() == "ODOMETRY" and m.time_usec >= t_us:
                return

    def _ack(self) -> None:
        self.at_sync = False
        self.t_ack_us = self.t_us
        if self.before_ack is not None:
            self.before_ack(self.t_us)
        else:
            self.off.mav.timesync_send(0, self.t_us * 1000)

    def _step(self, wall_timeout: float = 1.0) -> None:
        m = self.off.recv(wall_timeout)
        if m is not None and m.get_type() == "ODOMETRY":
            self.t_us = max(self.t_us, int(m.time_usec))
            if self.t_us >= self.t_ack_us + self.period_us:
                self._drain_gcs(self.t_us)
                self.at_sync = True

    def run(self, sim_seconds: float | None = None, until=None, wall_timeout: float = 60.0) -> bool:
        """Advance simulated time by sim_seconds, or until until(driver) holds at a sync instant.
        True when the time ran out (no until) or the condition held; False otherwise."""
        import time as _time
        end_wall = _time.monotonic() + wall_timeout
        end_t = None if sim_seconds is None else self.t_us + int(sim_seconds * 1e6)
        while _time.monotonic() < end_wall:
            if self.at_sync:
                if until is not None and until(self):
                    return True
                if end_t is not None and self.t_us >= end_t:
                    return until is None
                self._ack()
            self._step()
        return False

    def gcs_of(self, kind: str) -> list:
        return [m for m in self.gcs_messages if m.get_type() == kind]


@contextlib.contextmanager
def lockstep_vehicle(**options):
    """A lockstep SITL process with an offboard peer (1/191) and a GCS peer, driven by a
    LockstepDriver, half a simulated second in: yields (process, driver, gcs)."""
    po, pg = free_udp_port(), free_udp_port()
    off, gcs = MavPeer(po, 1, 191), MavPeer(pg)
    try:
        with sitl_process(offboard_port=po, gcs_port=pg, lockstep=True, quiet=True, **options) as proc:
            d = LockstepDriver(off, gcs)
            assert d.run(0.5, wall_timeout=30), "no lockstep telemetry: " + proc.stderr_text()
            yield proc, d, gcs
    finally:
        off.close()
        gcs.close()
