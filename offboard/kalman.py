"""The linear Kalman filter the estimator runs: filterpy's KalmanFilter arithmetic, without its imports.

``from filterpy.kalman import KalmanFilter`` imports all of filterpy.kalman, which imports
filterpy.stats and with it scipy.stats: about 0.6 s of every offboard process's start (docs/performance.md),
for a filter that is ten lines of numpy. This class does exactly the operations of filterpy 1.4 /
2.0's ``KalmanFilter.predict(u, B, F, Q)`` and ``update(z)`` in the same order (so the same flight,
bit for bit; tests/test_estimator.py compares the two), and keeps no prior/posterior copies.

    kf = KalmanFilter(dim_x, dim_z)
    kf.x (dim_x, 1), kf.P, kf.H (dim_z, dim_x), kf.R    # set by the caller
    kf.predict(u, B, F, Q);  kf.update(z)               # z: (dim_z, 1)
"""
from __future__ import annotations

import numpy as np


class KalmanFilter:
    def __init__(self, dim_x: int, dim_z: int, dim_u: int = 0):
        if dim_x < 1 or dim_z < 1 or dim_u < 0:
            raise ValueError(f"dimensions must be positive: dim_x={dim_x}, dim_z={dim_z}, dim_u={dim_u}")
        self.dim_x, self.dim_z, self.dim_u = dim_x, dim_z, dim_u
        self.x = np.zeros((dim_x, 1))
        self.P = np.eye(dim_x)
        self.H = np.zeros((dim_z, dim_x))
        self.R = np.eye(dim_z)
        self._I = np.eye(dim_x)

    def predict(self, u, B, F, Q) -> None:
        """x <- F x + B u; P <- F P F' + Q."""
        self.x = np.dot(F, self.x) + np.dot(B, u)
        self.P = 1.0 * np.dot(np.dot(F, self.P), F.T) + Q   # 1.0: filterpy's fading-memory factor

    def update(self, z) -> None:
        """The measurement z (dim_z, 1) with H and R; Joseph-form covariance update."""
        z = np.asarray(z, dtype=float)
        if z.shape != (self.dim_z, 1):
            raise ValueError(f"measurement shape {z.shape}: expected ({self.dim_z}, 1)")
        H, R = self.H, self.R
        y = z - np.dot(H, self.x)
        PHT = np.dot(self.P, H.T)
        S = np.dot(H, PHT) + R
        K = np.dot(PHT, np.linalg.inv(S))
        self.x = self.x + np.dot(K, y)
        I_KH = self._I - np.dot(K, H)
        self.P = np.dot(np.dot(I_KH, self.P), I_KH.T) + np.dot(np.dot(K, R), K.T)
