"""The nominal quadrotor model of the paper, eq. (1)-(3): one definition, numeric and symbolic.

State x = [p (3), q (4, w x y z), v (3, world), w (3, body)]: 13 values, world z up, body FLU.
Input u = the four rotor thrusts T_0..T_3 in N (rotor order and geometry from the parameter set).
Correction d = a body-frame acceleration (m/s^2) added to v_dot as R(q) d: the B_d d term of
eq. (3), where the GP residual of the paper lives. The same Python lines build the CasADi
expression used by the MPC and evaluate numpy arrays for the checks, so the two cannot drift.
"""
from __future__ import annotations

import casadi as ca
import numpy as np

from . import quaternion as quat
from .params import VehicleParams

NX, NU, ND = 13, 4, 3
P, Q, V, W = slice(0, 3), slice(3, 7), slice(7, 10), slice(10, 13)


def _cat(items, like):
    if quat._is_sym(*like):
        return ca.vertcat(*items)
    return np.concatenate([np.atleast_1d(np.asarray(i, dtype=float)) for i in items])


class NominalModel:
    """Paper eq. (2): rigid body driven by rotor thrusts, gravity along -z, no drag."""

    def __init__(self, params: VehicleParams):
        self.params = params
        A = params.allocation
        self._A = A
        self._Adm = ca.DM(A)
        self._J = np.asarray(params.inertia, dtype=float)
        self._u_hover = np.full(4, params.hover_thrust)

    @property
    def u_hover(self) -> np.ndarray:
        return self._u_hover.copy()

    @property
    def u_min(self) -> np.ndarray:
        return np.zeros(4)

    @property
    def u_max(self) -> np.ndarray:
        return np.full(4, self.params.max_thrust)

    def wrench(self, u):
        """Collective thrust and body torques [T, tau_x, tau_y, tau_z] from the rotor thrusts, eq. (1)."""
        if quat._is_sym(u):
            return ca.mtimes(self._Adm, u)
        return self._A @ np.asarray(u, dtype=float)

    def f(self, x, u, d=None):
        """Continuous dynamics x_dot = f(x, u) + B_d d (eq. 2)."""
        p, q, v, w = x[0:3], x[3:7], x[7:10], x[10:13]
        m, g = self.params.mass, self.params.gravity
        Jx, Jy, Jz = self._J
        wr = self.wrench(u)
        thrust_b = _cat([0.0, 0.0, wr[0] / m], (x, u))
        acc_b = thrust_b if d is None else thrust_b + d
        v_dot = quat.rotate(q, acc_b) - _cat([0.0, 0.0, g], (x, u))
        wx, wy, wz = w[0], w[1], w[2]
        w_dot = _cat([
            (wr[1] - (Jz - Jy) * wy * wz) / Jx,
            (wr[2] - (Jx - Jz) * wz * wx) / Jy,
            (wr[3] - (Jy - Jx) * wx * wy) / Jz,
        ], (x, u))
        return _cat([v, quat.q_dot(q, w), v_dot, w_dot], (x, u))

    def rk4(self, x, u, dt, d=None):
        """One explicit RK4 step of length dt, eq. (3); d is held over the step."""
        k1 = self.f(x, u, d)
        k2 = self.f(x + 0.5 * dt * k1, u, d)
        k3 = self.f(x + 0.5 * dt * k2, u, d)
        k4 = self.f(x + dt * k3, u, d)
        return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    # CasADi functions ------------------------------------------------------------------------
    def casadi_f(self) -> ca.Function:
        x, u, d = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("d", ND)
        return ca.Function("f", [x, u, d], [self.f(x, u, d)], ["x", "u", "d"], ["xdot"])

    def casadi_rk4(self, dt: float, steps: int = 1) -> ca.Function:
        x, u, d = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("d", ND)
        xn = x
        for _ in range(steps):
            xn = self.rk4(xn, u, dt / steps, d)
        return ca.Function("F", [x, u, d], [xn], ["x", "u", "d"], ["x_next"])


def hover_state(position=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    x = np.zeros(NX)
    x[P] = position
    x[Q] = quat.from_euler(0.0, 0.0, yaw)
    return x
