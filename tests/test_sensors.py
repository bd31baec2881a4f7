"""Measurement noise (sitl/sensors.py): statistics, seeding, switching off."""
import math

import numpy as np
import pytest

from models import quaternion as quat
from models.dynamics import hover_state
from sitl.sensors import NoiseConfig, StateSensor
from sitl.simulator import Simulator


def _attitude_errors(q_true, qs):
    """Body-frame rotation vectors of q_true^-1 q_meas (small angles: 2 * vector part)."""
    out = []
    for q in qs:
        e = quat.q_mul(quat.q_conj(q_true), q)
        out.append(2 * np.sign(e[0]) * e[1:])
    return np.array(out)


def test_noise_statistics_within_5pc_of_configured_sigma():
    cfg = NoiseConfig.paper()
    sensor = StateSensor(cfg, seed=3)
    x = hover_state([1, 2, 3], yaw=0.7)
    x[7:10] = [1.0, -2.0, 0.5]
    x[10:13] = [0.1, 0.2, -0.3]
    ms = [sensor.measure(0.0, x) for _ in range(20000)]
    P = np.array([m.p for m in ms]) - x[0:3]
    V = np.array([m.v for m in ms]) - x[7:10]
    W = np.array([m.w for m in ms]) - x[10:13]
    A = _attitude_errors(x[3:7], [m.q for m in ms])
    for err, sigma in ((P, cfg.position), (V, cfg.velocity), (W, cfg.rate), (A, cfg.attitude)):
        np.testing.assert_allclose(err.std(axis=0), sigma, rtol=0.05)
        np.testing.assert_allclose(err.mean(axis=0), 0.0, atol=4 * sigma / math.sqrt(len(ms)))
    assert cfg.position == 0.007 and cfg.velocity == 0.007
    assert cfg.attitude == pytest.approx(math.radians(0.4)) and cfg.rate == pytest.approx(math.radians(0.4))
    assert all(abs(np.linalg.norm(m.q) - 1) < 1e-12 for m in ms[:100])


def test_noise_off_gives_the_truth():
    x = hover_state([1, 2, 3], yaw=0.3)
    m = StateSensor(NoiseConfig.off(), seed=0).measure(1.5, x)
    np.testing.assert_array_equal(m.x, x)
    assert m.t == 1.5 and m.sigma == NoiseConfig.off()


def test_simulator_measurements_rate_and_determinism():
    def run(seed):
        sim = Simulator("hummingbird", noise="paper", seed=seed)
        sim.reset(hover_state([0, 0, 1]))
        sim.set_rate_command(sim.params.mass * sim.params.gravity, (0, 0.3, 0))
        return sim.advance(0.5), sim.x
    a, xa = run(7)
    b, xb = run(7)
    c, _ = run(8)
    assert len(a) == 50 and a[0].t == pytest.approx(0.01) and a[-1].t == pytest.approx(0.5)
    assert all(np.array_equal(m.x, n.x) for m, n in zip(a, b)) and np.array_equal(xa, xb)
    assert not np.array_equal(a[0].p, c[0].p)


def test_bad_noise_config_is_rejected():
    with pytest.raises(ValueError, match="sigma"):
        NoiseConfig(position=-1.0)
    with pytest.raises(ValueError, match="preset"):
        NoiseConfig.preset("loud")
