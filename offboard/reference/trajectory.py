"""Reference trajectories: full state (p, q, v, w) and rotor thrusts on a uniform time grid.

`Reference` is what the MPC tracks. Builders here:
- :func:`lemniscate`: the paper's figure-eight, analytic in theta(t) (``models.lemniscate``),
  theta_dot ramped with a C3 smoothstep from hover to the requested peak speed, held, and ramped
  back to rest.
- :func:`hover`: a constant hover.
Mission items become a reference in ``offboard.reference.mission``; the whole flight (take-off
leg, holds, mission) in ``offboard.reference.plan``.

All go through differential flatness (``offboard.reference.flatness``, via
:func:`reference_from_flat`), so the reference attitude, rates and rotor thrusts are consistent
with the nominal model the MPC predicts with.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from models.dynamics import NX
from models.lemniscate import LemniscateSpec, lemniscate_path, ramped_phase
from models.params import VehicleParams

from .flatness import FlatTrajectory, compose, flat_to_state

log = logging.getLogger(__name__)


class TrajectoryError(ValueError):
    """A reference cannot be built (infeasible for the vehicle, or bad input)."""


@dataclass
class Segment:
    kind: str        # "run" (moving, rest to rest), "hold" (hovering), "pad"
    t0: float
    t1: float
    label: str = ""


@dataclass
class Reference:
    """A reference on a uniform grid: x_ref (n,13) internal frames, u_ref (n,4) rotor thrusts."""
    t: np.ndarray
    x_ref: np.ndarray
    u_ref: np.ndarray
    name: str = "reference"
    acc: np.ndarray | None = None          # (n,3) reference acceleration, for diagnostics
    segments: list[Segment] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, float)
        if self.t.size < 2 or self.x_ref.shape != (self.t.size, NX) or self.u_ref.shape != (self.t.size, 4):
            raise TrajectoryError("Reference needs t (n>=2), x_ref (n,13), u_ref (n,4)")
        self.dt = float(self.t[1] - self.t[0])
        if not np.allclose(np.diff(self.t), self.dt, rtol=1e-6, atol=1e-9):
            raise TrajectoryError("Reference time grid must be uniform")
        if not (np.all(np.isfinite(self.x_ref)) and np.all(np.isfinite(self.u_ref))):
            raise TrajectoryError(f"Reference {self.name!r} has non-finite values")

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def speed(self) -> np.ndarray:
        return np.linalg.norm(self.x_ref[:, 7:10], axis=1)

    def _interp(self, times: np.ndarray, arr: np.ndarray) -> np.ndarray:
        # Uniform grid: index arithmetic instead of a search; held constant outside [t0, t_end]
        # (the reference starts and ends at rest, so holding is consistent).
        f = np.clip((np.asarray(times, float) - self.t[0]) / self.dt, 0.0, self.t.size - 1.0)
        i = np.minimum(f.astype(int), self.t.size - 2)
        w = (f - i)[:, None]
        return arr[i] * (1.0 - w) + arr[i + 1] * w

    def states_at(self, times) -> np.ndarray:
        x = self._interp(np.atleast_1d(times), self.x_ref)
        x[:, 3:7] /= np.linalg.norm(x[:, 3:7], axis=1, keepdims=True)
        return x

    def inputs_at(self, times) -> np.ndarray:
        return self._interp(np.atleast_1d(times), self.u_ref)

    def sample(self, t0: float, N: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Reference at the N+1 nodes t0 + k dt: (x_ref (N+1,13), u_ref (N,4))."""
        times = t0 + dt * np.arange(N + 1)
        return self.states_at(times), self.inputs_at(times[:-1])


def reference_from_flat(params: VehicleParams, flat: FlatTrajectory, name: str,
                        segments: list[Segment] | None = None, strict: bool = False) -> Reference:
    st = flat_to_state(params, flat)
    u = check_feasible(params, st.u, name, strict)
    return Reference(t=flat.t, x_ref=st.x, u_ref=u, name=name, acc=flat.p_derivs[2],
                     segments=list(segments or []))


FEASIBILITY_TOLERANCE = 1e-3    # share of max_thrust a rotor-thrust violation may have before it is reported


def check_feasible(params: VehicleParams, u: np.ndarray, name: str, strict: bool) -> np.ndarray:
    """Rotor thrusts outside the vehicle's range: an error if strict, else a warning and clipped.

    Clipping keeps u_ref a valid target for the MPC's input cost; the state reference is kept,
    and the MPC tracks it as well as the saturated rotors allow. The warning says so.
    """
    hi, lo = float(u.max()), float(u.min())
    if hi <= params.max_thrust and lo >= 0.0:
        return u
    # a violation below the printed resolution (e.g. -1e-4 N at a hover-to-dive corner) is clipped
    # without a word: "needs [-0.00, 3.97] N" would only puzzle the reader
    tol = FEASIBILITY_TOLERANCE * params.max_thrust
    if hi > params.max_thrust + tol or lo < -tol:
        msg = (f"reference {name!r} needs rotor thrusts in [{lo:.2f}, {hi:.2f}] N but {params.name} has "
               f"[0, {params.max_thrust:.2f}] N: lower the speed or the acceleration")
        if strict:
            raise TrajectoryError(msg)
        log.warning("%s; u_ref clipped to the range", msg)
    return np.clip(u, 0.0, params.max_thrust)


# The paper's lemniscate (the curve and its phase: models.lemniscate) -------------------------
def lemniscate(params: VehicleParams, max_speed: float = 11.24, radius: float = 5.0, altitude: float = 2.5,
               accel: float = 2.5, laps_at_peak: float = 1.0, pad: float = 1.0, dt: float = 0.01) -> Reference:
    """The paper's lemniscate reference, from hover to ``max_speed`` at the crossing and back to rest."""
    if max_speed <= 0 or radius <= 0 or accel <= 0 or laps_at_peak < 0.5:
        raise TrajectoryError("lemniscate needs max_speed, radius, accel > 0 and laps_at_peak >= 0.5 "
                              "(the peak speed is reached only at the crossing)")
    spec = LemniscateSpec(max_speed, radius, altitude, accel, laps_at_peak, pad)
    t = np.arange(0.0, spec.duration + 0.5 * dt, dt)
    th = ramped_phase(t - pad, spec.omega, spec.t_ramp, spec.t_hold)
    path = lemniscate_path(th[0], radius, altitude)
    p = compose(path, th)
    yaw = np.zeros((3, t.size))
    yaw[0] = spec.yaw
    segs = [Segment("pad", 0.0, pad), Segment("run", pad, spec.duration - pad, "lemniscate"),
            Segment("pad", spec.duration - pad, spec.duration)]
    return reference_from_flat(params, FlatTrajectory(t, p, yaw), f"lemniscate {max_speed:g} m/s", segs)


def hover(params: VehicleParams, position=(0.0, 0.0, 2.5), duration: float = 5.0, yaw: float = 0.0,
          dt: float = 0.01) -> Reference:
    """A constant hover reference (for tests and as a holding pattern)."""
    t = np.arange(0.0, duration + 0.5 * dt, dt)
    p = np.zeros((5, t.size, 3))
    p[0] = np.asarray(position, float)
    yawd = np.zeros((3, t.size))
    yawd[0] = yaw
    return reference_from_flat(params, FlatTrajectory(t, p, yawd), "hover", [Segment("hold", 0.0, duration)])
