"""The offboard process's conversation with the vehicle: lockstep turns, commands, messages.

Lockstep turns (docs/interfaces.md "Lockstep"): when a tick's telemetry has arrived the SITL is
frozen and the turn is ours: everything we send lands at that instant; the turn ends with exactly
one ack (a setpoint or a TIMESYNC), after which the SITL runs to the next tick. Every flight step
of offboard.app starts owning the turn and ends owning the next one, so every message lands at a
simulated instant that does not depend on wall-clock timing: same seed, same flight.

What the estimator is told here (every measurement, the vehicle's own input on idle ticks) is
also written to the flight log in the order it happened, so a flight can be replayed exactly
(docs/logs.md, tests/test_companion_replay.py).
"""
from __future__ import annotations

import functools
import gc
import math
import sys
import threading
import time
from dataclasses import replace

from models import px4

from .estimator import Outcome
from .flightlog import FlightLog
from .link import VehicleLink
from .mission_client import PlanWatch
from .settings import OffboardError, OffboardSettings


MISSION_POLL_S = 2.0     # wall s between downloads while waiting on a vehicle that sends no MISSION_CURRENT
TIMING_STAGES = ("decode", "wait", "estimator", "mission", "busy")


class Session:
    """Turns, commands and events of one flight. ``link`` is set once it is open."""

    def __init__(self, settings: OffboardSettings, log: FlightLog, estimator, quiet: bool = False):
        self.s = settings
        self.log = log
        self.est = estimator
        # which arithmetic the filter runs ("c" or "numpy", offboard.estimator): a replay can check it
        log.meta["estimator_implementation"] = getattr(estimator, "implementation", type(estimator).__name__)
        self.quiet = quiet
        self.link: VehicleLink | None = None
        self.plans = PlanWatch()         # the mission downloaded last, against the vehicle's announcements
        self.t = 0.0                     # simulated time of the current tick
        # cumulative wall seconds per stage, in the JSON summary (quadgp bench flight, docs/performance.md)
        self.timing = dict.fromkeys(TIMING_STAGES, 0.0)
        self._flight0: tuple[float, float] | None = None    # wall and CPU s at the vehicle's first tick
        self._wall0: float | None = None

    # -- messages ------------------------------------------------------------------------------
    def say(self, text: str) -> None:
        if not self.quiet:
            print(f"offboard: {text}", file=sys.stderr, flush=True)

    def event(self, text: str, t: float | None = None) -> None:
        t = self.t if t is None else t
        self.log.event(t, text)
        self.say(f"[{t:8.3f}] {text}" if t is not None and math.isfinite(t) else text)

    # -- ticks ---------------------------------------------------------------------------------
    def ingest(self, odos) -> None:
        """Feed the estimator every packet (in arrival order; it sorts them out by time) and log them."""
        for o in self.link.take_dropped():
            self.log.odometry(o.t, o, "dropped")
        t0 = time.perf_counter()
        for o in odos:
            out = self.est.update(o)
            self.log.odometry(o.t, o, out.value)
            if out is Outcome.RESTARTED:
                self.event(f"estimator restarted at a packet of t={o.t:.3f} (long gap or a run of outliers)")
        self.timing["estimator"] += time.perf_counter() - t0

    def wait_tick(self) -> None:
        """Wait for the next tick (the turn is ours again); feed the estimator what came in."""
        t0, w0 = time.perf_counter(), getattr(self.link, "wait_s", 0.0)   # (test doubles have no timers)
        tick_us, odos = self.link.wait_tick(self.s.link_timeout)
        waited = getattr(self.link, "wait_s", 0.0) - w0
        self.timing["wait"] += waited
        self.timing["decode"] += time.perf_counter() - t0 - waited
        self.t = tick_us * 1e-6
        self.ingest(odos)
        self.link.heartbeat_if_due(tick_us)

    def idle_tick(self, pace_wall: bool = False) -> None:
        """End this turn without a setpoint (the vehicle flies itself): TIMESYNC acknowledges the
        time; then wait for the next tick."""
        st = self.link.status
        if pace_wall:
            self._pace()
        self.link.send_timesync_ack(self.link.tick_us)
        # after the ack (the SITL runs on meanwhile): nothing was read since the turn began, and
        # the estimator's next measurement comes with the next tick
        if st.applied is not None:          # what the vehicle's own controller commands
            on_ground = st.landed_state == px4.LandedState.ON_GROUND
            self.est.set_input(*st.applied, known=False, on_ground=on_ground)
            self.log.estimator_input(self.t, st.applied[0], st.applied[1], known=False, on_ground=on_ground)
        self.wait_tick()

    def end_turn_without_setpoint(self) -> None:
        """This turn's ack is a TIMESYNC (no setpoint follows); then the next turn."""
        self.link.send_timesync_ack(self.link.tick_us)
        self.wait_tick()

    def _pace(self) -> None:
        """Keep simulated time at wall-clock speed (while a human is in the loop)."""
        now = time.monotonic()
        if self._wall0 is None:
            self._wall0 = now - self.t
        lead = self.t - (now - self._wall0)
        if lead > 0:
            time.sleep(min(lead, 0.1))
        elif lead < -0.5:
            self._wall0 = now - self.t

    def keepalive_hook(self):
        """MissionClient's wait hook: the transfer happens inside our turn (the SITL frozen, still
        serving the mission protocol); keep-alives stop its lockstep timeout meanwhile."""
        last = [time.monotonic()]

        def hook() -> None:
            now = time.monotonic()
            if now - last[0] >= self.s.keepalive:
                last[0] = now
                self.link.send_keepalive()     # the last acked time: no advance
        return hook

    def busy(self, work, what: str):
        """Run work() in a thread while the main thread keeps a lockstep SITL frozen and alive."""
        return self.finish(Background(work, what))

    def finish(self, job: "Background"):
        """Wait for a background job, keeping a lockstep SITL frozen and alive meanwhile (polling
        the link and sending keep-alives); its result, or its exception raised here."""
        t0 = time.perf_counter()
        while job.thread.is_alive():
            job.thread.join(self.s.keepalive)
            self.link.poll()
            self.link.send_keepalive()   # the last acked time: no advance
        self.timing["busy"] += time.perf_counter() - t0
        if "error" in job.result:
            raise job.result["error"]
        # what start-up built (modules, the MPC, the reference) stays: the flight's collections
        # need not scan it again (gc.freeze; collections never change a result)
        gc.freeze()
        self.say(f"{job.what}: {time.monotonic() - job.t0:.1f} s")
        return job.result.get("value")

    # -- before flight ---------------------------------------------------------------------------
    def timing_summary(self, mpc, references=None) -> dict:
        """Wall seconds per stage (docs/performance.md): ours (``busy``: waiting for background work
        in the flight, the MPC build's rest and the references), the sends (all sendto: setpoints,
        acks, commands), the control steps (estimate, corrections, solve, send; from the log), the
        flight's untimed rest, the MPC's build and gp-ref preparation, and this process's CPU
        seconds, whole and since the vehicle's first tick (``flight_cpu``); ``reference_worker_cpu``:
        the reference worker process's (offboard.reference.worker), imports included."""
        steps = float(sum(self.log.arrays()["step_time"]))
        wall0, cpu0 = self._flight0 or (time.perf_counter(), time.process_time())
        flight_wall = time.perf_counter() - wall0
        out = dict(self.timing, send=getattr(getattr(self.link, "udp", None), "send_s", 0.0), control_step=steps,
                   # the flight (the vehicle's first tick to now) outside the stages above: loop Python,
                   # idle-tick acks, the flight log, the verdict (send is inside control_step and these)
                   untimed=max(0.0, flight_wall - steps - sum(self.timing.values())),
                   flight_wall=flight_wall, flight_cpu=time.process_time() - cpu0,
                   mpc_build=getattr(mpc, "build_time", None) or 0.0, prepare=getattr(mpc, "precompute_time", None) or 0.0,
                   process_cpu=time.process_time(), reference_worker_cpu=getattr(references, "worker_cpu", 0.0))
        return {k: round(v, 6) for k, v in out.items()}

    def wait_vehicle(self, connect: str) -> None:
        """HEARTBEAT and the first tick, without acknowledging anything: the turn is then ours (a
        lockstep SITL stays frozen at its first sync instant and repeats its HEARTBEAT meanwhile)."""
        timeout = self.s.heartbeat_timeout
        t0 = time.monotonic()
        end = t0 + timeout if timeout > 0 else math.inf
        st = self.link.status
        ticked = False
        said = False
        while True:
            if not said and time.monotonic() - t0 > 2.0:
                said = True       # once, after 2 s: a vehicle started by hand may come much later
                self.say(f"waiting for the vehicle's HEARTBEAT and telemetry on {connect}"
                         + (f" (up to {timeout:g} s)" if timeout > 0 else " (Ctrl-C to stop)"))
            if not ticked and self.link.try_tick() is not None:
                ticked = True
                self.t = self.link.tick_us * 1e-6
            self.ingest(self.link.take_odometry())
            if st.heartbeat_wall is not None and ticked:
                break                 # found: no select after it (it waited 50 ms on a frozen SITL)
            if time.monotonic() > end:
                raise OffboardError(f"no HEARTBEAT and telemetry from the vehicle on {connect} within "
                                    f"{self.s.heartbeat_timeout:g} s: is the SITL running and sending there?")
            self.link.select(0.05)
        self._flight0 = (time.perf_counter(), time.process_time())
        self.event(f"vehicle found: mode {st.mode}, {'armed' if st.armed else 'disarmed'}")
        self.link.stop_unread_streams()      # in this turn: lands at the frozen instant (deterministic)

    def home(self):
        """The vehicle's home (asked for with REQUEST_MESSAGE if it has not sent it yet)."""
        from models.mission import Home
        st = self.link.status
        if st.home is None:
            self.link.send_command(px4.Cmd.REQUEST_MESSAGE, px4.MSG_ID_HOME_POSITION)
            t_end = self.t + 3.0
            while st.home is None and self.t < t_end:
                self.idle_tick()
        if st.home is None:
            raise OffboardError("the vehicle sent no HOME_POSITION (asked with REQUEST_MESSAGE): cannot place a "
                                "global mission")
        return Home(*st.home)

    def _transfer(self, work, what: str):
        """One mission-protocol exchange inside this turn (a lockstep SITL stays frozen)."""
        from .mission_client import MissionClient, MissionError
        client = MissionClient(self.link.mission_connection(), target_system=1, target_component=1,
                               timeout=self.s.mission_timeout, on_wait=self.keepalive_hook(),
                               on_message=lambda m: None)
        t0 = time.perf_counter()
        try:
            return work(client)
        except MissionError as exc:
            raise OffboardError(f"mission {what} failed: {exc}") from exc
        finally:
            self.timing["mission"] += time.perf_counter() - t0

    def upload(self, items, label: str | None) -> None:
        """Upload ``items`` (from the file ``label``; None: nothing to upload). Called in the turn the vehicle was found in,
        before any ack (the SITL frozen, its lockstep timeout not yet running), while the MPC
        build's rest runs in its thread: a short GIL switch interval meanwhile, so that each of
        the transfer's round trips waits at most that long for the builder's bytecode."""
        if items is None:
            return
        interval = sys.getswitchinterval()
        sys.setswitchinterval(min(interval, 0.0005))
        try:
            self._transfer(lambda c: c.upload(items), "upload")
        finally:
            sys.setswitchinterval(interval)
        self.event(f"mission {label} uploaded ({len(items)} items)")

    def mission(self, uploaded=None, wait_timeout: float | None = None):
        """The vehicle's mission items: the ``uploaded`` ones as stored if the vehicle announces
        them (:meth:`stored_as_uploaded`), else downloaded; with none stored, wait for a ground
        station to upload some (:meth:`wait_for_mission`)."""
        if uploaded is not None:
            stored = self.stored_as_uploaded(uploaded)
            if stored is not None:
                return stored
        items = self.download()
        return items if items else self.wait_for_mission(wait_timeout)

    def stored_as_uploaded(self, upload_items) -> list | None:
        """The uploaded items as the vehicle stores them (offboard.mission_client.as_sent), if its
        MISSION_CURRENT announces that plan now (PX4's mission_id, a CRC32 of the items, and their
        number); None otherwise (then they are downloaded). The vehicle announces a stored plan
        with the upload's MISSION_ACK (the SITL in the same datagram, so whether it has arrived
        does not depend on wall-clock time): the download of the same plan, as a ground station
        that has the plan skips it (QGC's plan id), costs 0.2 s of a frozen lockstep flight."""
        from models.mavlink_ext import plan_id
        st = self.link.status
        announced = st.mission
        items = stored_items(upload_items, st.mission_seq)
        if not items or announced != (plan_id(items), len(items)):
            return None
        self.plans.downloaded(items, announced)
        self.event(f"mission stored as uploaded: {len(items)} items (plan id 0x{announced[0]:08x}), not downloaded")
        return items

    def download(self) -> list:
        """The vehicle's mission items, now; recorded in ``plans`` (what the vehicle announces next is
        compared with them)."""
        from models.mavlink_ext import plan_id
        items = self._transfer(lambda c: c.download(), "download")
        self.plans.downloaded(items, self.link.status.mission)
        if items:
            self.event(f"mission downloaded: {len(items)} items (plan id 0x{plan_id(items):08x})")
        return items

    def mission_changed(self) -> bool:
        """The vehicle announces (MISSION_CURRENT) a plan other than the one downloaded last."""
        return self.plans.changed(self.link.status.mission)

    def wait_for_mission(self, timeout: float | None = None) -> list:
        """Idle ticks (at wall-clock pace) until a ground station has uploaded a mission, noticed from
        the vehicle's MISSION_CURRENT (its mission_id and total change); said once. A vehicle that
        never sends MISSION_CURRENT is asked every ``MISSION_POLL_S`` s instead. ``timeout`` wall s
        (None: for ever); Ctrl-C ends it."""
        self.event("the vehicle stores no mission: waiting for one to be uploaded (QGC, MAVProxy `wp load`, "
                   "`quadgp mission upload FILE`)" + (f" for {timeout:g} s" if timeout is not None else ""))
        end = None if timeout is None else time.monotonic() + timeout
        asked = time.monotonic()
        while True:
            self.idle_tick(pace_wall=True)
            silent = self.link.status.mission is None and time.monotonic() - asked > MISSION_POLL_S
            if self.mission_changed() or silent:
                asked = time.monotonic()
                items = self.download()
                if items:
                    return items
            if end is not None and time.monotonic() > end:
                raise OffboardError(f"no mission was uploaded within --mission-timeout {timeout:g} s: upload one "
                                    "(`quadgp mission upload FILE`) while the offboard process waits, or pass "
                                    "--mission FILE")

    # -- commands ------------------------------------------------------------------------------
    def command(self, cmd: int, *params: float, what: str, accept_only: bool = True) -> int:
        """COMMAND_LONG with retries on simulated-time timeouts; idle ticks while waiting."""
        st = self.link.status
        for attempt in range(self.s.command_retries):
            self.link.send_command(cmd, *params)
            t_end = self.t + self.s.command_timeout
            while self.t < t_end:
                self.idle_tick()
                if cmd in st.acks:
                    result = st.acks[cmd][0]
                    if accept_only and result != px4.Result.ACCEPTED:
                        raise OffboardError(f"{what}: the vehicle answered MAV_RESULT {result} "
                                            f"({px4.result_words(result)}); see its STATUSTEXT above")
                    return result
        raise OffboardError(f"{what}: no COMMAND_ACK from the vehicle after {self.s.command_retries} tries")

    def send_mode(self, mode: px4.Mode) -> None:
        """DO_SET_MODE without waiting for its answer (it comes in st.acks)."""
        self.link.send_command(px4.Cmd.DO_SET_MODE, px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode.main, mode.sub)

    def set_mode(self, mode: px4.Mode, what: str) -> None:
        """DO_SET_MODE, retried until the vehicle accepts it (OffboardError otherwise)."""
        self.command(px4.Cmd.DO_SET_MODE, px4.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode.main, mode.sub, what=what)


