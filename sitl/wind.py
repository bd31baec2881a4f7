"""Wind: a constant mean plus gusts, in the world frame (ENU, m/s).

Gusts are a first-order Gauss-Markov (Ornstein-Uhlenbeck) process per axis: stationary standard
deviation ``gust_sigma`` and correlation time ``gust_time_constant``, the simplest coloured
turbulence model (a one-pole Dryden approximation). Discretised exactly at the physics step, so
the statistics do not depend on the step size. Seeded; pure-Python random for per-step speed.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass


@dataclass(frozen=True)
class WindConfig:
    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)         # m/s, world ENU
    gust_sigma: tuple[float, float, float] = (0.0, 0.0, 0.0)   # m/s, per axis
    gust_time_constant: float = 1.0                            # s

    def __post_init__(self) -> None:
        vals = [*self.mean, *self.gust_sigma, self.gust_time_constant]
        if len(self.mean) != 3 or len(self.gust_sigma) != 3 or not all(math.isfinite(v) for v in vals):
            raise ValueError(f"WindConfig needs finite 3-vectors mean and gust_sigma, got {self}")
        if min(self.gust_sigma) < 0 or self.gust_time_constant <= 0:
            raise ValueError("WindConfig: gust_sigma must be >= 0 and gust_time_constant > 0")

    @classmethod
    def from_dict(cls, d: dict) -> "WindConfig":
        sig = d.get("gust_sigma", 0.0)
        if isinstance(sig, (int, float)):
            sig = (sig, sig, sig)
        return cls(mean=tuple(float(v) for v in d.get("mean", (0, 0, 0))),
                   gust_sigma=tuple(float(v) for v in sig),
                   gust_time_constant=float(d.get("gust_time_constant", 1.0)))


class Wind:
    """Wind velocity sampled once per physics step."""

    def __init__(self, config: WindConfig, dt: float, seed: int = 0):
        self.config = config
        self._a = math.exp(-dt / config.gust_time_constant)
        self._b = [s * math.sqrt(1.0 - self._a ** 2) for s in config.gust_sigma]
        self._rng = random.Random(seed)
        self._sigma = config.gust_sigma
        self.reset()

    def reset(self) -> None:
        # start from the stationary distribution so statistics hold from t = 0
        self.gust = [s * self._rng.gauss(0.0, 1.0) if s else 0.0 for s in self._sigma]

    def step(self) -> tuple[float, float, float]:
        a, g, b = self._a, self.gust, self._b
        for i in range(3):
            if b[i]:
                g[i] = a * g[i] + b[i] * self._rng.gauss(0.0, 1.0)
        m = self.config.mean
        return (m[0] + g[0], m[1] + g[1], m[2] + g[2])

    @property
    def velocity(self) -> tuple[float, float, float]:
        m, g = self.config.mean, self.gust
        return (m[0] + g[0], m[1] + g[1], m[2] + g[2])
