"""offboard.kalman.KalmanFilter does filterpy's KalmanFilter arithmetic exactly (the same flight, bit for bit)."""
import numpy as np
import pytest

from offboard.kalman import KalmanFilter


def _random_filter(cls, rng, n, m, **kw):
    kf = cls(dim_x=n, dim_z=m, **kw)
    kf.x = rng.normal(size=(n, 1))
    a = rng.normal(size=(n, n))
    kf.P = a @ a.T + n * np.eye(n)
    kf.H = rng.normal(size=(m, n))
    b = rng.normal(size=(m, m))
    kf.R = b @ b.T + m * np.eye(m)
    return kf


@pytest.mark.parametrize("n, m", [(10, 6), (3, 3)])
def test_matches_filterpy_bit_for_bit(n, m):
    filterpy = pytest.importorskip("filterpy.kalman")
    rng = np.random.default_rng(n)
    ours = _random_filter(KalmanFilter, rng, n, m, dim_u=3)
    rng = np.random.default_rng(n)
    ref = _random_filter(filterpy.KalmanFilter, rng, n, m, dim_u=3)
    for k in range(50):
        F = np.eye(n) + 0.01 * rng.normal(size=(n, n))
        B = rng.normal(size=(n, 3))
        u = rng.normal(size=(3, 1))
        Q = np.diag(rng.uniform(0.01, 0.1, size=n))
        z = rng.normal(size=(m, 1))
        for kf in (ours, ref):
            kf.predict(u=u, B=B, F=F, Q=Q)
            if k % 3:
                kf.update(z)
        assert np.array_equal(ours.x, ref.x) and np.array_equal(ours.P, ref.P)


def test_bad_measurement_shape_is_an_error():
    kf = KalmanFilter(dim_x=3, dim_z=3)
    with pytest.raises(ValueError, match=r"expected \(3, 1\)"):
        kf.update(np.zeros(4))