class Background:
    """work() in a daemon thread, started at once; ``Session.finish`` waits for it. Work that
    needs no vehicle (the MPC build) starts before the vehicle is found, so it overlaps the
    SITL's start-up instead of keeping a lockstep SITL frozen (docs/performance.md)."""

    def __init__(self, work, what: str):
        self.what = what
        self.result: dict = {}
        self.t0 = time.monotonic()

        def target():
            try:
                self.result["value"] = work()
            except BaseException as exc:  # noqa: BLE001 -- handed back to the main thread
                self.result["error"] = exc

        self.thread = threading.Thread(target=target, name=what, daemon=True)
        self.thread.start()


def stored_items(upload_items, current_seq: int | None) -> list | None:
    """The uploaded items as the vehicle stores them (offboard.mission_client.as_sent: each through
    its MISSION_ITEM_INT frame), the current one marked as a download marks it: the item
    MISSION_CURRENT names (``current_seq``). None for no upload."""
    if upload_items is None:
        return None
    return [replace(it, current=int(it.seq == current_seq)) for it in _as_sent(upload_items)]


def _as_sent(upload_items) -> tuple:
    """as_sent of the upload, converted once: a flight asks twice (the reference worker's speculation,
    then the check of the vehicle's announcement), both in the lockstep start-up turn, at 25-30 ms
    each for the 405-item lemniscate (two pymavlink frames per item)."""
    return _as_sent_of(tuple(upload_items))


@functools.lru_cache(maxsize=1)
def _as_sent_of(items: tuple) -> tuple:
    from .mission_client import as_sent
    return tuple(as_sent(items))      # MissionItems are frozen: the same items, the same conversion

