"""In-process closed loop: the SITL physics against the offboard companion, without MAVLink.

The same pieces the two processes run (``sitl.simulator.Simulator`` and the offboard process's
control step, ``offboard.companion.Companion`` around ``offboard.mpc.MPC``), composed in one
loop that reads like the paper's block diagram:

    u = companion.step(t, t)        # estimate -> MPC -> collective thrust + body rates (fallback)
    y = sim.advance(dt)             # rate controller, motors, drag, sensors
    companion.measure(y)            # the newest measurement, or the offboard Kalman filter

For fast tests and benchmarks. Noise on/off and seeds come from the simulator's NoiseConfig.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from offboard.companion import Companion, HoldRequired
from offboard.estimator import LatestMeasurement, Odometry
from offboard.mpc import MPC, Command
from offboard.settings import OffboardSettings
from offboard.reference.trajectory import Reference
from sitl.simulator import Simulator
from tools.evaluation import tracking_errors


@dataclass
class HarnessFlight:
    """One in-process flight's time series (the harness's record). Its error metrics come from
    tools.evaluation; the experiment layer turns it into its FlightResult."""
    controller: str
    reference_name: str
    t: np.ndarray                 # (n,) control instants, s
    x_true: np.ndarray            # (n,13) true state at t
    x_ref: np.ndarray             # (n,13) reference at t
    thrust: np.ndarray            # (n,) commanded collective thrust, N
    rates: np.ndarray             # (n,3) commanded body rates, rad/s
    rotors: np.ndarray            # (n,4) MPC rotor thrusts, N
    solve_time: np.ndarray        # (n,) controller step wall time, s
    ok: np.ndarray                # (n,) bool: the MPC's own finite solution (else a fallback was sent)
    d: np.ndarray                 # (n,N,3) corrections used
    x_est: np.ndarray             # (n,13) the estimate the MPC was given
    fallback: np.ndarray          # (n,) fallback steps in a row (0: the MPC's own solution)
    d_source: list[str] = field(default_factory=list)
    deviation_steps: int = 0      # gp-ref steps that took d_1.. from the predicted trajectory
    route: str = ""
    hold: str | None = None       # why the companion gave up (HOLD) and the flight ended early

    @property
    def position_error(self) -> np.ndarray:
        return np.linalg.norm(self.x_true[:, 0:3] - self.x_ref[:, 0:3], axis=1)

    @property
    def errors(self) -> dict[str, float]:
        """tools.evaluation.tracking_errors of the true position against the reference."""
        return tracking_errors(self.x_true[:, 0:3], self.x_ref[:, 0:3])

    @property
    def rms_error(self) -> float:
        """True root-mean-square of the Euclidean position error, m."""
        return self.errors["rms"]

    @property
    def mean_error(self) -> float:
        """Mean Euclidean position error (data_driven_mpc's 'RMSE'), m."""
        return self.errors["mean"]

    @property
    def max_error(self) -> float:
        return self.errors["max"]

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
        x0: np.ndarray | None = None, fallback_max: float | None = None) -> HarnessFlight:
    """Fly ``reference`` with ``mpc`` on ``sim`` from x0 (default: the reference's start, airborne).

    ``estimator``: what the companion estimates with (``update``, ``estimate``, ``set_input``):
    default offboard.estimator.LatestMeasurement (no filter), or ``build_estimator(params)``, the
    offboard Kalman filter. It is given the start state as its first measurement (t = 0).
    ``fallback_max``: as the offboard process's [offboard] setting (default its default); when the
    companion gives up the flight ends there (``hold`` says why).
    """
    flight = _Flight(mpc, reference, sim, estimator, duration, x0, fallback_max)
    for k in range(flight.n):
        if not flight.step(k):
            break
    return flight.result()


def fly_together(mpcs: list[MPC], reference: Reference, sims: list[Simulator],
                 duration: float | None = None) -> list[HarnessFlight]:
    """Several controllers on the same reference, one control step of each in turn (the order
    rotating every step): on a shared machine a load burst then hits all of them alike, which
    makes their timings comparable. Each has its own simulator; the flights do not interact."""
    flights = [_Flight(m, reference, s, None, duration, None, None) for m, s in zip(mpcs, sims)]
    n = flights[0].n
    for k in range(n):
        for j in range(len(flights)):
            f = flights[(j + k) % len(flights)]
            if f.hold is None:
                f.step(k)
    return [f.result() for f in flights]


