"""Quaternion utilities: (w, x, y, z), Hamilton product, body-to-world.

Every function works on numpy arrays and on CasADi SX/MX column vectors alike, so the numeric
checks and the symbolic MPC use the same lines.
"""
from __future__ import annotations

import numpy as np

# casadi is imported only when a symbolic argument arrives: the SITL process uses these functions
# on numpy arrays and should not pay casadi's import.


def _is_sym(*xs) -> bool:
    return any(type(x).__module__.startswith("casadi") for x in xs)


def _ca():
    import casadi

    return casadi


def _stack(items, like):
    if _is_sym(*like):
        return _ca().vertcat(*items)
    return np.array(items, dtype=float)


def q_mul(p, q):
    """Hamilton product p * q."""
    pw, px, py, pz = p[0], p[1], p[2], p[3]
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    return _stack([
        pw * qw - px * qx - py * qy - pz * qz,
        pw * qx + px * qw + py * qz - pz * qy,
        pw * qy - px * qz + py * qw + pz * qx,
        pw * qz + px * qy - py * qx + pz * qw,
    ], (p, q))


def q_conj(q):
    return _stack([q[0], -q[1], -q[2], -q[3]], (q,))


def rot_matrix(q):
    """Rotation matrix R(q) mapping body vectors to world vectors (q need not be exactly unit)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    rows = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]
    if _is_sym(q):
        ca = _ca()
        return ca.vertcat(*[ca.horzcat(*r) for r in rows])
    return np.array(rows, dtype=float)


def rotate(q, v):
    """q (.) v = q v q^-1: body vector v expressed in the world frame."""
    R = rot_matrix(q)
    if _is_sym(q, v):
        return _ca().mtimes(R, v)
    return R @ np.asarray(v, dtype=float)


def rotate_inv(q, v):
    """World vector v expressed in the body frame."""
    R = rot_matrix(q)
    if _is_sym(q, v):
        return _ca().mtimes(R.T, v)
    return R.T @ np.asarray(v, dtype=float)


def q_dot(q, w_body):
    """Quaternion derivative 0.5 * q * (0, w)."""
    return 0.5 * q_mul(q, _stack([0.0, w_body[0], w_body[1], w_body[2]], (q, w_body)))


def normalize(q):
    if _is_sym(q):
        return q / _ca().norm_2(q)
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q)


def from_axis_angle(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """ZYX (yaw, then pitch, then roll) Euler angles to a quaternion."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array([
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    ])


def to_euler(q) -> np.ndarray:
    """Quaternion to ZYX Euler angles (roll, pitch, yaw), rad."""
    w, x, y, z = np.asarray(q, dtype=float)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.array([roll, pitch, yaw])


def from_rot_matrix(R) -> np.ndarray:
    """Rotation matrix to a unit quaternion with w >= 0."""
    R = np.asarray(R, dtype=float)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.array(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q
