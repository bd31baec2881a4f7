"""Differential flatness of the quadrotor: flat outputs (p and its derivatives, yaw) -> (x, u).

The attitude comes from the direction of acceleration + gravity and the yaw, the body rates from
the jerk, the angular acceleration from the snap, and the rotor thrusts from the collective thrust
and the torques J w_dot + w x J w through the inverse allocation of the parameter set.
The time derivatives of R and w are taken with CasADi's forward AD (jtimes) along the flat
trajectory, so they are exact for the given derivatives and there is no hand-derived formula to
get wrong.
"""
from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from models import quaternion as quat
from models.dynamics import NX
from models.params import VehicleParams


@dataclass
class FlatTrajectory:
    """Flat outputs on a time grid: p_derivs[k] is the k-th time derivative of position (k=0..4),
    yaw_derivs[k] the k-th derivative of yaw (k=0..2)."""
    t: np.ndarray                 # (n,)
    p_derivs: np.ndarray          # (5, n, 3)
    yaw_derivs: np.ndarray        # (3, n)


@dataclass
class FlatState:
    x: np.ndarray                 # (n, 13)
    u: np.ndarray                 # (n, 4) rotor thrusts, N
    thrust: np.ndarray            # (n,) collective thrust, N
    w_dot: np.ndarray             # (n, 3) body angular acceleration


@lru_cache(maxsize=8)
def _flat_map(gravity: float) -> ca.Function:
    """(a, j, s, yaw, yaw_d, yaw_dd) -> (R as 9, w, w_dot, c) for one sample, mass-normalised."""
    a, j, s = ca.SX.sym("a", 3), ca.SX.sym("j", 3), ca.SX.sym("s", 3)
    psi, psi_d, psi_dd = ca.SX.sym("psi"), ca.SX.sym("psi_d"), ca.SX.sym("psi_dd")
    t = a + ca.vertcat(0, 0, gravity)
    z_b = t / ca.norm_2(t)
    # Heading from y_c (the yawed world y axis): x_b = y_c x z_b. On the paper's lemniscate this
    # needs a third of the yaw rate of the x_c convention (yaw torque is the Hummingbird's
    # scarcest authority: 0.016 m moment constant).
    y_c = ca.vertcat(-ca.sin(psi), ca.cos(psi), 0)
    x_b = ca.cross(y_c, z_b)
    x_b = x_b / ca.norm_2(x_b)
    y_b = ca.cross(z_b, x_b)
    R = ca.horzcat(x_b, y_b, z_b)
    Rv = ca.reshape(R, 9, 1)
    Rdot = ca.reshape(ca.jtimes(Rv, ca.vertcat(a, psi), ca.vertcat(j, psi_d)), 3, 3)
    W = ca.mtimes(R.T, Rdot)               # skew(w)
    w = ca.vertcat(W[2, 1], W[0, 2], W[1, 0])
    w_dot = ca.jtimes(w, ca.vertcat(a, j, psi, psi_d), ca.vertcat(j, s, psi_d, psi_dd))
    c = ca.norm_2(t)
    return ca.Function("flat", [a, j, s, psi, psi_d, psi_dd], [Rv, w, w_dot, c])


def flat_to_state(params: VehicleParams, flat: FlatTrajectory) -> FlatState:
    """Full reference state and rotor thrusts along a flat trajectory (vectorised over samples)."""
    n = flat.t.size
    F = _flat_map(float(params.gravity)).map(n)
    pd, yd = flat.p_derivs, flat.yaw_derivs
    Rv, w, w_dot, c = (np.asarray(o) for o in F(pd[2].T, pd[3].T, pd[4].T, yd[0][None], yd[1][None], yd[2][None]))
    R = Rv.T.reshape(n, 3, 3, order="F")
    x = np.zeros((n, NX))
    x[:, 0:3] = pd[0]
    x[:, 7:10] = pd[1]
    x[:, 10:13] = w.T
    x[:, 3:7] = _quats_continuous(R)
    J = np.asarray(params.inertia, float)
    wT, wdT = w.T, w_dot.T
    torque = J * wdT + np.cross(wT, J * wT)
    thrust = params.mass * c.ravel()
    wrench = np.column_stack([thrust, torque])
    u = np.linalg.solve(params.allocation, wrench.T).T
    return FlatState(x=x, u=u, thrust=thrust, w_dot=wdT)


def _quats_continuous(R: np.ndarray) -> np.ndarray:
    """Quaternions of the rotation matrices with the sign chosen continuously along the samples."""
    q = np.array([quat.from_rot_matrix(Ri) for Ri in R])
    for i in range(1, len(q)):
        if np.dot(q[i], q[i - 1]) < 0:
            q[i] = -q[i]
    return q


def compose(path_derivs: np.ndarray, s_derivs: np.ndarray) -> np.ndarray:
    """Time derivatives 0..4 of P(s(t)) from the path derivatives P^(k)(s) and s^(k)(t) (Faa di Bruno).

    path_derivs (5, n, 3), s_derivs (5, n) -> (5, n, 3).
    """
    P0, P1, P2, P3, P4 = path_derivs
    s1, s2, s3, s4 = (s_derivs[k][:, None] for k in range(1, 5))
    return np.stack([
        P0,
        P1 * s1,
        P2 * s1**2 + P1 * s2,
        P3 * s1**3 + 3 * P2 * s1 * s2 + P1 * s3,
        P4 * s1**4 + 6 * P3 * s1**2 * s2 + P2 * (3 * s2**2 + 4 * s1 * s3) + P1 * s4,
    ])
