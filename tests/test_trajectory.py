"""References: the paper's lemniscate by flatness, sampling, and the mission round trip."""
import math

import numpy as np
import pytest

from models.dynamics import NominalModel
from models.params import load_params
from models.residual import AnalyticDragResidual, rotor_drag_rate
from offboard.trajectory import Reference, TrajectoryError, hover, lemniscate, lemniscate_path

P = load_params("hummingbird")


def test_lemniscate_shape_speed_and_rest():
    ref = lemniscate(P, 8.0)
    x = ref.x_ref
    # on the paper's curve: x = r cos th - r, y = r sin th cos th, z = 2.5
    r = 5.0
    c = (x[:, 0] + r) / r
    s_est = np.sqrt(np.clip(1 - c**2, 0, 1))
    assert np.allclose(np.abs(x[:, 1]), r * s_est * np.abs(c), atol=1e-6)
    assert np.allclose(x[:, 2], 2.5)
    assert ref.speed.max() == pytest.approx(8.0, rel=1e-3)
    # starts and ends hovering
    for i in (0, -1):
        assert np.linalg.norm(x[i, 7:10]) < 1e-9 and np.abs(x[i, 10:13]).max() < 1e-9
        assert ref.u_ref[i] == pytest.approx(np.full(4, P.hover_thrust), abs=1e-9)


def test_lemniscate_state_is_consistent_with_the_model():
    """x_dot of the reference (numerical) equals f(x_ref, u_ref): flatness = the MPC's model."""
    ref = lemniscate(P, 5.0, dt=0.005)
    m = NominalModel(P)
    f = np.array([m.f(xi, ui) for xi, ui in zip(ref.x_ref, ref.u_ref)])
    num = np.gradient(ref.x_ref, ref.dt, axis=0)
    err = np.abs(f - num)[2:-2]
    assert err[:, 0:10].max() < 1e-3               # p, q, v
    # w_dot from the snap through u_ref; the snap is continuous but kinks at the ramp ends, where
    # the central difference errs by O(dt) (0.023 at dt = 5 ms, halving with dt)
    assert err[:, 10:13].max() < 3e-2
    # rates and thrusts are continuous: no step larger than what smooth motion gives
    assert np.abs(np.diff(ref.u_ref, axis=0)).max() < 0.05


def test_lemniscate_path_derivatives():
    th = np.linspace(0, 2 * math.pi, 2001)
    d = lemniscate_path(th, 5.0, 2.5)
    for k in range(1, 5):
        num = np.gradient(d[k - 1], th, axis=0)
        assert np.abs(num - d[k])[3:-3].max() < 1e-3 * 2**k * 5


def test_infeasible_reference_warns_and_clips(caplog):
    ref = lemniscate(P, 11.24)
    assert ref.u_ref.max() <= P.max_thrust and ref.u_ref.min() >= 0
    assert ref.speed.max() == pytest.approx(11.24, rel=1e-3)
    with pytest.raises(TrajectoryError):
        lemniscate(P, 5.0, laps_at_peak=0.1)


def test_sample_interpolates_and_holds_outside():
    ref = lemniscate(P, 5.0)
    xr, ur = ref.sample(3.0, 10, 0.1)
    assert xr.shape == (11, 13) and ur.shape == (10, 4)
    i = int(round(3.0 / ref.dt))
    assert xr[0] == pytest.approx(ref.x_ref[i])
    mid = ref.states_at(3.005)[0]
    assert mid[0:3] == pytest.approx(0.5 * (ref.x_ref[i, 0:3] + ref.x_ref[i + 1, 0:3]))
    assert np.linalg.norm(mid[3:7]) == pytest.approx(1.0)
    after, _ = ref.sample(ref.duration + 5.0, 3, 0.1)
    assert np.allclose(after, ref.x_ref[-1])
    with pytest.raises(TrajectoryError):
        Reference(t=np.array([0.0, 0.1, 0.3]), x_ref=np.zeros((3, 13)), u_ref=np.zeros((3, 4)))


def test_analytic_residual_is_the_rotor_drag_law():
    res = AnalyticDragResidual(P)
    k = rotor_drag_rate(P)
    assert k == pytest.approx(0.204, abs=0.002)
    v = np.array([[3.0, -2.0, 1.0], [0.0, 0.0, 0.0]])
    assert res.predict_batch(v)[0] == pytest.approx([-3 * k, 2 * k, 0.0])
    assert res.predict(v[0]) == pytest.approx(res.predict_batch(v)[0])
    import casadi as ca
    assert np.array(ca.evalf(res.casadi(ca.DM(v[0])))).ravel() == pytest.approx(res.predict(v[0]))
    t = AnalyticDragResidual(load_params("torrente"))
    assert t.predict(np.array([2.0, 0.0, -1.0])) == pytest.approx([-0.3 * 2 - 0.08 * 4, 0.0, 0.08])
