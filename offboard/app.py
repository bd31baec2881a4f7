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

The control step is lean: estimate, correct, solve, send (offboard.companion, the step the
in-process harness flies too). Everything else happens before flight. The lockstep turns, command
retries and messages are offboard.session's; this module holds the CLI and the flight sequence.

Robustness: a failed or non-finite solve never reaches the vehicle; the shifted last good
solution is flown for at most ``fallback_max`` s, then HOLD is requested and the flight ends with
the vehicle's LAND. No telemetry for ``link_timeout`` s: setpoints stop (the vehicle's offboard
failsafe acts) and the process says so. Ctrl-C (or SIGTERM) in the air requests HOLD and waits
for the vehicle to accept it: the vehicle is left hovering, never falling.

Exit codes: 0 flown and landed; 1 the flight ended early (fallback HOLD, vehicle left OFFBOARD,
landing not confirmed); 2 setup error (bad file, no vehicle, rejected command); 3 link lost;
4 the vehicle crashed, was terminated or disarmed in the air (never reported as a landing);
5 the flight did not track (estimator restart storm, tilt beyond max_tilt; offboard.verdict);
130 interrupted (vehicle left in HOLD).
"""
from __future__ import annotations

import importlib
import json
import math
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, fields

import numpy as np

from models import px4
from models.codeid import code_digest
from models.params import ParamsError, VehicleParams, load_params

from .companion import Companion, HoldRequired
from .estimator import build_estimator
from .flightlog import FlightLog
from .link import LinkError, VehicleLink
from .references import ReferenceBuilder
from .session import Background, Session, stored_items
from .settings import (DEFAULT_SETTINGS, OffboardError, bundled_settings, choose_controller, load_residual,
                       read_settings)
from .verdict import EXIT_CRASH, FlightVerdict

DEFAULT_URL = "udpin:0.0.0.0:14540"


class FlightEnded(Exception):
    """The flight stopped early (fallback HOLD, vehicle left OFFBOARD); the reason is the message.
    ``land``: whether this process should still bring the vehicle down with LAND."""

    def __init__(self, why: str, land: bool = True, code: int = 1):
        super().__init__(why)
        self.land = land
        self.code = code        # the exit code: 1 ended early, 4 crashed, 5 did not track (offboard.verdict)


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
    mission_timeout: float | None = None     # wall s to wait for an upload when the vehicle has none
    allow_model_mismatch: bool = False


class OffboardProcess:
    """The flight sequence; the turns and commands are the session's, the 50 Hz step the companion's."""

    def __init__(self, opts: Options):
        try:
            self.params: VehicleParams = load_params(opts.params)
        except ParamsError as exc:
            raise OffboardError(str(exc)) from exc
        if opts.controller == "auto":
            choice = choose_controller(opts.controller, opts.model, self.params.name)
            opts.controller = choice.controller
            if opts.controller == "nominal" and not opts.quiet:
                print(f"offboard: --controller auto: {choice.note}", file=sys.stderr)
        self.opts = opts
        self.mpc_settings, self.est_settings, self.s = read_settings(opts.settings, self.params.name)
        if not opts.settings and bundled_settings(self.params.name) != DEFAULT_SETTINGS and not opts.quiet:
            print(f"offboard: settings {bundled_settings(self.params.name).name} (bundled for "
                  f"{self.params.name}; --settings overrides)", file=sys.stderr)
        self.residual, self.model_path = load_residual(
            opts.controller, opts.model, self.params, allow_other_vehicle=opts.allow_model_mismatch,
            warn=None if opts.quiet else lambda text: print(f"offboard: {text}", file=sys.stderr))
        self.upload_items = _read_upload(opts.mission) if opts.mission else None   # before any vehicle
        self.references = ReferenceBuilder(opts.params, self.params)   # run() starts its worker process
        self.period = 1.0 / self.mpc_settings.rate
        # the same estimator for every controller (a fair comparison): the known drag law, not the GP
        self.est = build_estimator(self.params, self.est_settings)
        self.log = FlightLog(horizon=self.mpc_settings.nodes, meta={
            "controller": opts.controller, "model": self.model_path, "settings": opts.settings or "default",
            "params": self.params.name, "dt": self.period, "horizon": self.mpc_settings.nodes,
            "drop_telemetry": opts.drop_telemetry, "seed": opts.seed, "code": code_digest()})
        self.session = Session(self.s, self.log, self.est, opts.quiet)
        self.mpc = self.plan = None
        self.companion: Companion | None = None
        self.t_start: float | None = None   # simulated time at which the flight reference started
        self._offboard_seen = False
        self.mission: FlightMission | None = None
        self.verdict = FlightVerdict(self.s)    # crashed? tracked? (exit codes 4, 5)

    @property
    def t(self) -> float:
        """Simulated time of the current tick."""
        return self.session.t

    @property
    def link(self) -> VehicleLink | None:
        return self.session.link

    # -- the flight ----------------------------------------------------------------------------
    def run(self) -> int:
        o = self.opts
        code = 2
        try:
            try:
                self.session.link = VehicleLink(
                    o.connect, max_collective_thrust=self.params.max_collective_thrust, period=self.period,
                    tlog=o.tlog, drop_telemetry=o.drop_telemetry, seed=o.seed,
                    on_text=lambda t, text: (self.verdict.on_text(text), self.session.event(text, t)))
            except (LinkError, ValueError, OSError) as exc:
                raise OffboardError(f"cannot open the link: {exc}") from exc
            self.session.say(f"listening on {o.connect}; controller {o.controller}"
                             + (f", model {self.model_path}" if self.model_path else ""))
            code = self._fly()
        except KeyboardInterrupt:
            code = self._interrupted()
        except LinkError as exc:
            self.session.event(f"link lost: {exc}; setpoints stopped, the vehicle's failsafe takes over")
            code = 3
        except FlightEnded as exc:
            self.session.event(f"flight ended early: {exc}")
            code = exc.code
            if exc.land and self.link.status.armed:
                code = max(code, self._land_after_abort())
            elif code == EXIT_CRASH:
                code = self.verdict.follow_down(self.session, code)
        except OffboardError as exc:
            self.session.event(f"error: {exc}")
            code = 2
        finally:
            code = self.verdict.final_code(code, self.session)
            self._finish(code)
        return code

    def _fly(self) -> int:
        building = Background(self._build_mpc, "MPC built")   # needs no vehicle: not with the SITL frozen
        self.session.wait_vehicle(self.opts.connect)
        self.references.speculate(stored_items(self.upload_items, 0), self.link.status.home, self.est)  # as it uploads
        self.session.upload(self.upload_items, self.opts.mission)   # this first turn, as the MPC build ends
        self.mpc = self.session.finish(building)
        self.companion = Companion(self.mpc, self.est, self.s.fallback_max, on_event=self.session.event)
        items = self.session.mission(self.upload_items, self.opts.mission_timeout)
        self.mission = FlightMission(self.session, self.references, self.est, self.session.home(), self.opts.mission_timeout)
        self.mission.plan(items)
        self._arm()
        while self.mission.replaced_before_takeoff():   # a new upload (or a clear) before take-off
            if not self.link.status.armed:
                self._arm()
        self.references.close()     # the reference is final: the worker's exit overlaps the take-off
        self._takeoff(self.mission.takeoff_alt)
        self._prepare(self.mission.reference)
        self._track()
        return self._land()

    def _build_mpc(self):
        from models.dynamics import NominalModel
        from .mpc import MPC, MPCError
        try:
            return MPC(NominalModel(self.params), self.mpc_settings, self.opts.controller, self.residual)
        except MPCError as exc:
            raise OffboardError(str(exc)) from exc

    def _arm(self) -> None:
        st = self.link.status
        if st.armed:
            self.session.event("vehicle already armed")
            return
        if self.opts.arm:
            self.session.command(px4.Cmd.COMPONENT_ARM_DISARM, 1, what="arming")
        else:
            self.session.say("waiting for a ground station to arm the vehicle ...")
            end = time.monotonic() + self.s.arm_timeout
            while not st.armed:
                self.session.idle_tick(pace_wall=True)
                self.mission.replaced_before_takeoff()
                if time.monotonic() > end:
                    raise OffboardError(f"not armed within {self.s.arm_timeout:g} s: arm from a ground station "
                                        "or pass --arm")
        t_end = self.t + 2.0
        while not st.armed and self.t < t_end:      # the ack comes before the next HEARTBEAT
            self.session.idle_tick()
        self.session.event("armed")

    def _takeoff(self, altitude: float) -> None:
        """The vehicle's AUTO.TAKEOFF to the altitude where the reference starts (above home)."""
        home_alt = self.link.status.home[2]
        self.session.command(px4.Cmd.NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, home_alt + altitude,
                             what="take-off")
        self.session.event(f"taking off to {altitude:.2f} m")
        t_end = self.t + self.s.takeoff_timeout
        settled = 0.0
        while self.t < t_end:
            self.session.idle_tick()
            self.mission.tell_late_change()
            x = self.est.estimate()
            close = abs(x[2] - altitude) < 0.15 and np.linalg.norm(x[7:10]) < 0.2
            settled = settled + self.period if close else 0.0
            if settled >= 0.5:
                self.session.event(f"take-off done at z={x[2]:.2f} m")
                return
        raise FlightEnded(f"take-off did not reach {altitude:.2f} m within {self.s.takeoff_timeout:g} s")

    def _prepare(self, mission_ref) -> None:
        from .reference.plan import flight_plan, yaw_of
        x = self.est.estimate()
        self.plan = self.session.busy(lambda: flight_plan(self.params, mission_ref, x[0:3], yaw_of(x[3:7]),
                                                          self.s.hold_before, self.s.hold_after,
                                                          self.s.climb_speed), "flight plan built")
        self.session.busy(lambda: self.mpc.prepare(self.plan.reference), "reference prepared (gp-ref table)")
        ref = self.plan.reference
        self.log.set_reference(ref.t, ref.x_ref, ref.u_ref)      # the replay prepares the same reference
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
                ack = st.acks.get(px4.Cmd.DO_SET_MODE)
                if ack is not None and mode_sent_t is not None:
                    if ack[0] != px4.Result.ACCEPTED:
                        raise FlightEnded(f"OFFBOARD rejected (MAV_RESULT {ack[0]}: {px4.result_words(ack[0])})")
                    self.t_start = self.t
                    self.log.meta["t_start"] = self.t_start
                    self.log.meta["ref_t0"] = self.t_start + self.plan.t0
                    self.session.event("OFFBOARD: flying the reference")
                elif k > n_pre and (mode_sent_t is None or self.t - mode_sent_t > self.s.command_timeout):
                    if tries >= self.s.command_retries:
                        raise FlightEnded("OFFBOARD was not accepted; the vehicle stays in its mode")
                    self.session.send_mode(px4.OFFBOARD)
                    mode_sent_t, tries = self.t, tries + 1
            t_ref = 0.0 if self.t_start is None else self.t - self.t_start
            self._check_mode()
            self.mission.tell_late_change()
            self.control_step(t_ref, "track" if self.t_start is not None else "ground")
            self.session.wait_tick()
            if self.t_start is not None and t_ref >= ref_T:
                return

    def _check_mode(self) -> None:
        if self.link.status.custom_mode == px4.OFFBOARD.custom_mode:
            self._offboard_seen = True
        elif self._offboard_seen:
            raise FlightEnded(f"the vehicle left OFFBOARD (now {self.link.status.mode}); setpoints stopped, it flies "
                              "itself", land=False)

    def control_step(self, t_ref: float, phase: str) -> None:
        """The companion's step, sent as this turn's ack and logged; HOLD when it gives up."""
        t0 = time.perf_counter()
        on_ground = self.link.status.landed_state == px4.LandedState.ON_GROUND
        try:
            step = self.companion.decide(self.t, t_ref, on_ground)
        except HoldRequired as exc:
            self._request_hold(exc.why)
            raise FlightEnded(str(exc)) from exc
        self.link.send_rates(self.t, step.thrust, step.rates)   # the lockstep ack: last message of the step
        step_time, cmd = time.perf_counter() - t0, step.command
        self.companion.commit(step)      # after the ack (the SITL runs on), as the log and the verdict
        self.log.step(self.t, phase, None, step.x_est, step.thrust, step.rates,   # x_ref: the plan's at t_ref, at the end
                      step.ok, step.fallback, cmd.d, cmd.solve_time, step_time, t_ref=t_ref, on_ground=on_ground)
        bad = self.verdict.check(step.x_est, self.est.stats.restarts, self.link.status.armed, self.t_start is not None)
        if bad is not None:
            if bad.hold:
                self._request_hold(bad.why)
            raise FlightEnded(bad.why, land=bad.hold, code=bad.code)

    def _request_hold(self, why: str) -> None:
        """Ask for HOLD with this tick's message (no setpoint follows): the vehicle hovers itself."""
        self.session.event(f"requesting HOLD: {why}")
        self.session.send_mode(px4.HOLD)
        self.session.end_turn_without_setpoint()            # the next turn, for what follows

    # -- the end ---------------------------------------------------------------------------------
    def _land(self) -> int:
        """HOLD (the vehicle's own position hold at the end point), then LAND, then wait disarmed."""
        st = self.link.status
        # keep streaming until the vehicle confirms HOLD, so it is never without a controller
        self.session.send_mode(px4.HOLD)
        t_end = self.t + self.s.command_timeout * self.s.command_retries
        while px4.Cmd.DO_SET_MODE not in st.acks or st.acks[px4.Cmd.DO_SET_MODE][0] != px4.Result.ACCEPTED:
            if self.t > t_end:
                raise FlightEnded("HOLD was not accepted at the end of the reference")
            self.control_step(self.plan.reference.duration, "hold")
            self.session.wait_tick()
        self.session.event("HOLD: reference done, landing")
        return self._land_and_wait()

    def _land_and_wait(self) -> int:
        st = self.link.status
        self.session.command(px4.Cmd.NAV_LAND, what="landing")
        t_end = self.t + self.s.land_timeout
        while self.t < t_end:
            self.session.idle_tick()
            if self.verdict.crash is not None:
                return EXIT_CRASH          # run() says so; never "landed and disarmed"
            if not st.armed and st.landed_state in (None, px4.LandedState.ON_GROUND):
                self.session.event("landed and disarmed")
                return 0
        self.session.event(f"landing not confirmed within {self.s.land_timeout:g} s (mode {st.mode}, "
                           f"{'armed' if st.armed else 'disarmed'})")
        return 1

    def _land_after_abort(self) -> int:
        """After an early end: HOLD confirmed, then LAND (a careful companion brings it down)."""
        try:
            if self.link.status.custom_mode != px4.HOLD.custom_mode:
                self.session.set_mode(px4.HOLD, "HOLD")
            self._land_and_wait()
        except KeyboardInterrupt:
            return self._interrupted()
        except (OffboardError, LinkError) as exc:
            self.session.event(f"could not land after the early end ({exc}); the vehicle's failsafe acts")
        return 1

    def _interrupted(self) -> int:
        """Ctrl-C: in the air, the vehicle must be left hovering in HOLD, never falling."""
        st = self.link.status if self.link else None
        if st is None or not st.armed:
            self.session.event("interrupted (vehicle disarmed)")
            return 130
        self.session.event("interrupted: requesting HOLD")
        try:
            self.session.set_mode(px4.HOLD, "HOLD after Ctrl-C")
            self.session.event("HOLD accepted: the vehicle hovers on its own")
        except (OffboardError, LinkError, KeyboardInterrupt) as exc:
            self.session.event(f"HOLD not confirmed ({exc}); the vehicle's offboard failsafe will act")
        return 130

    def _finish(self, code: int) -> None:
        self.log.meta.update({"exit_code": code, "mode": px4.mode_name(self.link.status.custom_mode) if self.link else None,
                              "link": asdict(self.link.status) if self.link else None,
                              "estimator": asdict(self.est.stats),
                              "solver_failures": getattr(self.mpc, "failures", None),
                              "deviation_steps": getattr(self.mpc, "deviation_steps", None)})
        if self.link is not None:
            self.link.close()
        if self.opts.log:
            path = self.log.save(self.opts.log)
            self.session.say(f"flight log {path} ({self.log.n_steps} control steps)")
        summary = {"exit_code": code, "log": self.opts.log, "tlog": self.opts.tlog, **_step_stats(self.log),
                   "timing": self.session.timing_summary(self.mpc, self.references)}
        print(json.dumps(summary), flush=True)


