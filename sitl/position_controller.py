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

from .link import as_floats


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
        """Collective thrust (N) and body rates (FLU) steering towards target; dt since the last call.
        Every tick in HOLD, TAKEOFF, LAND, MISSION, RTL: on Python floats, the same operations in
        the same order as ``update_reference`` (numpy on 3-vectors cost most of its 56 us); the sums
        numpy hands to BLAS (R(q) e_z, a . z_b, the quaternion's norm) stay numpy's, or are taken
        where they are exact. tests/test_sitl_tick.py checks the two are equal bit for bit."""
        g = self.g
        px, py, pz = as_floats(p)
        vx, vy, vz = as_floats(v)
        # velocity_setpoint: P on the position error (a NaN axis: velocity only), then the limits
        tx, ty, tz = as_floats(target.p)
        fx, fy, fz = as_floats(target.v_ff)
        ex, ey, ez = tx - px, ty - py, tz - pz
        sx = (0.0 if ex != ex else ex * g.pos_xy) + fx
        sy = (0.0 if ey != ey else ey * g.pos_xy) + fy
        sz = (0.0 if ez != ez else ez * g.pos_z) + fz
        n_xy = math.hypot(sx, sy)
        if n_xy > limits.xy:
            k = limits.xy / n_xy
            sx, sy = sx * k, sy * k
        sz = min(max(sz, -limits.down), limits.up)
        ex, ey, ez = sx - vx, sy - vy, sz - vz
        ix, iy, iz = as_floats(self._i)
        ix = min(max(ix + ex * g.int_xy * dt, -g.max_int), g.max_int)    # np.clip's order and NaN
        iy = min(max(iy + ey * g.int_xy * dt, -g.max_int), g.max_int)
        iz = min(max(iz + ez * g.int_z * dt, -g.max_int), g.max_int)
        self._i = np.array((ix, iy, iz))
        ax, ay, az = ex * g.vel_xy + ix, ey * g.vel_xy + iy, ez * g.vel_z + iz
        n = math.hypot(ax, ay)
        if n > g.max_acc_xy:
            k = g.max_acc_xy / n
            ax, ay = ax * k, ay * k
        az = max(az + self.params.gravity, 0.3 * self.params.gravity)
        n = math.hypot(ax, ay)
        n_max = az * math.tan(g.max_tilt)
        if n > n_max:
            k = n_max / n
            ax, ay = ax * k, ay * k
        a = np.array((ax, ay, az))
        thrust = min(max(self.params.mass * float(a @ _body_z(q)), 0.0), 0.9 * self._t_max)   # np.clip
        q_d = attitude_from_thrust_dir((ax, ay, az), target.yaw)
        return float(thrust), self.attitude_rates(q, q_d)

    def attitude_rates(self, q, q_d, yaw_rate_ff: float = 0.0) -> tuple[float, float, float]:
        """Body rates (FLU) that turn attitude q towards q_d: P on the quaternion error. On floats:
        quat.q_mul(quat.q_conj(q), q_d) written out, as ``attitude_rates_reference``."""
        g = self.g
        pw, px, py, pz = as_floats(q)
        px, py, pz = -px, -py, -pz
        qw, qx, qy, qz = as_floats(q_d)
        ew = pw * qw - px * qx - py * qy - pz * qz
        ex = pw * qx + px * qw + py * qz - pz * qy
        ey = pw * qy - px * qz + py * qw + pz * qx
        ez = pw * qz + px * qy - py * qx + pz * qw
        if ew < 0:
            ex, ey, ez = -ex, -ey, -ez
        wx = min(max(2.0 * g.att * ex, -g.max_rate_xy), g.max_rate_xy)
        wy = min(max(2.0 * g.att * ey, -g.max_rate_xy), g.max_rate_xy)
        wz = min(max(2.0 * g.yaw * ez + yaw_rate_ff, -g.max_rate_z), g.max_rate_z)
        return float(wx), float(wy), float(wz)

    def update_reference(self, p, v, q, target: Target, limits: Limits,
                         dt: float = 0.01) -> tuple[float, tuple[float, float, float]]:
        """The numpy form of ``update`` (the definition)."""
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
        q_d = attitude_from_thrust_dir_reference(a, target.yaw)
        return thrust, self.attitude_rates_reference(q, q_d)

    def attitude_rates_reference(self, q, q_d, yaw_rate_ff: float = 0.0) -> tuple[float, float, float]:
        """The numpy form of ``attitude_rates`` (the definition)."""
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


def attitude_from_thrust_dir(a, yaw: float) -> np.ndarray:
    """The attitude whose body z is along a and whose heading is yaw (ENU, from east). The rotation
    matrix to a quaternion on floats (quat.from_rot_matrix written out; its norm stays numpy's);
    a degenerate direction (a zero division or root) takes ``attitude_from_thrust_dir_reference``."""
    try:
        return _quat_of_columns(*_frame_of_thrust_dir(a, yaw))
    except (ZeroDivisionError, ValueError):
        return attitude_from_thrust_dir_reference(np.asarray(a, dtype=float), yaw)


def _frame_of_thrust_dir(a, yaw: float):
    """The body axes x, y, z (world columns) with z along a and x at heading yaw. On Python floats a
    zero direction raises ZeroDivisionError; on numpy's it gives NaN, as the numpy form always did."""
    n = math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])
    z = (a[0] / n, a[1] / n, a[2] / n)
    c, s = math.cos(yaw), math.sin(yaw)
    y = _cross(z, (c, s, 0.0))
    n = math.sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2])
    y = (y[0] / n, y[1] / n, y[2] / n)
    return _cross(y, z), y, z


def _quat_of_columns(x, y, z) -> np.ndarray:
    """quat.from_rot_matrix of the matrix with columns x, y, z, on floats (its branches, order)."""
    r00, r01, r02 = x[0], y[0], z[0]
    r10, r11, r12 = x[1], y[1], z[1]
    r20, r21, r22 = x[2], y[2], z[2]
    tr = r00 + r11 + r22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q = [0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s]
    elif r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        q = [(r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s]
    elif r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        q = [(r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s]
    else:
        s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
        q = [(r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def _body_z(q) -> np.ndarray:
    """quat.rotate(q, [0, 0, 1]): R(q)'s third column where the product is exactly it (a finite
    quaternion and no zero in the column: the other terms are signed zeros, which cannot change a
    nonzero sum whatever BLAS's order), else numpy's product itself."""
    w, x, y, z = as_floats(q)
    col = (2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y))
    if abs(w) < 1e100 and abs(x) < 1e100 and abs(y) < 1e100 and abs(z) < 1e100 and 0 not in col:   # NaN: False
        return np.array(col)
    return quat.rotate(q, [0.0, 0.0, 1.0])


def attitude_from_thrust_dir_reference(a: np.ndarray, yaw: float) -> np.ndarray:
    """The numpy form of ``attitude_from_thrust_dir`` (the definition)."""
    x, y, z = _frame_of_thrust_dir(a, yaw)
    return quat.from_rot_matrix(np.array([[x[0], y[0], z[0]], [x[1], y[1], z[1]], [x[2], y[2], z[2]]]))


def _cross(u, v) -> tuple[float, float, float]:
    # plain floats: numpy's cross costs ~50 us a call, this runs every tick
    return (u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0])


def yaw_of(q) -> float:
    return float(quat.to_euler(q)[2])
