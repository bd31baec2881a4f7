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