class FlightMission:
    """The mission a flight flies: the items downloaded last, their reference
    (offboard.reference.mission.flown_reference: what lies between the vehicle's take-off and its
    landing) and the take-off altitude. Until take-off a new upload replaces them; after it, a
    change is only reported."""

    def __init__(self, session: Session, references: ReferenceBuilder, estimator, home, wait_timeout: float | None):
        self.session, self.references, self.est, self.home = session, references, estimator, home
        self.wait_timeout = wait_timeout
        self.reference = None
        self.takeoff_alt = 0.0
        self._late_change_told = False

    def plan(self, items) -> None:
        from .reference.trajectory import TrajectoryError
        try:
            # in a thread with keep-alives: on a loaded machine the build can outlast the SITL's
            # lockstep timeout, and a real-time fallback would change the flight
            start = self.est.estimate()[0:3]
            ref = self.references.build(self.session, items, self.home, start)
        except (TrajectoryError, ValueError) as exc:
            raise OffboardError(f"cannot build a reference from the mission: {exc}") from exc
        takeoff_alt = float(ref.x_ref[0, 2])
        if takeoff_alt < 0.5:
            raise OffboardError(f"the mission reference starts {takeoff_alt:.2f} m above home: give a NAV_TAKEOFF "
                                "or a first waypoint at least 0.5 m up")
        self.session.event(f"reference {ref.name!r}: {ref.duration:.1f} s, peak speed {ref.speed.max():.2f} m/s, "
                           f"starting at {np.round(ref.x_ref[0, 0:3], 2).tolist()}")
        self.reference, self.takeoff_alt = ref, takeoff_alt

    def replaced_before_takeoff(self) -> bool:
        """The vehicle announces another mission than the one downloaded (a ground station uploaded
        or cleared one): download it and build its reference (waiting for one if it was cleared).
        True if the mission changed."""
        s = self.session
        if not s.mission_changed():
            return False
        items = s.download()
        if not items:
            items = s.wait_for_mission(self.wait_timeout)
        elif not s.plans.last_was_new:
            return False          # the same items: only the vehicle's word for them was new
        s.event("mission replaced before take-off: flying the new one")
        self.plan(items)
        return True

    def tell_late_change(self) -> None:
        """After take-off the reference stays (it is flown, and precomputed): say so once."""
        if not self._late_change_told and self.session.mission_changed():
            self._late_change_told = True
            self.session.event("the vehicle's mission changed after take-off: this flight goes on with the one "
                               "downloaded before; run the offboard process again to fly the new one")


