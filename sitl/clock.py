"""How far simulated time may run: real time (times a speed factor) or lockstep with the offboard peer.

Simulated time is an integer number of microseconds, so comparisons are exact. The main loop
asks `allowed_until(t)` and advances whole ticks while they fit; otherwise it waits (serving the
links) for `wait_hint(t_next)` wall seconds at most. Lockstep follows docs/interfaces.md: the
SITL may run to t_ack + P; without an ack for `timeout` wall seconds it falls back to real time,
and a later ack puts it back into lockstep.
"""
from __future__ import annotations

import time
from typing import Callable

# Real time never tries to catch up more than this much lag at once (a stalled machine would
# otherwise make the SITL sprint through seconds of simulated time in a burst).
MAX_LAG_US = 200_000


class RealTimeClock:
    def __init__(self, speed: float = 1.0, t0_us: int = 0, wall: Callable[[], float] = time.monotonic):
        if not speed > 0:
            raise ValueError(f"--speed must be > 0, got {speed}")
        self.speed = float(speed)
        self._wall = wall
        self._rebase(t0_us)

    def _rebase(self, t_us: int) -> None:
        self._w0, self._t0 = self._wall(), t_us

    def allowed_until(self, t_us: int) -> int:
        target = self._t0 + int(round((self._wall() - self._w0) * self.speed * 1e6))
        if target - t_us > MAX_LAG_US:
            # behind by too much (slow machine, debugger): drop the lag instead of sprinting
            self._rebase(t_us + MAX_LAG_US)
            target = t_us + MAX_LAG_US
        return target

    def wait_hint(self, t_next_us: int) -> float:
        """Wall seconds until simulated time t_next_us is allowed."""
        due = self._w0 + (t_next_us - self._t0) / (self.speed * 1e6)
        return max(0.0, due - self._wall())


class LockstepClock:
    """t may reach t_ack + period; see docs/interfaces.md "Lockstep"."""

    def __init__(self, period_us: int, timeout_s: float, speed: float = 1.0,
                 wall: Callable[[], float] = time.monotonic):
        if period_us <= 0:
            raise ValueError(f"lockstep period must be positive, got {period_us} us")
        self.period_us = int(period_us)
        self.timeout_s = float(timeout_s)
        self.speed = speed
        self._wall = wall
        self.t_ack_us = 0
        self.acks = 0
        self._last_ack_wall: float | None = None   # None: no ack yet (wait for the peer indefinitely)
        self.fallback: RealTimeClock | None = None   # set while running on in real time

    @property
    def in_lockstep(self) -> bool:
        return self.fallback is None

    def ack(self, t_us: int, now_us: int = 0) -> bool:
        """An acknowledgement of simulated time t_us from the peer (now_us: the simulation's time).
        Returns True when it ended a real-time fallback (the caller announces that); lockstep then
        resumes from the current time, whatever the peer's ack says."""
        self.acks += 1
        self._last_ack_wall = self._wall()
        resumed = self.fallback is not None
        if resumed:
            t_us = max(t_us, now_us)
        if t_us > self.t_ack_us:
            self.t_ack_us = int(t_us)
        self.fallback = None
        return resumed

    def allowed_until(self, t_us: int) -> int:
        if self.fallback is not None:
            return self.fallback.allowed_until(t_us)
        return self.t_ack_us + self.period_us

    def timed_out(self, t_us: int) -> bool:
        """True once, when the peer has been silent for the timeout while we wait on it; from then on
        the clock runs in real time. The timeout starts with the first ack that moves time on: a
        peer that takes a while to start (compiling its solver) still gets a deterministic run,
        even if its keep-alives (acks of t = 0) stall meanwhile, as they can on a loaded machine
        while a C extension holds the peer's GIL."""
        if self.fallback is not None or self._last_ack_wall is None or self.timeout_s <= 0:
            return False
        if self.t_ack_us <= 0:
            return False
        if t_us < self.t_ack_us + self.period_us:
            return False
        if self._wall() - self._last_ack_wall < self.timeout_s:
            return False
        self.fallback = RealTimeClock(self.speed, t_us, self._wall)
        return True

    def wait_hint(self, t_next_us: int) -> float:
        if self.fallback is not None:
            return self.fallback.wait_hint(t_next_us)
        if self._last_ack_wall is None or self.timeout_s <= 0 or self.t_ack_us <= 0:
            return 0.05
        return max(0.0, min(0.05, self._last_ack_wall + self.timeout_s - self._wall()))


