"""State measurements of the vehicle (motion-capture/odometry style) with Gaussian noise.

Defaults are the paper's standard deviations: 7 mm, 0.4 deg, 7 mm/s, 0.4 deg/s. Position,
velocity (world) and body rates get additive zero-mean noise; the attitude is rotated by a small
random body-frame rotation whose rotation vector has that sigma per axis (adding noise to
quaternion components would not be a rotation). Seeded numpy Generator: same seed, same noise.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models import quaternion as quat


@dataclass(frozen=True)
class NoiseConfig:
    """Standard deviations of the measurement noise, SI units (m, rad, m/s, rad/s)."""
    position: float = 0.007
    attitude: float = math.radians(0.4)
    velocity: float = 0.007
    rate: float = math.radians(0.4)

    def __post_init__(self) -> None:
        for name in ("position", "attitude", "velocity", "rate"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"NoiseConfig.{name} must be a finite sigma >= 0, got {v!r}")

    @classmethod
    def paper(cls) -> "NoiseConfig":
        return cls()

    @classmethod
    def off(cls) -> "NoiseConfig":
        return cls(0.0, 0.0, 0.0, 0.0)

    @classmethod
    def preset(cls, name: str) -> "NoiseConfig":
        presets = {"paper": cls.paper, "off": cls.off}
        if name not in presets:
            raise ValueError(f"unknown noise preset {name!r}: use one of {', '.join(presets)}")
        return presets[name]()

    @property
    def enabled(self) -> bool:
        return any((self.position, self.attitude, self.velocity, self.rate))


@dataclass(frozen=True)
class Measurement:
    """One noisy state measurement, internal frames (ENU world, FLU body)."""
    t: float
    p: np.ndarray       # (3,) m, world
    q: np.ndarray       # (4,) w x y z, body to world, unit
    v: np.ndarray       # (3,) m/s, world
    w: np.ndarray       # (3,) rad/s, body
    sigma: NoiseConfig  # the configured standard deviations (for the ODOMETRY covariance)

    @property
    def x(self) -> np.ndarray:
        """The measurement as a 13-state [p, q, v, w]."""
        return np.concatenate([self.p, self.q, self.v, self.w])


def small_rotation(rotvec: np.ndarray) -> np.ndarray:
    """Quaternion of the rotation vector rotvec (axis * angle, rad)."""
    angle = float(np.linalg.norm(rotvec))
    if angle < 1e-12:
        return np.array([1.0, 0.0, 0.0, 0.0])
    return quat.from_axis_angle(rotvec, angle)


class StateSensor:
    """Turns true states into noisy measurements."""

    def __init__(self, noise: NoiseConfig | None = None, seed: int = 0):
        self.noise = NoiseConfig() if noise is None else noise
        self.rng = np.random.default_rng(seed)

    def measure(self, t: float, x13) -> Measurement:
        """Scalar Python floats, the same operations in the same order as the numpy form
        (``measure_reference``): numpy's per-call overhead on 3- and 4-vectors was most of the
        measurement's cost. tests/test_sensors.py checks the two are equal, bit for bit."""
        px, py, pz, qw, qx, qy, qz, vx, vy, vz, wx, wy, wz = map(float, x13)
        n = self.noise
        if n.enabled:
            e = self.rng.standard_normal(12).tolist()
            sp, sa, sv, sr = n.position, n.attitude, n.velocity, n.rate
            px, py, pz = px + sp * e[0], py + sp * e[1], pz + sp * e[2]
            # q * small_rotation(sa e[3:6]), then normalised (models.quaternion.q_mul, from_axis_angle)
            ax, ay, az = sa * e[3], sa * e[4], sa * e[5]
            angle = math.sqrt(ax * ax + ay * ay + az * az)
            if angle < 1e-12:
                rw, rx, ry, rz = 1.0, 0.0, 0.0, 0.0
            else:
                c, s_ = math.cos(angle / 2), math.sin(angle / 2)
                rw, rx, ry, rz = c, s_ * (ax / angle), s_ * (ay / angle), s_ * (az / angle)
            qw, qx, qy, qz = (qw * rw - qx * rx - qy * ry - qz * rz, qw * rx + qx * rw + qy * rz - qz * ry,
                              qw * ry - qx * rz + qy * rw + qz * rx, qw * rz + qx * ry - qy * rx + qz * rw)
            norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
            qw, qx, qy, qz = qw / norm, qx / norm, qy / norm, qz / norm
            vx, vy, vz = vx + sv * e[6], vy + sv * e[7], vz + sv * e[8]
            wx, wy, wz = wx + sr * e[9], wy + sr * e[10], wz + sr * e[11]
        if qw < 0:
            qw, qx, qy, qz = -qw, -qx, -qy, -qz
        return Measurement(t=float(t), p=np.array((px, py, pz)), q=np.array((qw, qx, qy, qz)),
                           v=np.array((vx, vy, vz)), w=np.array((wx, wy, wz)), sigma=n)

    def measure_reference(self, t: float, x13) -> Measurement:
        """The numpy form of ``measure`` (the definition the scalar lines expand)."""
        x = np.asarray(x13, dtype=float)
        n = self.noise
        p, q, v, w = x[0:3].copy(), x[3:7].copy(), x[7:10].copy(), x[10:13].copy()
        if n.enabled:
            e = self.rng.standard_normal(12)
            p += n.position * e[0:3]
            q = quat.normalize(quat.q_mul(q, small_rotation(n.attitude * e[3:6])))
            v += n.velocity * e[6:9]
            w += n.rate * e[9:12]
        if q[0] < 0:
            q = -q
        return Measurement(t=float(t), p=p, q=q, v=v, w=w, sigma=n)
