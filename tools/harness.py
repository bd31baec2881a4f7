"""In-process closed loop: the SITL physics against the MPC, without MAVLink.

The same pieces the two processes run (``sitl.simulator.Simulator`` and ``offboard.mpc.MPC``),
composed in one loop that reads like the paper's block diagram:

    u = mpc.step(x_est, t)          # MPC -> collective thrust + body rates
    y = sim.advance(dt)             # rate controller, motors, drag, sensors
    x_est = estimator(y)            # the latest measurement, or the offboard Kalman filter

For fast tests and benchmarks. Noise on/off and seeds come from the simulator's NoiseConfig.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from offboard.mpc import MPC, Command
from offboard.reference.trajectory import Reference
from sitl.simulator import Simulator


class LatestMeasurement:
    """Pass-through estimator: the newest measurement of the span (no filtering)."""

    def __init__(self, x0: np.ndarray):
        self.x = np.array(x0, dtype=float)

    def __call__(self, measurements) -> np.ndarray:
        if measurements:
            self.x = np.array(measurements[-1].x, dtype=float)
        return self.x


class KalmanEstimate:
    """The offboard process's Kalman filter (offboard.estimator) in the harness: fed every
    measurement as ODOMETRY would carry it, and every command the MPC sends."""

    def __init__(self, params, x0: np.ndarray, settings=None, residual=None):
        from offboard.estimator import StateEstimator
        self.filter = StateEstimator(params, settings, residual)
        self.x = np.array(x0, dtype=float)

    def command(self, cmd: Command) -> None:
        if cmd.ok:
            self.filter.set_input(cmd.thrust_collective, cmd.body_rates)

    def __call__(self, measurements) -> np.ndarray:
        from offboard.estimator import Odometry
        for m in measurements:
            self.filter.update(Odometry(t=m.t, p=m.p, q=m.q, v=m.v, w=m.w))
        if self.filter.initialised:
            self.x = self.filter.estimate()
        return self.x


@dataclass
class FlightResult:
    controller: str
    reference_name: str
    t: np.ndarray                 # (n,) control instants, s
    x_true: np.ndarray            # (n,13) true state at t
    x_ref: np.ndarray             # (n,13) reference at t
    thrust: np.ndarray            # (n,) commanded collective thrust, N
    rates: np.ndarray             # (n,3) commanded body rates, rad/s
    rotors: np.ndarray            # (n,4) MPC rotor thrusts, N
    solve_time: np.ndarray        # (n,) controller step wall time, s
    ok: np.ndarray                # (n,) bool
    d: np.ndarray                 # (n,N,3) corrections used
    d_source: list[str] = field(default_factory=list)
    deviation_steps: int = 0      # gp-ref steps that took d_1.. from the predicted trajectory
    route: str = ""

    @property
    def position_error(self) -> np.ndarray:
        return np.linalg.norm(self.x_true[:, 0:3] - self.x_ref[:, 0:3], axis=1)

    @property
    def rms_error(self) -> float:
        """True root-mean-square of the Euclidean position error, m."""
        return float(np.sqrt(np.mean(self.position_error**2)))

    @property
    def mean_error(self) -> float:
        """Mean Euclidean position error (data_driven_mpc's 'RMSE'), m."""
        return float(np.mean(self.position_error))

    @property
    def max_error(self) -> float:
        return float(np.max(self.position_error))

    @property
    def failures(self) -> int:
        return int(np.count_nonzero(~self.ok))

    @property
    def finite(self) -> bool:
        return bool(np.all(np.isfinite(self.thrust)) and np.all(np.isfinite(self.rates))
                    and np.all(np.isfinite(self.rotors)))

    def summary(self) -> str:
        return (f"{self.controller}: rms {self.rms_error * 1e3:.1f} mm, mean {self.mean_error * 1e3:.1f} mm, "
                f"max {self.max_error * 1e3:.1f} mm, solve median {np.median(self.solve_time) * 1e3:.3f} ms, "
                f"failures {self.failures}, deviation steps {self.deviation_steps}")


def fly(mpc: MPC, reference: Reference, sim: Simulator, estimator=None, duration: float | None = None,
        x0: np.ndarray | None = None) -> FlightResult:
    """Fly ``reference`` with ``mpc`` on ``sim`` from x0 (default: the reference's start, airborne).

    ``estimator``: a callable measurements -> x13 (with an optional ``command(cmd)`` method that
    sees every command sent); default :class:`LatestMeasurement`, or :class:`KalmanEstimate`.
    """
    flight = _Flight(mpc, reference, sim, estimator, duration, x0)
    for k in range(flight.n):
        flight.step(k)
    return flight.result()


def fly_together(mpcs: list[MPC], reference: Reference, sims: list[Simulator],
                 duration: float | None = None) -> list[FlightResult]:
    """Several controllers on the same reference, one control step of each in turn (the order
    rotating every step): on a shared machine a load burst then hits all of them alike, which
    makes their timings comparable. Each has its own simulator; the flights do not interact."""
    flights = [_Flight(m, reference, s, None, duration, None) for m, s in zip(mpcs, sims)]
    n = flights[0].n
    for k in range(n):
        for j in range(len(flights)):
            flights[(j + k) % len(flights)].step(k)
    return [f.result() for f in flights]


class _Flight:
    """One closed loop: MPC -> vehicle -> estimator, a control period at a time."""

    def __init__(self, mpc: MPC, reference: Reference, sim: Simulator, estimator, duration, x0):
        self.mpc, self.reference, self.sim = mpc, reference, sim
        self.dt = 1.0 / mpc.settings.rate
        mpc.prepare(reference)
        sim.reset(reference.x_ref[0] if x0 is None else np.asarray(x0, float))
        self.est = estimator or LatestMeasurement(sim.x)
        self.n = int(round((reference.duration if duration is None else duration) / self.dt))
        self.rec = _Recorder(self.n, mpc.N)
        self.x_est = self.est([])

    def step(self, k: int) -> None:
        t = k * self.dt
        cmd = self.mpc.step(self.x_est, t)                   # MPC
        self.rec.add(k, t, self.sim.x, cmd)
        if cmd.ok:                                           # a failed solve is recorded, and the
            self.sim.set_rate_command(cmd.thrust_collective, cmd.body_rates)   # last good command held
            if hasattr(self.est, "command"):
                self.est.command(cmd)
        y = self.sim.advance(self.dt)                        # vehicle
        self.x_est = self.est(y)                             # estimator

    def result(self) -> FlightResult:
        rec, mpc = self.rec, self.mpc
        return FlightResult(controller=mpc.controller, reference_name=self.reference.name, t=rec.t,
                            x_true=rec.x, x_ref=self.reference.states_at(rec.t), thrust=rec.thrust,
                            rates=rec.rates, rotors=rec.rotors, solve_time=rec.solve, ok=rec.ok, d=rec.d,
                            d_source=rec.src, deviation_steps=mpc.deviation_steps, route=mpc.route)


class _Recorder:
    def __init__(self, n: int, N: int):
        self.t = np.zeros(n)
        self.x = np.zeros((n, 13))
        self.thrust = np.zeros(n)
        self.rates = np.zeros((n, 3))
        self.rotors = np.zeros((n, 4))
        self.solve = np.zeros(n)
        self.ok = np.zeros(n, bool)
        self.d = np.zeros((n, N, 3))
        self.src: list[str] = []

    def add(self, k: int, t: float, x: np.ndarray, cmd: Command) -> None:
        self.t[k], self.x[k] = t, x
        self.thrust[k], self.rates[k], self.rotors[k] = cmd.thrust_collective, cmd.body_rates, cmd.rotor_thrusts
        self.solve[k], self.ok[k], self.d[k] = cmd.solve_time, cmd.ok, cmd.d
        self.src.append(cmd.d_source)