class StageTimes:
    """Cumulative wall seconds per stage of the SITL's main loop (time.perf_counter differences added
    up): cheap enough to be always on (two clock reads per timed call, no containers built).
    ``attach(sitl)`` wraps the loop's parts on the instance (the class stays as it is): physics
    (Simulator.advance), vehicle (Vehicle.update), telemetry (the snapshot and Telemetry.tick),
    truth_log, serve (poll, decode, dispatch), send (flushing the links); ``wait_other`` is the rest
    of the loop's wall time (select while frozen, loop overhead). ``summary`` adds the ticks, the
    flight phase (first to last tick), its real-time factor, the process's CPU seconds and those
    of the flight phase (the first tick to the flush after the last), and the longest wall gap
    between two ticks (in lockstep the offboard's start-up turn: MPC, mission, reference, with the
    SITL frozen at its first sync instant); sitl.app prints it at exit as ``sitl: timing {json}``
    (not in the truth log: identical runs keep identical files)."""

    STAGES = ("physics", "vehicle", "telemetry", "truth_log", "serve", "send")

    def __init__(self) -> None:
        self.acc = dict.fromkeys(self.STAGES, 0.0)
        self.ticks = 0
        self.first: float | None = None
        self.last: float | None = None
        self.cpu_first = self.cpu_last = 0.0     # process CPU s at the first tick and the flush after the last
        self._cpu_due = False                    # a tick since cpu_last was read
        self.longest_gap = 0.0    # wall s between two ticks, longest: in lockstep the start-up turn
        self.t0 = time.perf_counter()

    def timed(self, fn, stage: str):
        acc, perf = self.acc, time.perf_counter

        def call(*args, **kwargs):
            t0 = perf()
            try:
                return fn(*args, **kwargs)
            finally:
                acc[stage] += perf() - t0
        return call

    def ticked(self, fn):
        perf = time.perf_counter

        def call():
            t0 = perf()
            if self.first is None:
                self.first, self.cpu_first = t0, time.process_time()
            elif t0 - self.last > self.longest_gap:
                self.longest_gap = t0 - self.last
            fn()
            self.last = perf()
            self.ticks += 1
            self._cpu_due = True
        return call

    def sent(self, fn):
        """The flush, timed as stage ``send``; the process CPU of the flight phase is read after
        the first flush that follows a tick: once per lockstep period, and after the period's
        frames have left (a clock_gettime of the process CPU costs 1-3 us, which each tick paid
        in the SITL's turn)."""
        timed = self.timed(fn, "send")

        def call():
            timed()
            if self._cpu_due:
                self._cpu_due = False
                self.cpu_last = time.process_time()
        return call

    @classmethod
    def attach(cls, sitl) -> "StageTimes":
        tm = cls()
        for obj, name, stage in ((sitl.sim, "advance", "physics"), (sitl.vehicle, "update", "vehicle"),
                                 (sitl, "snapshot", "telemetry"), (sitl.telemetry, "tick", "telemetry"),
                                 (sitl.truth, "tick", "truth_log"), (sitl, "serve", "serve")):
            if obj is not None:
                setattr(obj, name, tm.timed(getattr(obj, name), stage))
        sitl.flush = tm.sent(sitl.flush)
        sitl.tick = tm.ticked(sitl.tick)
        tm.t0 = time.perf_counter()
        return tm

    def summary(self, sim_time_s: float) -> dict:
        """Seconds per stage, the ticks, the flight phase's wall time and its real-time factor."""
        flight = (self.last - self.first) if self.first is not None and self.last is not None else 0.0
        total = time.perf_counter() - self.t0
        out = {k: round(v, 6) for k, v in self.acc.items()}
        out.update(wait_other=round(max(0.0, total - sum(self.acc.values())), 6), ticks=self.ticks,
                   sim_time_s=round(sim_time_s, 6), flight_wall_s=round(flight, 6), process_wall_s=round(total, 6),
                   process_cpu_s=round(time.process_time(), 6), flight_cpu_s=round(self.cpu_last - self.cpu_first, 6),
                   longest_gap_s=round(self.longest_gap, 6),
                   realtime_factor=round(sim_time_s / flight, 3) if flight > 0 else None)
        return out