def _read_upload(path: str):
    """The mission file's items, checked as the vehicle would check them (OffboardError if not)."""
    from models.mission import MissionFileError, check_items, read_mission
    try:
        items = read_mission(path)
    except MissionFileError as exc:
        raise OffboardError(str(exc)) from exc
    bad = check_items(items, 0)
    if bad is not None:
        raise OffboardError(f"{path}: the vehicle would reject it: {bad}")
    return items


def _step_stats(log: FlightLog) -> dict:
    a = log.arrays()
    track = a["phase"] == 2
    st = a["step_time"][track]
    if st.size == 0:
        return {"steps": int(a["t"].size)}
    return {"steps": int(a["t"].size), "step_time_median": float(np.median(st)),
            "step_time_p95": float(np.percentile(st, 95)), "fallback_steps": int(np.sum(a["fallback"][track] > 0))}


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
    p.add_argument("--allow-model-mismatch", action="store_true",
                   help="fly a GP model trained for another parameter set than --params (refused otherwise; "
                        "a warning is printed)")
    p.add_argument("--settings", metavar="FILE", default=None,
                   help="settings TOML ([mpc], [estimator], [offboard]); default offboard/settings/default.toml")
    p.add_argument("--params", default="hummingbird", help="vehicle parameter set (name or TOML path)")
    p.add_argument("--arm", action="store_true", help="arm the vehicle (default: wait for a ground station to arm)")
    p.add_argument("--mission-timeout", type=_positive, default=None, metavar="S",
                   help="with no mission on the vehicle, wait this many wall seconds for a ground station to upload "
                        "one, then give up (exit 2); default: wait until one comes (Ctrl-C ends the wait)")
    p.add_argument("--log", metavar="FILE.npz", default=None, help="write the flight log here (docs/logs.md)")
    p.add_argument("--tlog", metavar="FILE.tlog", default=None, help="write a MAVLink telemetry log here")
    p.add_argument("--drop-telemetry", type=float, default=0.0, metavar="P",
                   help="TEST ONLY: drop this share of ODOMETRY packets at random (seeded) before the estimator")
    p.add_argument("--seed", type=int, default=0, help="seed of --drop-telemetry")
    p.add_argument("--quiet", action="store_true", help="no status lines on stderr")


