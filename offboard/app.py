"""The offboard GP-MPC process (`python -m offboard`, `quadgp offboard`).

The flight, as a companion computer flies it:

1. listen for the vehicle (default ``udpin:0.0.0.0:14540``), wait for its HEARTBEAT and home;
2. build the MPC (compiling its QP data) while keeping a lockstep SITL frozen with keep-alives;
3. upload ``--mission FILE`` if given, then download the mission stored on the vehicle;
4. arm (``--arm``) or wait for a ground station to arm; take off with the vehicle's own
   AUTO.TAKEOFF to the altitude where the mission reference starts;
5. build the flight reference from where the vehicle hovers (climb leg, hover, mission reference,
   hover), precompute the GP corrections along it (``MPC.prepare``), start the 50 Hz setpoint
   stream, switch to OFFBOARD, fly it;
6. switch to HOLD, then LAND, and wait until the vehicle has landed and disarmed.

The control step is lean: estimate, correct, solve, send. Everything else happens before flight.

Robustness: a failed or non-finite solve never reaches the vehicle; the shifted last good
solution is flown for at most ``fallback_max`` s, then HOLD is requested and the flight ends with
the vehicle's LAND. No telemetry for ``link_timeout`` s: setpoints stop (the vehicle's offboard
failsafe acts) and the process says so. Ctrl-C (or SIGTERM) in the air requests HOLD and waits
for the vehicle to accept it: the vehicle is left hovering, never falling.

Exit codes: 0 flown and landed; 1 the flight ended early (fallback HOLD, vehicle left OFFBOARD,
landing not confirmed); 2 setup error (bad file, no vehicle, rejected command); 3 link lost;
130 interrupted (vehicle left in HOLD).
"""
from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, fields

import numpy as np

from models.params import VehicleParams, load_params

from .estimator import Outcome, build_estimator
from .flightlog import FlightLog
from .link import (LANDED_ON_GROUND, MODE_HOLD, MODE_OFFBOARD, LinkError, VehicleLink, mode_name)
from .settings import OffboardError, choose_controller, load_residual, read_settings

DEFAULT_URL = "udpin:0.0.0.0:14540"

MAV_CMD_NAV_LAND, MAV_CMD_NAV_TAKEOFF = 21, 22
MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_REQUEST_MESSAGE = 176, 400, 512
MAV_RESULT_ACCEPTED = 0
MSG_HOME_POSITION = 242


class FlightEnded(Exception):
    """The flight stopped early (fallback HOLD, vehicle left OFFBOARD); the reason is the message.
    ``land``: whether this process should still bring the vehicle down with LAND."""

    def __init__(self, why: str, land: bool = True):
        super().__init__(why)
        self.land = land


@dataclass
class Options:
    connect: str = DEFAULT_URL
    mission: str | None = None
    controller: str = "auto"
    model: str | None = None
    settings: str | None = None
    params: str = "hummingbird"
    arm: bool = False
    log: str | None = None
    tlog: str | None = None
    drop_telemetry: float = 0.0
    seed: int = 0
    quiet: bool = False


@dataclass
class _Good:
    """The last good MPC solution, for the fallback: states (N+1,13), inputs (N,4), at t_ref."""
    t_ref: float
    X: np.ndarray
    U: np.ndarray


