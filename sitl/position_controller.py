"""The SITL's own simple position controller (HOLD, TAKEOFF, LAND, MISSION, RTL).

A cascade as in PX4's multicopter position control, reduced to what a ground-station user needs:
position error -> velocity setpoint (P, speed-limited) -> acceleration (P on velocity, tilt
limited) -> thrust vector -> desired attitude -> body rates (P on the attitude error). The output,
collective thrust (N) and body rates (FLU, rad/s), goes to the simulator's rate controller, the
same input an offboard setpoint drives. Internal frames only (ENU, FLU).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from models import quaternion as quat
from models.params import VehicleParams


@dataclass(frozen=True)
class Gains:
    pos_xy: float = 0.95       # 1/s, position error -> velocity
    pos_z: float = 1.0
    vel_xy: float = 1.8        # 1/s, velocity error -> acceleration
    vel_z: float = 4.0
    int_xy: float = 0.4        # 1/s^2, velocity error integral (PX4 MPC_XY_VEL_I_ACC): holds in wind
    int_z: float = 1.5         # PX4 MPC_Z_VEL_I_ACC-like: no sag from thrust or drag errors
    max_int: float = 3.0       # m/s^2, anti-windup bound per axis
    att: float = 6.0           # 1/s, roll/pitch error -> rate
    yaw: float = 2.0
    max_tilt: float = math.radians(35.0)
    max_acc_xy: float = 5.0    # m/s^2
    max_rate_xy: float = 4.0   # rad/s
    max_rate_z: float = 1.5


@dataclass(frozen=True)
class Limits:
    """Speed limits from the parameters (MPC_XY_VEL_MAX etc.)."""
    xy: float
    up: float
    down: float


@dataclass(frozen=True)
class Target:
    """A position setpoint. A NaN component means "velocity only" on that axis, taken from v_ff."""
    p: np.ndarray
    yaw: float
    v_ff: np.ndarray = field(default_factory=lambda: np.zeros(3))


class PositionController:
    def __init__(self, params: VehicleParams, gains: Gains = Gains()):
        self.params = params
        self.g = gains
        self._t_max = params.max_collective_thrust
        self._i = np.zeros(3)      # velocity-error integral, m/s^2 (world)

    def reset(self) -> None:
        """Forget the integral (on the ground, after arming)."""
        self._i = np.zeros(3)

    def velocity_setpoint(self, p: np.ndarray, target: Target, limits: Limits) -> np.ndarray:
        g = self.g
        err = target.p - p
        v = np.where(np.isnan(err), 0.0, err * np.array([g.pos_xy, g.pos_xy, g.pos_z])) + target.v_ff
        n_xy = math.hypot(v[0], v[1])
        if n_xy > limits.xy:
            v[:2] *= limits.xy / n_xy
        v[2] = min(max(v[2], -limits.down), limits.up)
        return v

    def update(self, p, v, q, target: Target, limits: Limits, dt: float = 0.01) -> tuple[float, tuple[float, float, float]]:
        """Collective thrust (N) and body rates (FLU) steering towards target; dt since the last call."""
        g, m = self.g, self.params.mass
        v_sp = self.velocity_setpoint(np.asarray(p, float), target, limits)
        err = v_sp - v
        self._i = np.clip(self._i + err * np.array([g.int_xy, g.int_xy, g.int_z]) * dt, -g.max_int, g.max_int)
        a = err * np.array([g.vel_xy, g.vel_xy, g.vel_z]) + self._i
        n = math.hypot(a[0], a[1])
        if n > g.max_acc_xy:
            a[:2] *= g.max_acc_xy / n
        a[2] = max(a[2] + self.params.gravity, 0.3 * self.params.gravity)
        # tilt limit: keep the horizontal part inside the cone around vertical
        n = math.hypot(a[0], a[1])
        n_max = a[2] * math.tan(g.max_tilt)
        if n > n_max:
            a[:2] *= n_max / n
        z_b = quat.rotate(q, [0.0, 0.0, 1.0])
        thrust = float(np.clip(m * float(a @ z_b), 0.0, 0.9 * self._t_max))
        q_d = attitude_from_thrust_dir(a, target.yaw)
        return thrust, self.attitude_rates(q, q_d)

    def attitude_rates(self, q, q_d, yaw_rate_ff: float = 0.0) -> tuple[float, float, float]:
        """Body rates (FLU) that turn attitude q towards q_d: P on the quaternion error."""
        g = self.g
        q_e = quat.q_mul(quat.q_conj(q), q_d)
        if q_e[0] < 0:
            q_e = -q_e
        wx = min(max(2.0 * g.att * q_e[1], -g.max_rate_xy), g.max_rate_xy)
        wy = min(max(2.0 * g.att * q_e[2], -g.max_rate_xy), g.max_rate_xy)
        wz = min(max(2.0 * g.yaw * q_e[3] + yaw_rate_ff, -g.max_rate_z), g.max_rate_z)
        return float(wx), float(wy), float(wz)

    def level_hold(self, q, v) -> tuple[float, tuple[float, float, float]]:
        """Attitude hold (stale offboard setpoints): body rates that level the vehicle at its
        heading, and the thrust that holds its climb rate at zero (hover thrust over the cosine
        of the tilt, plus a P term on the vertical speed). Nothing horizontal is controlled: the
        vehicle stops turning and coasts level until the failsafe's position hold brakes it."""
        g, m = self.g, self.params.mass
        self.reset()          # the position hold that follows starts without an old integral
        a_z = min(max(self.params.gravity - g.vel_z * float(v[2]), 0.3 * self.params.gravity),
                  2.0 * self.params.gravity)
        cos_tilt = 1.0 - 2.0 * (q[1] * q[1] + q[2] * q[2])
        thrust = m * a_z / max(cos_tilt, 0.5)    # beyond 60 deg of tilt, do not push sideways harder
        if cos_tilt <= 0.0:
            thrust = m * 0.3 * self.params.gravity   # upside down: little thrust while it rights itself
        yaw = yaw_of(q)
        q_d = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
        return float(np.clip(thrust, 0.0, 0.9 * self._t_max)), self.attitude_rates(q, q_d)

    def stopping_point(self, p, v) -> np.ndarray:
        """The hold point after an offboard loss (the altitude kept): ahead along the horizontal
        velocity by speed / pos_xy, where the position loop asks for exactly the current speed, so
        the brake starts at once and the vehicle comes to a stop ahead instead of turning back to
        where the loss happened (nor cruising on to a far point after a fast loss)."""
        p = np.array(p, dtype=float)
        p[:2] += np.array(v[:2], dtype=float) / self.g.pos_xy
        return p

    def idle(self) -> tuple[float, tuple[float, float, float]]:
        """Armed on the ground: spin at idle, no rates (PX4's landed idle)."""
        self.reset()
        return 0.05 * self._t_max, (0.0, 0.0, 0.0)


def attitude_from_thrust_dir(a: np.ndarray, yaw: float) -> np.ndarray:
    """The attitude whose body z is along a and whose heading is yaw (ENU, from east)."""
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    z = (a[0] / n, a[1] / n, a[2] / n)
    c, s = math.cos(yaw), math.sin(yaw)
    y = _cross(z, (c, s, 0.0))
    n = math.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2])
    y = (y[0] / n, y[1] / n, y[2] / n)
    x = _cross(y, z)
    return quat.from_rot_matrix(np.array([[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]))


def _cross(u, v) -> tuple[float, float, float]:
    # plain floats: numpy's cross costs ~50 us a call, this runs every tick
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def yaw_of(q) -> float:
    return float(quat.to_euler(q)[2])