def _positive(text: str) -> float:
    import argparse
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not (math.isfinite(v) and v > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: give a positive number of seconds")
    return v


# Modules the flight needs only after the vehicle is found: imported in a background thread while
# the process waits for it, not inside the lockstep flight, where offboard.reference.mission's
# scipy.interpolate (about 0.9 s CPU, docs/performance.md "The offboard tick") froze the SITL.
PRELOAD = ("offboard.reference.mission", "offboard.reference.plan")


def preload(modules=PRELOAD) -> threading.Thread:
    """Import ``modules`` in a daemon thread (the flight's own import then finds them loaded, or
    waits on the import lock for the one under way)."""
    def work() -> None:
        for name in modules:
            try:
                importlib.import_module(name)
            except Exception:   # noqa: BLE001 -- the flight's own import raises it again, where it is reported
                return
    th = threading.Thread(target=work, name="preload", daemon=True)
    th.start()
    return th


def run(args, worker=None) -> int:
    """The process; ``worker``: a reference worker already started (offboard.reference.worker)."""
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
        if worker is not None:
            worker.close()
        return 2
    # the mission reference's module (scipy) in the worker process; in this one only without it
    preload(PRELOAD if not proc.references.start_worker(worker) else PRELOAD[1:])
    try:
        return proc.run()
    finally:
        proc.references.close()


def main(argv: list[str] | None = None, worker=None) -> int:
    import argparse
    p = argparse.ArgumentParser(prog="python -m offboard", description=DESCRIPTION,
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    configure(p)
    return run(p.parse_args(argv), worker)