def build_companion(mpc: MPC, reference: Reference, estimator=None, fallback_max: float | None = None) -> Companion:
    """The companion the harness flies: ``mpc`` prepared on ``reference`` (the gp-ref table),
    ``estimator`` (default LatestMeasurement), the fallback bound (default the [offboard] one).
    The replay of a process flight builds its companion here too (tests/test_companion_replay.py)."""
    mpc.prepare(reference)
    return Companion(mpc, estimator if estimator is not None else LatestMeasurement(),
                     OffboardSettings().fallback_max if fallback_max is None else fallback_max)


class _Flight:
    """One closed loop: companion (estimator + MPC) -> vehicle, a control period at a time."""

    def __init__(self, mpc: MPC, reference: Reference, sim: Simulator, estimator, duration, x0, fallback_max):
        self.mpc, self.reference, self.sim = mpc, reference, sim
        self.dt = 1.0 / mpc.settings.rate
        self.companion = build_companion(mpc, reference, estimator, fallback_max)
        sim.reset(reference.x_ref[0] if x0 is None else np.asarray(x0, float))
        x = sim.x                                            # the start state: the first measurement
        self.companion.measure(Odometry(t=sim.t, p=x[0:3], q=x[3:7], v=x[7:10], w=x[10:13]))
        self.n = int(round((reference.duration if duration is None else duration) / self.dt))
        self.rec = _Recorder(self.n, mpc.N)
        self.hold: str | None = None

    def step(self, k: int) -> bool:
        """Control step k; False once the companion gave up (HOLD: the flight ends there)."""
        t = k * self.dt
        try:
            s = self.companion.step(t, t)                    # estimate -> MPC -> command
        except HoldRequired as exc:
            self.hold = exc.why
            return False
        self.rec.add(k, t, self.sim.x, s)
        self.sim.set_rate_command(s.thrust, s.rates)
        for m in self.sim.advance(self.dt):                  # vehicle
            self.companion.measure(m)                        # estimator
        return True

    def result(self) -> HarnessFlight:
        rec, mpc = self.rec, self.mpc
        n = rec.k
        return HarnessFlight(controller=mpc.controller, reference_name=self.reference.name, t=rec.t[:n],
                            x_true=rec.x[:n], x_ref=self.reference.states_at(rec.t[:n]), thrust=rec.thrust[:n],
                            rates=rec.rates[:n], rotors=rec.rotors[:n], solve_time=rec.solve[:n], ok=rec.ok[:n],
                            d=rec.d[:n], x_est=rec.x_est[:n], fallback=rec.fallback[:n], d_source=rec.src,
                            deviation_steps=mpc.deviation_steps, route=mpc.route, hold=self.hold)


class _Recorder:
    def __init__(self, n: int, N: int):
        self.k = 0                      # steps recorded
        self.t = np.zeros(n)
        self.x = np.zeros((n, 13))
        self.x_est = np.zeros((n, 13))
        self.thrust = np.zeros(n)
        self.rates = np.zeros((n, 3))
        self.rotors = np.zeros((n, 4))
        self.solve = np.zeros(n)
        self.ok = np.zeros(n, bool)
        self.fallback = np.zeros(n, int)
        self.d = np.zeros((n, N, 3))
        self.src: list[str] = []

    def add(self, k: int, t: float, x: np.ndarray, s) -> None:
        cmd: Command = s.command
        self.t[k], self.x[k], self.x_est[k] = t, x, s.x_est
        self.thrust[k], self.rates[k], self.rotors[k] = s.thrust, s.rates, cmd.rotor_thrusts
        self.solve[k], self.ok[k], self.d[k], self.fallback[k] = cmd.solve_time, s.ok, cmd.d, s.fallback
        self.src.append(cmd.d_source)
        self.k = k + 1