class OffboardProcess:
    def __init__(self, opts: Options):
        if opts.controller == "auto":
            opts.controller = choose_controller(opts.controller, opts.model).controller
            if opts.controller == "nominal" and not opts.quiet:
                print("offboard: --controller auto: no GP model (none shipped, no --model): flying the nominal MPC",
                      file=sys.stderr)
        self.opts = opts
        self.params: VehicleParams = load_params(opts.params)
        self.mpc_settings, self.est_settings, self.s = read_settings(opts.settings)
        self.residual, self.model_path = load_residual(opts.controller, opts.model, self.params)
        self.upload_items = None
        if opts.mission:            # read (and check) the file before talking to any vehicle
            from models.mission import MissionFileError, check_items, read_mission
            try:
                self.upload_items = read_mission(opts.mission)
            except MissionFileError as exc:
                raise OffboardError(str(exc)) from exc
            bad = check_items(self.upload_items, 0)
            if bad is not None:
                raise OffboardError(f"{opts.mission}: the vehicle would reject it: {bad}")
        self.period = 1.0 / self.mpc_settings.rate
        # the same estimator for every controller (a fair comparison): the known drag law, not the GP
        self.est = build_estimator(self.params, self.est_settings)
        self.log = FlightLog(horizon=self.mpc_settings.nodes, meta={
            "controller": opts.controller, "model": self.model_path, "settings": opts.settings or "default",
            "params": self.params.name, "dt": self.period, "horizon": self.mpc_settings.nodes,
            "drop_telemetry": opts.drop_telemetry, "seed": opts.seed})
        self.link: VehicleLink | None = None
        self.mpc = None
        self.plan = None
        self.t = 0.0                     # simulated time of the current tick
        self.t_start: float | None = None   # simulated time at which the flight reference started
        self._good: _Good | None = None
        self._fallback_steps = 0
        self._fallback_since: float | None = None
        self._offboard_seen = False
        self._streaming = False
        self._wall0: float | None = None
        self._hold_requested = False

    # -- messages ------------------------------------------------------------------------------
    def say(self, text: str) -> None:
        if not self.opts.quiet:
            print(f"offboard: {text}", file=sys.stderr, flush=True)

    def event(self, text: str, t: float | None = None) -> None:
        t = self.t if t is None else t
        self.log.event(t, text)
        self.say(f"[{t:8.3f}] {text}" if t is not None and math.isfinite(t) else text)

    # -- ticks ---------------------------------------------------------------------------------
    def _ingest(self, odos) -> None:
        """Feed the estimator every packet (in arrival order; it sorts them out by time) and log them."""
        for o in self.link.take_dropped():
            self.log.measurement(o.t, _x13(o), "dropped")
        for o in odos:
            out = self.est.update(o)
            self.log.measurement(o.t, _x13(o), out.value)
            if out is Outcome.RESTARTED:
                self.event(f"estimator restarted at a packet of t={o.t:.3f} (long gap or a run of outliers)")

    # Lockstep turns (docs/interfaces.md): when a tick's telemetry has arrived the SITL is frozen
    # and the turn is ours: everything we send lands at that instant; the turn ends with exactly
    # one ack (a setpoint or a TIMESYNC), after which the SITL runs to the next tick. Every flight
    # step below starts owning the turn and ends owning the next one, so every message lands at a
    # simulated instant that does not depend on wall-clock timing: same seed, same flight.
    def _wait_tick(self) -> None:
        """Wait for the next tick (the turn is ours again); feed the estimator what came in."""
        tick_us, odos = self.link.wait_tick(self.s.link_timeout)
        self.t = tick_us * 1e-6
        self._ingest(odos)
        self.link.heartbeat_if_due(tick_us)

    def idle_tick(self, pace_wall: bool = False) -> None:
        """End this turn without a setpoint (the vehicle flies itself): TIMESYNC acknowledges the
        time; then wait for the next tick."""
        st = self.link.status
        if st.applied is not None:          # what the vehicle's own controller commands
            self.est.set_input(*st.applied, known=False, on_ground=st.landed_state == LANDED_ON_GROUND)
        if pace_wall:
            self._pace()
        self.link.send_timesync_ack(self.link.tick_us)
        self._wait_tick()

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

    def _keepalive_hook(self):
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
        result: dict = {}

        def target():
            try:
                result["value"] = work()
            except BaseException as exc:  # noqa: BLE001 -- handed back to the main thread
                result["error"] = exc

        th = threading.Thread(target=target, name=what, daemon=True)
        t0 = time.monotonic()
        th.start()
        while th.is_alive():
            th.join(self.s.keepalive)
            self.link.poll()
            self.link.send_keepalive()   # the last acked time: no advance
        if "error" in result:
            raise result["error"]
        self.say(f"{what}: {time.monotonic() - t0:.1f} s")
        return result.get("value")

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
                    if accept_only and result != MAV_RESULT_ACCEPTED:
                        raise OffboardError(f"{what}: the vehicle answered MAV_RESULT {result} "
                                            f"({_result_words(result)}); see its STATUSTEXT above")
                    return result
        raise OffboardError(f"{what}: no COMMAND_ACK from the vehicle after {self.s.command_retries} tries")

    def set_mode(self, custom_mode: int, what: str) -> None:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        self.command(MAV_CMD_DO_SET_MODE, 1, main, sub, what=what)

    # -- the flight ----------------------------------------------------------------------------
    def run(self) -> int:
        o = self.opts
        code = 2
        try:
            try:
                self.link = VehicleLink(o.connect, max_collective_thrust=self.params.max_collective_thrust,
                                        period=self.period, tlog=o.tlog, drop_telemetry=o.drop_telemetry,
                                        seed=o.seed, on_text=lambda t, text: self.event(text, t))
            except (LinkError, ValueError, OSError) as exc:
                raise OffboardError(f"cannot open the link: {exc}") from exc
            self.say(f"listening on {o.connect}; controller {o.controller}"
                     + (f", model {self.model_path}" if self.model_path else ""))
            code = self._fly()
        except KeyboardInterrupt:
            code = self._interrupted()
        except LinkError as exc:
            self.event(f"link lost: {exc}; setpoints stopped, the vehicle's failsafe takes over")
            code = 3
        except FlightEnded as exc:
            self.event(f"flight ended early: {exc}")
            code = 1
            if exc.land and self.link.status.armed:
                code = self._land_after_abort()
        except OffboardError as exc:
            self.event(f"error: {exc}")
            code = 2
        finally:
            self._finish(code)
        return code

    def _fly(self) -> int:
        self._wait_vehicle()
        self.mpc = self.busy(self._build_mpc, "MPC built")
        items = self._mission()
        home = self._home()
        mission_ref, takeoff_alt = self._mission_reference(items, home)
        self._arm()
        self._takeoff(takeoff_alt)
        self._prepare(mission_ref)
        self._track()
        return self._land()

    def _wait_vehicle(self) -> None:
        """HEARTBEAT and the first tick, without acknowledging anything: the turn is then ours (a
        lockstep SITL stays frozen at its first sync instant and repeats its HEARTBEAT meanwhile)."""
        end = time.monotonic() + self.s.heartbeat_timeout
        st = self.link.status
        ticked = False
        while st.heartbeat_wall is None or not ticked:
            if not ticked and self.link.try_tick() is not None:
                ticked = True
                self.t = self.link.tick_us * 1e-6
            self._ingest(self.link.take_odometry())
            if time.monotonic() > end:
                raise OffboardError(f"no HEARTBEAT and telemetry from the vehicle on {self.opts.connect} within "
                                    f"{self.s.heartbeat_timeout:g} s: is the SITL running and sending there?")
            self.link.select(0.05)
        self.event(f"vehicle found: mode {st.mode}, {'armed' if st.armed else 'disarmed'}")

    def _build_mpc(self):
        from models.dynamics import NominalModel
        from .mpc import MPC, MPCError
        try:
            return MPC(NominalModel(self.params), self.mpc_settings, self.opts.controller, self.residual)
        except MPCError as exc:
            raise OffboardError(str(exc)) from exc

    def _home(self):
        from models.mission import Home
        st = self.link.status
        if st.home is None:
            self.link.send_command(MAV_CMD_REQUEST_MESSAGE, MSG_HOME_POSITION)
            t_end = self.t + 3.0
            while st.home is None and self.t < t_end:
                self.idle_tick()
        if st.home is None:
            raise OffboardError("the vehicle sent no HOME_POSITION (asked with REQUEST_MESSAGE): cannot place a "
                                "global mission")
        return Home(*st.home)

    def _mission(self):
        from .mission_client import MissionClient, MissionError
        client = MissionClient(self.link.mission_connection(), target_system=1, target_component=1,
                               timeout=self.s.mission_timeout, on_wait=self._keepalive_hook(),
                               on_message=lambda m: None)
        try:
            if self.upload_items is not None:
                client.upload(self.upload_items)
                self.event(f"mission {self.opts.mission} uploaded ({len(self.upload_items)} items)")
            items = client.download()
        except MissionError as exc:
            raise OffboardError(f"mission transfer failed: {exc}") from exc
        if not items:
            raise OffboardError("the vehicle stores no mission: upload one (--mission FILE or `quadgp mission "
                                "upload`)")
        self.event(f"mission downloaded: {len(items)} items")
        return items

    def _mission_reference(self, items, home):
        """The mission as a reference (offboard.mission_ref.flown_reference: what lies between the
        vehicle's take-off and its landing) and the take-off altitude."""
        from .mission_ref import flown_reference
        from .trajectory import TrajectoryError
        try:
            ref = flown_reference(items, self.params, home, self.est.estimate()[0:3])
        except (TrajectoryError, ValueError) as exc:
            raise OffboardError(f"cannot build a reference from the mission: {exc}") from exc
        takeoff_alt = float(ref.x_ref[0, 2])
        if takeoff_alt < 0.5:
            raise OffboardError(f"the mission reference starts {takeoff_alt:.2f} m above home: give a NAV_TAKEOFF "
                                "or a first waypoint at least 0.5 m up")
        self.event(f"reference {ref.name!r}: {ref.duration:.1f} s, peak speed {ref.speed.max():.2f} m/s, "
                   f"starting at {np.round(ref.x_ref[0, 0:3], 2).tolist()}")
        return ref, takeoff_alt

    def _arm(self) -> None:
        st = self.link.status
        if st.armed:
            self.event("vehicle already armed")
            return
        if self.opts.arm:
            self.command(MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming")
        else:
            self.say("waiting for a ground station to arm the vehicle ...")
            end = time.monotonic() + self.s.arm_timeout
            while not st.armed:
                self.idle_tick(pace_wall=True)
                if time.monotonic() > end:
                    raise OffboardError(f"not armed within {self.s.arm_timeout:g} s: arm from a ground station "
                                        "or pass --arm")
        t_end = self.t + 2.0
        while not st.armed and self.t < t_end:      # the ack comes before the next HEARTBEAT
            self.idle_tick()
        self.event("armed")

    def _takeoff(self, altitude: float) -> None:
        """The vehicle's AUTO.TAKEOFF to the altitude where the reference starts (above home)."""
        home_alt = self.link.status.home[2]
        self.command(MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, home_alt + altitude,
                     what="take-off")
        self.event(f"taking off to {altitude:.2f} m")
        t_end = self.t + self.s.takeoff_timeout
        settled = 0.0
        while self.t < t_end:
            self.idle_tick()
            x = self.est.estimate()
            close = abs(x[2] - altitude) < 0.15 and np.linalg.norm(x[7:10]) < 0.2
            settled = settled + self.period if close else 0.0
            if settled >= 0.5:
                self.event(f"take-off done at z={x[2]:.2f} m")
                return
        raise FlightEnded(f"take-off did not reach {altitude:.2f} m within {self.s.takeoff_timeout:g} s")

    def _prepare(self, mission_ref) -> None:
        from .flightplan import flight_plan, yaw_of
        x = self.est.estimate()
        self.plan = flight_plan(self.params, mission_ref, x[0:3], yaw_of(x[3:7]), self.s.hold_before,
                                self.s.hold_after, self.s.climb_speed)
        self.busy(lambda: self.mpc.prepare(self.plan.reference), "reference prepared (gp-ref table)")
        self.log.meta.update({"ref_name": self.plan.name, "ref_duration": self.plan.duration,
                              "plan_duration": self.plan.reference.duration,
                              "precompute_time": getattr(self.mpc, "precompute_time", None),
                              "build_time": getattr(self.mpc, "build_time", None)})

    # -- the 50 Hz loop --------------------------------------------------------------------------
    def _track(self) -> None:
        st = self.link.status
        ref_T = self.plan.reference.duration
        n_pre = max(1, int(round(self.s.prestream / self.period)))
        mode_sent_t: float | None = None
        tries = 0
        k = 0
        while True:
            k += 1
            if self.t_start is None:
                # pre-stream at the start of the reference, then ask for OFFBOARD (resend on timeout)
                ack = st.acks.get(MAV_CMD_DO_SET_MODE)
                if ack is not None and mode_sent_t is not None:
                    if ack[0] != MAV_RESULT_ACCEPTED:
                        raise FlightEnded(f"OFFBOARD rejected (MAV_RESULT {ack[0]}: {_result_words(ack[0])})")
                    self.t_start = self.t
                    self.log.meta["t_start"] = self.t_start
                    self.log.meta["ref_t0"] = self.t_start + self.plan.t0
                    self.event("OFFBOARD: flying the reference")
                elif k > n_pre and (mode_sent_t is None or self.t - mode_sent_t > self.s.command_timeout):
                    if tries >= self.s.command_retries:
                        raise FlightEnded("OFFBOARD was not accepted; the vehicle stays in its mode")
                    self.link.send_command(MAV_CMD_DO_SET_MODE, 1, 6, 0)
                    mode_sent_t, tries = self.t, tries + 1
            t_ref = 0.0 if self.t_start is None else self.t - self.t_start
            self._check_mode()
            self.control_step(t_ref, "track" if self.t_start is not None else "ground")
            self._wait_tick()
            if self.t_start is not None and t_ref >= ref_T:
                return

    def _check_mode(self) -> None:
        st = self.link.status
        if st.custom_mode == MODE_OFFBOARD:
            self._offboard_seen = True
        elif self._offboard_seen:
            raise FlightEnded(f"the vehicle left OFFBOARD (now {st.mode}); setpoints stopped, it flies itself",
                              land=False)

    def control_step(self, t_ref: float, phase: str) -> None:
        """Estimate, correct, solve, send: the one thing done at 50 Hz."""
        t0 = time.perf_counter()
        x = self.est.estimate(self.t)
        cmd = self.mpc.step(x, t_ref)
        thrust, rates, fb = cmd.thrust_collective, cmd.body_rates, 0
        ok = cmd.ok and math.isfinite(thrust) and bool(np.all(np.isfinite(rates)))   # never send NaN
        if ok:
            Xp, Up = self.mpc.predicted()
            self._good = _Good(t_ref, Xp, Up)
            if self._fallback_since is not None:
                self.event(f"solver recovered after {self._fallback_steps} fallback steps")
            self._fallback_since, self._fallback_steps = None, 0
        else:
            thrust, rates, fb = self._fallback(t_ref, cmd.status if not cmd.ok else "non-finite command")
        self.link.send_rates(self.t, thrust, rates)        # the lockstep ack: last message of the step
        step_time = time.perf_counter() - t0
        self._streaming = True
        self.est.set_input(thrust, rates, on_ground=self.link.status.landed_state == LANDED_ON_GROUND)
        self.log.step(self.t, phase, self.plan.reference.states_at(t_ref)[0], x, thrust, rates, ok, fb,
                      cmd.d, cmd.solve_time, step_time)

    def _fallback(self, t_ref: float, why: str):
        """The shifted last good solution for at most fallback_max s, then HOLD (FlightEnded)."""
        g = self._good
        if self._fallback_since is None:
            self._fallback_since = t_ref
            self.event(f"solve failed ({why}): flying the shifted last good solution")
        self._fallback_steps += 1
        if g is None or t_ref - self._fallback_since > self.s.fallback_max or t_ref - g.t_ref >= self.mpc.settings.horizon:
            self._request_hold(f"solver failing for {t_ref - self._fallback_since:.2f} s ({why})")
            raise FlightEnded(f"no good solution for {self.s.fallback_max:g} s; HOLD requested, landing")
        f = (t_ref - g.t_ref) / self.mpc.dt
        i = min(int(f), g.U.shape[0] - 1)
        thrust = float(g.U[i].sum())
        j = min(int(f) + 1, g.X.shape[0] - 1)           # rates at the next node, as MPC.step does
        rates = g.X[j, 10:13]
        if not (math.isfinite(thrust) and np.all(np.isfinite(rates))):
            self._request_hold("the last good solution is not finite")
            raise FlightEnded("no finite fallback; HOLD requested")
        return thrust, rates, self._fallback_steps

    def _request_hold(self, why: str) -> None:
        """Ask for HOLD with this tick's message (no setpoint follows): the vehicle hovers itself."""
        self.event(f"requesting HOLD: {why}")
        self.link.send_command(MAV_CMD_DO_SET_MODE, 1, 4, 3)
        self.link.send_timesync_ack(self.link.tick_us)     # this turn's ack: no setpoint
        self._streaming = False
        self._hold_requested = True
        self._wait_tick()                                   # the next turn, for what follows

    # -- the end ---------------------------------------------------------------------------------
    def _land(self) -> int:
        """HOLD (the vehicle's own position hold at the end point), then LAND, then wait disarmed."""
        st = self.link.status
        # keep streaming until the vehicle confirms HOLD, so it is never without a controller
        self.link.send_command(MAV_CMD_DO_SET_MODE, 1, 4, 3)
        t_end = self.t + self.s.command_timeout * self.s.command_retries
        while MAV_CMD_DO_SET_MODE not in st.acks or st.acks[MAV_CMD_DO_SET_MODE][0] != MAV_RESULT_ACCEPTED:
            if self.t > t_end:
                raise FlightEnded("HOLD was not accepted at the end of the reference")
            self.control_step(self.plan.reference.duration, "hold")
            self._wait_tick()
        self._streaming = False
        self.event("HOLD: reference done, landing")
        return self._land_and_wait()

    def _land_and_wait(self) -> int:
        st = self.link.status
        self.command(MAV_CMD_NAV_LAND, what="landing")
        t_end = self.t + self.s.land_timeout
        while self.t < t_end:
            self.idle_tick()
            if not st.armed and st.landed_state in (None, LANDED_ON_GROUND):
                self.event("landed and disarmed")
                return 0
        self.event(f"landing not confirmed within {self.s.land_timeout:g} s (mode {st.mode}, "
                   f"{'armed' if st.armed else 'disarmed'})")
        return 1

    def _land_after_abort(self) -> int:
        """After an early end: HOLD confirmed, then LAND (a careful companion brings it down)."""
        try:
            if self.link.status.custom_mode != MODE_HOLD:
                self.set_mode(MODE_HOLD, "HOLD")
            self._land_and_wait()
        except KeyboardInterrupt:
            return self._interrupted()
        except (OffboardError, LinkError) as exc:
            self.event(f"could not land after the early end ({exc}); the vehicle's failsafe acts")
        return 1

    def _interrupted(self) -> int:
        """Ctrl-C: in the air, the vehicle must be left hovering in HOLD, never falling."""
        st = self.link.status if self.link else None
        if st is None or not st.armed:
            self.event("interrupted (vehicle disarmed)")
            return 130
        self.event("interrupted: requesting HOLD")
        try:
            self.set_mode(MODE_HOLD, "HOLD after Ctrl-C")
            self.event("HOLD accepted: the vehicle hovers on its own")
        except (OffboardError, LinkError, KeyboardInterrupt) as exc:
            self.event(f"HOLD not confirmed ({exc}); the vehicle's offboard failsafe will act")
        return 130

    def _finish(self, code: int) -> None:
        self.log.meta.update({"exit_code": code, "mode": mode_name(self.link.status.custom_mode) if self.link else None,
                              "link": asdict(self.link.status) if self.link else None,
                              "estimator": asdict(self.est.stats),
                              "solver_failures": getattr(self.mpc, "failures", None),
                              "deviation_steps": getattr(self.mpc, "deviation_steps", None)})
        if self.link is not None:
            self.link.close()
        if self.opts.log:
            path = self.log.save(self.opts.log)
            self.say(f"flight log {path} ({self.log.n_steps} control steps)")
        summary = {"exit_code": code, "log": self.opts.log, "tlog": self.opts.tlog, **_step_stats(self.log)}
        print(json.dumps(summary), flush=True)


def _x13(o) -> np.ndarray:
    return np.concatenate([o.p, o.q, o.v, o.w])


def _step_stats(log: FlightLog) -> dict:
    a = log.arrays()
    track = a["phase"] == 2
    st = a["step_time"][track]
    if st.size == 0:
        return {"steps": int(a["t"].size)}
    return {"steps": int(a["t"].size), "step_time_median": float(np.median(st)),
            "step_time_p95": float(np.percentile(st, 95)), "fallback_steps": int(np.sum(a["fallback"][track] > 0))}


def _result_words(code: int) -> str:
    return {0: "accepted", 1: "temporarily rejected", 2: "denied", 3: "unsupported", 4: "failed",
            5: "in progress"}.get(int(code), "unknown")


# -- command line ------------------------------------------------------------------------------
DESCRIPTION = ("The offboard GP-MPC process: connects to the vehicle, downloads (or uploads) its mission, "
               "takes off, flies the mission reference at 50 Hz in OFFBOARD, holds and lands.")


def configure(p) -> None:
    p.add_argument("--connect", default=DEFAULT_URL,
                   help="pymavlink connection string to the vehicle (PX4 offboard convention: listen on 14540)")
    p.add_argument("--mission", metavar="FILE", default=None,
                   help="upload this mission (.plan or QGC WPL .waypoints) first; default: fly the one stored on the vehicle")
    p.add_argument("--controller", choices=("auto", "nominal", "gp-full", "gp-ref"), default="auto",
                   help="MPC corrections: none, GP at every node, or GP precomputed along the reference (the paper); "
                        "auto: gp-ref with the GP model (--model or the shipped one), nominal without one")
    p.add_argument("--model", metavar="FILE", default=None, help="GP model file (default: the shipped model)")
    p.add_argument("--settings", metavar="FILE", default=None,
                   help="settings TOML ([mpc], [estimator], [offboard]); default offboard/settings/default.toml")
    p.add_argument("--params", default="hummingbird", help="vehicle parameter set (name or TOML path)")
    p.add_argument("--arm", action="store_true", help="arm the vehicle (default: wait for a ground station to arm)")
    p.add_argument("--log", metavar="FILE.npz", default=None, help="write the flight log here (docs/logs.md)")
    p.add_argument("--tlog", metavar="FILE.tlog", default=None, help="write a MAVLink telemetry log here")
    p.add_argument("--drop-telemetry", type=float, default=0.0, metavar="P",
                   help="TEST ONLY: drop this share of ODOMETRY packets at random (seeded) before the estimator")
    p.add_argument("--seed", type=int, default=0, help="seed of --drop-telemetry")
    p.add_argument("--quiet", action="store_true", help="no status lines on stderr")


def run(args) -> int:
    opts = Options(**{f.name: getattr(args, f.name) for f in fields(Options)})

    def _term(signum, frame):
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, _term)     # a polite kill gets the same HOLD as Ctrl-C
    # Ctrl-C must reach us even when the launcher ignored SIGINT (a background job of a
    # non-interactive shell passes SIG_IGN on, and Python then installs no handler)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        proc = OffboardProcess(opts)
    except OffboardError as exc:
        print(f"offboard: {exc}", file=sys.stderr)
        return 2
    return proc.run()


def main(argv: list[str] | None = None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="python -m offboard", description=DESCRIPTION,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    configure(p)
    return run(p.parse_args(argv))
