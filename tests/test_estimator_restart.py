"""A filter restart (a run of outliers, a long gap) re-initialises where the vehicle is, not the
forces on it: the disturbance b, the thrust error c, the wind and the rate disturbance d_w are
carried, in numpy and in C alike (issue #14: on rotorpy's truth b holds several m/s^2 of drag and
zeroing it made the packets after a restart outliers again, the restarts cascading)."""
import math

import numpy as np
import pytest

from models import quaternion as quat
from models.params import load_params
from offboard.estimator import EstimatorSettings, Odometry, Outcome, StateEstimator, build_estimator

from test_estimator import PARAMS, SIG_A, SIG_P, SIG_V, SIG_W, _attitude, _small_rotation, _truth, synthetic_flight

IMPLS = ("numpy", "c")


def _disturbed_flight(D, duration=6.0, seed=0, step=None):
    """The figure of eight flown against a world acceleration the filter is not told of, rising
    to D over the first 2 s (as drag grows with speed) and constant after; ``step`` = (t, dD): it
    jumps by dD at t. The thrust (told exactly) points along a + g - D(t), so the vehicle
    accelerates a. Measured at 100 Hz with the paper's noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 0.01)
    p, v, a = _truth(t)
    Dt = np.minimum(1.0, t / 2.0)[:, None] * np.asarray(D, float)
    if step is not None:
        Dt = Dt + (t >= step[0])[:, None] * np.asarray(step[1], float)
    f = a + np.array([0.0, 0.0, PARAMS.gravity]) - Dt
    q = np.array([_attitude(fi) for fi in f])
    thrust = PARAMS.mass * np.linalg.norm(f, axis=1)
    dq = np.gradient(q, t, axis=0)
    w = np.array([2.0 * quat.q_mul(quat.q_conj(qi), dqi)[1:] for qi, dqi in zip(q, dq)])
    meas = [Odometry(t=float(t[k]), p=p[k] + rng.normal(0, SIG_P, 3), q=quat.q_mul(q[k], _small_rotation(rng, SIG_A)),
                     v=v[k] + rng.normal(0, SIG_V, 3), w=w[k] + rng.normal(0, SIG_W, 3)) for k in range(len(t))]
    return thrust, w, meas


def _carried(est):
    return np.concatenate([est._f.x[6:10, 0], est.wind, est.rate_disturbance])


@pytest.mark.parametrize("cause", ["gap", "outliers"])
def test_a_restart_keeps_the_disturbances_in_numpy_and_c(cause):
    """Before the restart packet b, c, the wind and d_w have moved (the eventful flight's drag and
    thrust errors, the analytic law on); the restart keeps them exactly, sets p, v, rates from the
    packet, puts the disturbances' variances back to the init values, uncorrelated with p and v;
    C and numpy agree to 1e-9 on all of it."""
    t, p, v, q, w, thrust, meas = synthetic_flight(duration=6.0, seed=3, drag=0.6, thrust_error=0.1)
    out = {}
    for impl in IMPLS:
        s = EstimatorSettings(implementation=impl, max_rejections=5)
        est = build_estimator(PARAMS, s)
        assert est.implementation == impl
        for k in range(400):
            est.update(meas[k])
            est.set_input(thrust[k], w[k] + 0.3)          # rates off by 0.3 rad/s: d_w moves
        before = _carried(est)
        if cause == "gap":
            m = meas[460]                                 # 0.6 s later: > max_gap
            assert est.update(m) is Outcome.RESTARTED
        else:
            for k in range(400, 405):
                mk = meas[k]
                m = Odometry(t=mk.t, p=mk.p + [0.5, 0.0, 0.0], q=mk.q, v=mk.v, w=mk.w)
                outcome = est.update(m)
            assert outcome is Outcome.RESTARTED
        assert est.stats.restarts == 1
        after = _carried(est)
        np.testing.assert_array_equal(after, before)
        assert np.abs(before[0:3]).max() > 0.05 and abs(before[3]) > 0.05      # b, c had moved
        assert np.abs(before[4:6]).max() > 0.05 and np.abs(before[7:10]).max() > 0.1   # wind, d_w too
        x = est.estimate()
        np.testing.assert_allclose(x[0:3], m.p)
        np.testing.assert_allclose(x[7:10], m.v)
        np.testing.assert_allclose(x[10:13], m.w)
        P = est._f.P
        np.testing.assert_allclose(np.diag(P)[6:10], [s.disturbance_init**2] * 3 + [s.thrust_error_init**2])
        assert np.all(P[6:10, 0:6] == 0.0)
        out[impl] = (x, after, P.copy())
    for a, b in zip(out["numpy"], out["c"]):
        assert np.abs(a - b).max() <= 1e-9


@pytest.mark.parametrize("implementation", IMPLS)
def test_a_restart_on_a_vehicle_with_a_large_disturbance_does_not_cascade(implementation):
    """A vehicle pushed by a constant 11.2 m/s^2 the filter has no model of (b takes it all, as on
    rotorpy's truth, where b + c z_b reaches ~9 m/s^2 at 12 m/s) is moved 0.5 m (a real jump):
    max_rejections outliers, one restart, and the packets after it are accepted. With b zeroed at
    the restart the prediction missed by 11.2 m/s^2 and the packets after it failed the gate
    again: 24 restarts in the 3 s left (a run of max_rejections outliers, a restart, ...); with
    the rejections' variance growth (below) still 3 outliers right after the restart."""
    D = np.array([8.0, -6.0, 5.0])
    thrust, w, meas = _disturbed_flight(D)
    s = EstimatorSettings(implementation=implementation, drag_model="none")
    est = build_estimator(PARAMS, s)
    shift = np.zeros(3)
    outcomes = []
    for k, m in enumerate(meas):
        if k == 300:
            shift = np.array([0.5, 0.0, 0.0])
        outcomes.append(est.update(Odometry(t=m.t, p=m.p + shift, q=m.q, v=m.v, w=m.w)))
        est.set_input(thrust[k], w[k])
        if k == 299:
            assert np.linalg.norm(est.unmodelled_acceleration() - D) < 1.0   # b + c z_b: the push
    assert outcomes[300:300 + s.max_rejections] == [Outcome.OUTLIER] * (s.max_rejections - 1) + [Outcome.RESTARTED]
    after = outcomes[300 + s.max_rejections:]
    assert est.stats.restarts == 1
    assert after[:50] == [Outcome.ACCEPTED] * 50                    # the carried b fits at once
    assert after.count(Outcome.ACCEPTED) >= len(after) - 2
    assert np.linalg.norm(est.unmodelled_acceleration() - D) < 1.0


@pytest.mark.parametrize("implementation", IMPLS)
def test_a_sudden_change_of_the_disturbance_is_followed_without_a_restart(implementation):
    """The push jumps by 6.8 m/s^2 at t = 3 s (on rotorpy's truth the rotors stop at zero thrust
    and start again, taking their drag away and bringing it back about as fast: 4-5 m/s^2 in
    40 ms): the first packet after it fails the gate, the rejection grows b's variance by
    disturbance_init^2, the next packets pass and b follows: no restart, and b + c z_b within
    1 m/s^2 of the new push 0.3 s later. With b's variance left alone the predictions drifted
    away: max_rejections outliers in a row and a restart."""
    D, dD = np.array([3.0, -2.0, 1.0]), np.array([-4.5, 4.5, 2.25])
    thrust, w, meas = _disturbed_flight(D, duration=4.0, step=(3.0, dD))
    est = build_estimator(PARAMS, EstimatorSettings(implementation=implementation, drag_model="none"))
    for k, m in enumerate(meas):
        est.update(m)
        est.set_input(thrust[k], w[k])
        if k == 330:
            assert np.linalg.norm(est.unmodelled_acceleration() - (D + dD)) < 1.0
    assert est.stats.outliers >= 1 and est.stats.restarts == 0
