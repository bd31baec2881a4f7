"""Rotor (motor + propeller) dynamics of the truth simulator.

RotorS-style: the commanded thrust is turned into a rotor-speed command (clamped to the motor's
range), the rotor speed follows it through an asymmetric first-order lag (faster spinning up than
down), and the thrust is k_f * w^2 of the lagged speed. A vehicle without a rotor-speed model
(``motor_constant`` None, e.g. the torrente set) lags the thrust itself; time constants of 0 mean
an instantaneous response.

Plain Python floats: this runs every physics step, and for four values list arithmetic is several
times cheaper than numpy's per-call overhead.
"""
from __future__ import annotations

import math

from models.params import VehicleParams


def _alpha(time_constant: float, dt: float) -> float:
    """Exact discretisation of x' = (u - x)/tau over dt with u held: x <- a x + (1 - a) u."""
    if time_constant <= 0.0:
        return 0.0
    return math.exp(-dt / time_constant)


class MotorModel:
    """Four rotors with asymmetric first-order lag, stepped at a fixed dt."""

    def __init__(self, params: VehicleParams, dt: float):
        if dt <= 0.0:
            raise ValueError(f"motor step dt must be positive, got {dt}")
        self.params = params
        self.dt = dt
        self.has_speed = params.motor_constant is not None
        self.k_f = params.motor_constant if self.has_speed else 1.0
        if self.has_speed:
            # The lagged quantity is the rotor speed, rad/s.
            self.lo = params.min_rotor_speed
            self.hi = float(params.max_rotor_speed)
        else:
            # The lagged quantity is the thrust, N.
            self.lo, self.hi = 0.0, params.max_thrust
        self.alpha_up = _alpha(params.time_constant_up, dt)
        self.alpha_down = _alpha(params.time_constant_down, dt)
        self.state = [0.0] * 4      # rotor speeds (rad/s) or thrusts (N), see has_speed
        self.command = [0.0] * 4    # same quantity, clamped

    def reset(self, thrusts=(0.0, 0.0, 0.0, 0.0)) -> None:
        """Set rotors (and their command) to steady state at the given thrusts."""
        self.set_thrust_command(thrusts)
        self.state = list(self.command)

    def set_thrust_command(self, thrusts) -> None:
        """Thrust command per rotor, N; clamped to what the motor can do."""
        lo, hi = self.lo, self.hi
        if self.has_speed:
            k = self.k_f
            cmd = [math.sqrt(t / k) if t > 0.0 else 0.0 for t in thrusts]
        else:
            cmd = [float(t) for t in thrusts]
        if len(cmd) != 4 or any(c != c for c in cmd):  # c != c: NaN
            raise ValueError(f"need 4 finite rotor thrusts, got {list(thrusts)!r}")
        self.command = [lo if c < lo else hi if c > hi else c for c in cmd]

    def step(self) -> None:
        a_up, a_down = self.alpha_up, self.alpha_down
        s, c = self.state, self.command
        s0, s1, s2, s3 = s
        c0, c1, c2, c3 = c
        # unrolled over the four rotors (in place: ``state`` stays the same list)
        a = a_up if c0 > s0 else a_down
        s[0] = a * s0 + (1.0 - a) * c0
        a = a_up if c1 > s1 else a_down
        s[1] = a * s1 + (1.0 - a) * c1
        a = a_up if c2 > s2 else a_down
        s[2] = a * s2 + (1.0 - a) * c2
        a = a_up if c3 > s3 else a_down
        s[3] = a * s3 + (1.0 - a) * c3

    def thrusts(self) -> list[float]:
        if self.has_speed:
            k = self.k_f
            w0, w1, w2, w3 = self.state
            return [k * w0 * w0, k * w1 * w1, k * w2 * w2, k * w3 * w3]
        return list(self.state)

    def rotor_speeds(self) -> list[float]:
        """Rotor speeds in rad/s; NaN for a vehicle without a rotor-speed model."""
        if self.has_speed:
            return list(self.state)
        return [math.nan] * 4
