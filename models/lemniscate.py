"""The paper's lemniscate, as pure maths: the curve, its phase profile and the smoothstep ramp.

x = r cos th - r, y = r sin th cos th, z = altitude, with theta_dot ramped from rest to a peak
and back by a degree-7 smoothstep (C3: continuous up to the jerk of theta_dot, so up to the snap
of the position). The reference builder (``offboard.reference.trajectory.lemniscate``) and the
mission author (``tools.missions.lemniscate_mission``) both take the curve from here; the
smoothstep is also the speed profile of the straight rest-to-rest legs
(``offboard.reference.plan.transit``).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


def smoothstep7(x: np.ndarray) -> np.ndarray:
    """The degree-7 smoothstep S(x) = 35x^4 - 84x^5 + 70x^6 - 20x^7 (S(0) = 0, S(1) = 1, S', S'',
    S''' zero at both ends) on x clipped to [0, 1]: (6, n) rows [integral_0^x S, S, S', S'', S''', S''''].

    Written in factored form so that the rest-to-rest ends are exact: S' = 140 x^3 (1 - x)^3 is
    exactly zero at x = 0 and 1, where a monomial (Horner) evaluation leaves rounding residue.
    """
    x = np.clip(x, 0.0, 1.0)
    return np.stack([
        7 * x**5 - 14 * x**6 + 10 * x**7 - 2.5 * x**8,
        x**4 * (35 - 84 * x + 70 * x**2 - 20 * x**3),
        140 * x**3 * (1 - x) ** 3,
        420 * x**2 * (1 - x) ** 2 * (1 - 2 * x),
        840 * x * (1 - x) * (5 * x**2 - 5 * x + 1),
        840 * (1 - 12 * x + 30 * x**2 - 20 * x**3),
    ])


def ramped_phase(t: np.ndarray, omega: float, t_ramp: float, t_hold: float) -> np.ndarray:
    """theta and its derivatives 1..4 for theta_dot ramped 0 -> omega -> 0 (C3 ramps).

    Ramp up over [0, t_ramp], hold until t_ramp + t_hold, ramp down over the next t_ramp.
    Returns (5, n).
    """
    out = np.zeros((5, t.size))
    up = smoothstep7(t / t_ramp)
    t2 = t - (t_ramp + t_hold)
    down = smoothstep7(t2 / t_ramp)
    hold_theta = omega * (np.clip(t - t_ramp, 0.0, t_hold))
    # theta = ramp-up area + hold + ramp-down area (mirror of the ramp-up: omega (x - int S))
    x2 = np.clip(t2 / t_ramp, 0.0, 1.0)
    out[0] = omega * t_ramp * up[0] + hold_theta + omega * t_ramp * (x2 - down[0])
    out[1] = omega * (up[1] - down[1])
    for k in (2, 3, 4):
        out[k] = omega / t_ramp ** (k - 1) * (up[k] - down[k])
    return out


@dataclass(frozen=True)
class LemniscateSpec:
    max_speed: float = 11.24        # peak speed at the crossing, m/s
    radius: float = 5.0             # r, m
    altitude: float = 2.5           # z, m
    accel: float = 2.5              # tangential acceleration scale of the ramps, m/s^2
    laps_at_peak: float = 1.0       # laps flown at the peak theta_dot (>= 0.5 to cross the peak)
    pad: float = 1.0                # hover before and after, s
    yaw: float = 0.0                # held yaw, rad

    @property
    def omega(self) -> float:
        # |v| = r theta_dot sqrt(sin^2 theta + cos^2 2theta), largest (sqrt 2) at the crossing
        return self.max_speed / (math.sqrt(2.0) * self.radius)

    @property
    def t_ramp(self) -> float:
        return self.max_speed / self.accel

    @property
    def t_hold(self) -> float:
        return self.laps_at_peak * 2 * math.pi / self.omega

    @property
    def duration(self) -> float:
        return 2 * self.pad + 2 * self.t_ramp + self.t_hold

    def theta_end(self) -> float:
        return self.omega * (self.t_ramp + self.t_hold)


def lemniscate_path(theta: np.ndarray, radius: float, altitude: float) -> np.ndarray:
    """x = r cos th - r, y = r sin th cos th, z = altitude, and d^k/dth^k for k=0..4: (5, n, 3)."""
    r = radius
    out = np.zeros((5, theta.size, 3))
    for k in range(5):
        out[k, :, 0] = r * np.cos(theta + k * math.pi / 2)
        out[k, :, 1] = 0.5 * r * 2**k * np.sin(2 * theta + k * math.pi / 2)
    out[0, :, 0] -= r
    out[0, :, 2] = altitude
    return out


def lemniscate_points(spec: LemniscateSpec, theta: np.ndarray) -> np.ndarray:
    return lemniscate_path(theta, spec.radius, spec.altitude)[0]
