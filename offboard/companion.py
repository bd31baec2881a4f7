"""The companion's control step: estimate -> MPC -> a command that is safe to send -> the estimator.

One object does what happens at 50 Hz, for the offboard process and the in-process harness alike
(do-mpc's ``make_step`` habit: build it once, call :meth:`Companion.step` every period):

1. the state estimate at the tick's time (any estimator with ``update(odometry)``,
   ``estimate(t)``, ``set_input(thrust, rates, known, on_ground)``: offboard.estimator's
   ``build_estimator`` Kalman filter, or ``LatestMeasurement``, the newest measurement);
2. the MPC step, given the estimator's wind and unmodelled acceleration (air-relative GP input,
   offset-free correction: offboard.mpc);
3. never a non-finite command: a failed or non-finite solve is replaced by the shifted last good
   solution for at most ``fallback_max`` s; after that :class:`HoldRequired` is raised and the
   caller asks the vehicle for HOLD (it has no setpoint to send this tick);
4. with ``offset_free``, the filter's rate feedforward (-rate_tau d_w: the rotational half of the
   offset-free correction, docs/mpc.md) is added to the body rates while airborne;
5. the command goes to the estimator as the input in force from now on (the rates as sent).

Sending the command and logging it stay with the caller (the link and the flight log for the
process, the simulator and the record for the harness), so the step knows nothing of MAVLink.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import numpy as np

from .estimator import Odometry, Outcome

if TYPE_CHECKING:       # offboard.mpc pulls in casadi: not at the process's start-up
    from .mpc import Command


class HoldRequired(Exception):
    """No good solution for too long (or no finite fallback): the caller must request HOLD.
    ``why``: what failed (for the HOLD request); the message: how the flight ends."""

    def __init__(self, why: str, message: str):
        super().__init__(message)
        self.why = why


@dataclass(frozen=True)
class Good:
    """The last good MPC solution, for the fallback: states (N+1,13), inputs (N,4), at t_ref."""
    t_ref: float
    X: np.ndarray
    U: np.ndarray


@dataclass(slots=True)
class Step:
    """What one control step decided: the command to send (always finite) and how it came about.
    Not changed once built (not frozen: its constructor is on the lockstep turn, and a frozen
    one's per-field setattr costs some 2 us more)."""
    x_est: np.ndarray        # (13,) the estimate the MPC was given
    thrust: float            # N, collective
    rates: np.ndarray        # (3,) rad/s FLU
    ok: bool                 # the MPC's own solution (not a fallback)
    fallback: int            # 0, or the number of fallback steps in a row so far
    command: Command         # the MPC's output as it came (d, solve_time, status, ...)
    t_ref: float = math.nan  # s into the reference (Companion.commit keeps the solution at it)
    on_ground: bool = False  # the vehicle rested on the ground (the estimator's input)


def _finite3(v) -> bool:
    """np.all(np.isfinite(v)) of a 3-vector on its floats (a few numpy calls fewer per step)."""
    a, b, c = v.tolist() if isinstance(v, np.ndarray) else v
    return math.isfinite(a) and math.isfinite(b) and math.isfinite(c)


class Companion:
    """The control step and its fallback around one MPC and one estimator."""

    def __init__(self, mpc, estimator, fallback_max: float,
                 on_event: Callable[[str, float], None] | None = None):
        """``on_event(text, t)``: told when the fallback starts, recovers or gives up."""
        self.mpc = mpc
        self.est = estimator
        self.fallback_max = float(fallback_max)
        self._on_event = on_event or (lambda text, t: None)
        self._good: Good | None = None
        self._fallback_steps = 0
        self._fallback_since: float | None = None

    def measure(self, odometry: Odometry) -> Outcome:
        """One measurement for the estimator (in arrival order; it sorts them out by time)."""
        return self.est.update(odometry)

    def step(self, t: float, t_ref: float, on_ground: bool = False) -> Step:
        """The command for simulated time t, t_ref into the reference. ``on_ground``: the vehicle
        rests on the ground (the estimator's input then accelerates nothing). Raises HoldRequired.
        :meth:`decide`, then :meth:`commit`."""
        s = self.decide(t, t_ref, on_ground)
        self.commit(s)
        return s

    def decide(self, t: float, t_ref: float, on_ground: bool = False) -> Step:
        """The command alone (what must be known before it is sent): the step without its
        bookkeeping. The caller sends it, then calls :meth:`commit` with it before anything else
        touches the estimator or the MPC, so the offboard process's lockstep ack leaves before the
        work only the next step needs (docs/performance.md "The offboard turn")."""
        x = self.est.estimate(t)
        wind, accel = self._disturbance()
        cmd = self.mpc.step(x, t_ref, wind, accel)
        thrust, rates, fb = cmd.thrust_collective, cmd.body_rates, 0
        ok = cmd.ok and math.isfinite(thrust) and _finite3(rates)   # never send NaN
        if ok:
            if self._fallback_since is not None:
                self._on_event(f"solver recovered after {self._fallback_steps} fallback steps", t)
            self._fallback_since, self._fallback_steps = None, 0
        else:
            thrust, rates, fb = self._fallback(t, t_ref, cmd.status if not cmd.ok else "non-finite command")
        # the proportional rate loop settles off the planned rates under the filter's d_w; here,
        # not in MPC.step, so the Python and compiled steps stay one computation
        if self.mpc.settings.offset_free and hasattr(self.est, "rate_feedforward") and not on_ground:
            rates = rates + self.est.rate_feedforward()
        return Step(x, thrust, rates, ok, fb, cmd, t_ref, on_ground)

    def commit(self, s: Step) -> None:
        """What the next step needs of this one (after :meth:`decide`, before the next measurement):
        the command goes to the estimator as the input in force from now on (the rates as sent),
        and a good solution is kept for the fallback (the MPC's prediction is unchanged until its
        next step)."""
        if s.ok:
            Xp, Up = self.mpc.predicted()
            self._good = Good(s.t_ref, Xp, Up)
        self.est.set_input(s.thrust, s.rates, on_ground=s.on_ground)

    def _disturbance(self):
        """The estimator's wind and unmodelled acceleration (offboard.estimator.StateEstimator),
        or (None, None) for an estimator without them (LatestMeasurement): still air, no offset."""
        est = self.est
        if not hasattr(est, "unmodelled_acceleration"):
            return None, None
        return est.wind, est.unmodelled_acceleration()

    def _fallback(self, t: float, t_ref: float, why: str) -> tuple[float, np.ndarray, int]:
        """The shifted last good solution for at most fallback_max s, then HoldRequired."""
        g = self._good
        if self._fallback_since is None:
            self._fallback_since = t_ref
            self._on_event(f"solve failed ({why}): flying the shifted last good solution", t)
        self._fallback_steps += 1
        stale = g is None or t_ref - g.t_ref >= self.mpc.settings.horizon    # nothing left to shift
        if stale or t_ref - self._fallback_since > self.fallback_max:
            raise HoldRequired(f"solver failing for {t_ref - self._fallback_since:.2f} s ({why})",
                               f"no good solution for {self.fallback_max:g} s; HOLD requested, landing")
        f = (t_ref - g.t_ref) / self.mpc.dt
        i = min(int(f), g.U.shape[0] - 1)
        thrust = float(g.U[i].sum())
        j = min(int(f) + 1, g.X.shape[0] - 1)           # rates at the next node, as MPC.step does
        rates = g.X[j, 10:13]
        if not (math.isfinite(thrust) and np.all(np.isfinite(rates))):
            raise HoldRequired("the last good solution is not finite", "no finite fallback; HOLD requested")
        return thrust, rates, self._fallback_steps
