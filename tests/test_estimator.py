"""The offboard Kalman filter, offline: noise reduction, packet order, gating, restarts, settings.

The flight here is synthetic but physical: a fast figure of eight whose true acceleration includes
a velocity-proportional drag and a 5 % thrust-map error the filter does not know about, measured at
100 Hz with the paper's noise (7 mm, 0.4 deg, 7 mm/s, 0.4 deg/s), seeded.
"""
import math

import numpy as np
import pytest

from models import quaternion as quat
from models.params import load_params
from offboard.estimator import EstimatorSettings, Odometry, Outcome, StateEstimator, build_estimator

PARAMS = load_params("hummingbird")
SIG_P, SIG_V, SIG_A, SIG_W = 0.007, 0.007, math.radians(0.4), math.radians(0.4)


def _truth(t: np.ndarray, speed: float = 6.0):
    """Positions, velocities, accelerations of a figure of eight reaching about ``speed`` m/s."""
    A, om = 4.0, speed / 4.0 * 0.7
    p = np.stack([A * np.sin(om * t), A * np.sin(om * t) * np.cos(om * t), 2.0 + 0.5 * np.sin(0.5 * om * t)], 1)
    v = np.gradient(p, t, axis=0)
    a = np.gradient(v, t, axis=0)
    return p, v, a


def _attitude(f: np.ndarray) -> np.ndarray:
    """Body z along the specific force f, zero yaw."""
    z = f / np.linalg.norm(f)
    x_c = np.array([1.0, 0.0, 0.0])
    y = np.cross(z, x_c)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return quat.from_rot_matrix(np.column_stack([x, y, z]))


def _small_rotation(rng, sigma):
    axis_angle = rng.normal(0.0, sigma, 3)
    ang = np.linalg.norm(axis_angle)
    return quat.from_axis_angle(axis_angle / ang, ang) if ang > 0 else np.array([1.0, 0, 0, 0])


def synthetic_flight(duration=12.0, rate=100.0, seed=0, drag=0.25, thrust_error=0.05):
    """Truth and noisy measurements; also the commands a controller would have sent."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 1.0 / rate)
    p, v, a = _truth(t)
    g = np.array([0.0, 0.0, PARAMS.gravity])
    # the vehicle's true specific force from thrust = a + g + drag (drag opposes v)
    f = a + g + drag * v
    q = np.array([_attitude(fi) for fi in f])
    thrust = PARAMS.mass * np.linalg.norm(f, axis=1)
    dq = np.gradient(q, t, axis=0)
    w = np.array([2.0 * quat.q_mul(quat.q_conj(qi), dqi)[1:] for qi, dqi in zip(q, dq)])
    meas = []
    for k in range(len(t)):
        qn = quat.q_mul(q[k], _small_rotation(rng, SIG_A))
        meas.append(Odometry(t=float(t[k]), p=p[k] + rng.normal(0, SIG_P, 3), q=qn,
                             v=v[k] + rng.normal(0, SIG_V, 3), w=w[k] + rng.normal(0, SIG_W, 3)))
    # the controller believes its thrust map: what it commands is off by thrust_error
    cmd_thrust = thrust * (1.0 + thrust_error)
    return t, p, v, q, w, cmd_thrust, meas


def _run(meas, cmd_thrust, w_cmd, settings=None):
    est = StateEstimator(PARAMS, settings)
    out = []
    for k, m in enumerate(meas):
        est.update(m)
        est.set_input(cmd_thrust[k], w_cmd[k])
        out.append(est.estimate())
    return est, np.array(out)


def _rms(e):
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def test_filter_reduces_noise_by_30_percent():
    t, p, v, q, w, thrust, meas = synthetic_flight()
    est, x = _run(meas, thrust, w)
    skip = 100  # the first second: the disturbance estimate converges
    zp = np.array([m.p for m in meas])
    zv = np.array([m.v for m in meas])
    raw_p, raw_v = _rms((zp - p)[skip:]), _rms((zv - v)[skip:])
    f_p, f_v = _rms((x[:, 0:3] - p)[skip:]), _rms((x[:, 7:10] - v)[skip:])
    print(f"position raw {raw_p*1e3:.2f} mm filtered {f_p*1e3:.2f} mm; velocity raw {raw_v*1e3:.2f} filtered {f_v*1e3:.2f} mm/s")
    assert f_p < 0.7 * raw_p
    assert f_v < 0.7 * raw_v
    assert est.stats.outliers == 0 and est.stats.restarts == 0
    # attitude and rates are not made worse than the measurement
    att_err = [2 * math.acos(min(1, abs(np.dot(x[k, 3:7], q[k])))) for k in range(skip, len(t))]
    raw_att = [2 * math.acos(min(1, abs(np.dot(meas[k].q, q[k])))) for k in range(skip, len(t))]
    assert np.sqrt(np.mean(np.square(att_err))) < np.sqrt(np.mean(np.square(raw_att)))


def test_dropped_packets_still_track():
    """20 % of the packets lost at random: a longer prediction, not a failure."""
    t, p, v, q, w, thrust, meas = synthetic_flight(seed=1)
    rng = np.random.default_rng(5)
    keep = rng.random(len(meas)) > 0.2
    est = StateEstimator(PARAMS)
    errs = []
    for k, m in enumerate(meas):
        if keep[k]:
            est.update(m)
        est.set_input(thrust[k], w[k])
        if k > 100:
            errs.append(est.estimate(t[k])[0:3] - p[k])
    assert est.stats.restarts == 0
    assert _rms(np.array(errs)) < SIG_P * math.sqrt(3)


def test_duplicates_and_out_of_order_are_rejected_by_time():
    t, p, v, q, w, thrust, meas = synthetic_flight(duration=2.0)
    est = StateEstimator(PARAMS)
    assert est.update(meas[0]) is Outcome.INITIALISED
    assert est.update(meas[2]) is Outcome.ACCEPTED
    assert est.update(meas[2]) is Outcome.STALE       # duplicate
    assert est.update(meas[1]) is Outcome.STALE       # late, older than the last used
    assert est.t == meas[2].t
    assert est.update(meas[3]) is Outcome.ACCEPTED
    assert est.stats.stale == 2


def test_outlier_is_gated_and_a_run_of_them_restarts():
    t, p, v, q, w, thrust, meas = synthetic_flight(duration=3.0)
    s = EstimatorSettings(max_rejections=5)
    est = StateEstimator(PARAMS, s)
    for k in range(100):
        est.update(meas[k])
        est.set_input(thrust[k], w[k])
    m = meas[100]
    jump = Odometry(t=m.t, p=m.p + np.array([0.5, 0.0, 0.0]), q=m.q, v=m.v, w=m.w)
    assert est.update(jump) is Outcome.OUTLIER
    assert abs(est.estimate()[0] - p[100, 0]) < 0.05        # the glitch did not move the estimate
    # the vehicle really is elsewhere (e.g. a position reset): after max_rejections it follows
    outcomes = []
    for k in range(101, 105):  # rejections 2..5 in a row
        mk = meas[k]
        outcomes.append(est.update(Odometry(t=mk.t, p=mk.p + [0.5, 0, 0], q=mk.q, v=mk.v, w=mk.w)))
    assert outcomes[-1] is Outcome.RESTARTED
    assert abs(est.estimate()[0] - (p[104, 0] + 0.5)) < 0.05
    assert est.stats.restarts == 1


def test_attitude_glitch_is_gated():
    t, p, v, q, w, thrust, meas = synthetic_flight(duration=2.0)
    est = StateEstimator(PARAMS)
    for k in range(50):
        est.update(meas[k])
    m = meas[50]
    flipped = quat.q_mul(m.q, quat.from_axis_angle([1, 0, 0], math.radians(40)))
    assert est.update(Odometry(t=m.t, p=m.p, q=flipped, v=m.v, w=m.w)) is Outcome.OUTLIER


def test_nonfinite_is_rejected_and_long_gap_restarts():
    t, p, v, q, w, thrust, meas = synthetic_flight(duration=3.0)
    est = StateEstimator(PARAMS)
    with pytest.raises(RuntimeError, match="no measurement"):
        est.estimate()
    est.update(meas[0])
    m = meas[1]
    bad = Odometry(t=m.t, p=np.array([np.nan, 0, 0]), q=m.q, v=m.v, w=m.w)
    assert est.update(bad) is Outcome.NONFINITE
    assert np.all(np.isfinite(est.estimate()))
    assert est.update(meas[200]) is Outcome.RESTARTED   # 2 s gap > max_gap
    est.set_input(float("nan"), [0, 0, 0])               # a bad command does not poison the model
    assert np.all(np.isfinite(est.estimate(meas[200].t + 0.02)))


def test_the_packet_check_on_floats_is_numpys():
    """offboard.estimator.measurable (floats) against measurable_numpy (the check as numpy wrote
    it) on packets of every kind: NaN or inf anywhere, huge values (squares overflowing), zero
    quaternions, and squared norms at 0.25 and within a few ulps of it, where numpy's dot (BLAS,
    maybe with FMA) and a Python sum can round apart."""
    from offboard.estimator import measurable, measurable_numpy
    rng = np.random.default_rng(5)
    cases = []
    for k in range(4000):
        z = rng.normal(0, 5, 13)
        z[9:13] = rng.normal(0, 1, 4)
        z[9:13] *= rng.choice([0.5, 1.0, 1e-3, 0.4999999, 0.5000001]) / np.linalg.norm(z[9:13])
        if k % 7 == 0:
            z[rng.integers(0, 13)] = rng.choice([np.nan, np.inf, -np.inf])
        if k % 11 == 0:
            z[rng.integers(0, 13)] = rng.choice([1e155, -1e200, 1e308])
        if k % 13 == 0:
            z[9:13] = 0.0
        cases.append(z)
    # squared norms a few ulps either side of 0.25
    for k in range(2000):
        q = rng.normal(0, 1, 4)
        q *= 0.5 / math.sqrt(float(q @ q))
        q[rng.integers(0, 4)] += rng.integers(-4, 5) * np.spacing(0.5)
        z = np.concatenate([rng.normal(0, 1, 9), q])
        cases.append(z)
    cases.append(np.concatenate([np.zeros(9), [0.5, 0.0, 0.0, 0.0]]))
    cases.append(np.concatenate([np.zeros(9), [np.nextafter(0.5, 0), 0.0, 0.0, 0.0]]))
    with np.errstate(over="ignore"):       # the squares of 1e155 and more overflow to inf in numpy
        answers = [measurable_numpy(z) for z in cases]
    assert [measurable(z) for z in cases] == answers
    assert 0.2 < np.mean(answers) < 0.9          # both answers well represented


def test_estimate_predicts_forward():
    t, p, v, q, w, thrust, meas = synthetic_flight(duration=3.0)
    est, _ = _run(meas[:150], thrust, w)
    ahead = est.estimate(t[149] + 0.02)
    assert np.linalg.norm(ahead[0:3] - p[151]) < np.linalg.norm(meas[149].p - p[151])


def test_settings_validation():
    s = EstimatorSettings.from_dict({"sigma_p": 0.01, "max_rejections": 3})
    assert s.sigma_p == 0.01 and s.max_rejections == 3
    with pytest.raises(ValueError, match="unknown keys"):
        EstimatorSettings.from_dict({"sigma_pos": 0.01})
    with pytest.raises(ValueError, match="finite"):
        EstimatorSettings.from_dict({"sigma_p": float("nan")})
    assert EstimatorSettings.from_dict({"implementation": "numpy"}).implementation == "numpy"
    with pytest.raises(ValueError, match="implementation"):
        EstimatorSettings.from_dict({"implementation": "fortran"})
    assert EstimatorSettings.from_dict({"thrust_tau": "motors"}).thrust_tau == "motors"
    assert EstimatorSettings.from_dict({"thrust_tau": 0.02}).thrust_tau == 0.02
    with pytest.raises(ValueError, match="thrust_tau"):
        EstimatorSettings.from_dict({"thrust_tau": "rotors"})


@pytest.mark.parametrize("implementation", ["numpy", "c"])
def test_the_thrust_lags_as_the_parameter_sets_motors(implementation):
    """thrust_tau = "motors": the thrust the filter uses follows the command told with the set's
    time_constant_up while it rises, time_constant_down while it falls (Hummingbird 12.5 / 25 ms);
    a number: that one lag both ways."""
    from offboard.estimator import thrust_lags
    assert thrust_lags(PARAMS, EstimatorSettings()) == (PARAMS.time_constant_up, PARAMS.time_constant_down)
    assert thrust_lags(PARAMS, EstimatorSettings(thrust_tau=0.01)) == (0.01, 0.01)
    t, p, v, q, w, thrust, meas = synthetic_flight(duration=1.0)
    est = StateEstimator(PARAMS, EstimatorSettings(implementation=implementation))
    est.update(meas[0])
    hover = PARAMS.mass * PARAMS.gravity
    for target, tau in ((hover + 2.0, PARAMS.time_constant_up), (hover - 2.0, PARAMS.time_constant_down)):
        start = est._f.thrust_eff
        est.set_input(target, np.zeros(3))
        est.update(meas[1 if target > hover else 2])      # one 10 ms prediction
        expected = start + (1.0 - math.exp(-0.01 / tau)) * (target - start)
        assert est._f.thrust_eff == pytest.approx(expected, rel=1e-12)


# --- the compiled arithmetic (offboard.estimator_c) against the numpy reference -------------------

def _eventful(seed: int):
    """A synthetic flight through everything the filter does: on the ground (spin-up), lift-off,
    the vehicle's own input (known=False), lost packets, duplicates and late packets, a glitch, a
    run of outliers that restarts the filter, a non-finite packet, a long gap, touch-down. Events
    in order: ("m", odometry) or ("i", thrust, rates, known, on_ground) or ("e", t) (an estimate)."""
    t, p, v, q, w, thrust, meas = synthetic_flight(duration=8.0, seed=seed)
    rng = np.random.default_rng(seed + 100)
    ev = []
    for k, m in enumerate(meas):
        if 300 <= k < 316:                                  # a real jump: max_rejections, a restart
            m = Odometry(t=m.t, p=m.p + [0.4, 0.0, 0.0], q=m.q, v=m.v, w=m.w)
        elif k == 200:
            m = Odometry(t=m.t, p=m.p, q=m.q, v=np.array([np.nan, 0.0, 0.0]), w=m.w)
        elif k == 250:
            m = Odometry(t=m.t, p=m.p + [0.3, 0.0, 0.0], q=m.q, v=m.v, w=m.w)   # one glitch
        if 500 <= k < 560:
            continue                                        # 0.6 s silence: > max_gap, a restart
        if rng.random() > 0.15:
            ev.append(("m", m))
        if k % 37 == 5:
            ev.append(("m", meas[max(0, k - 2)]))           # late / duplicate
        if k % 2 == 0:
            ev.append(("e", m.t + 0.013))
            ev.append(("i", thrust[k], w[k], not 120 <= k < 200, k < 40 or k > 760))
    return ev


def _replay(est, events):
    outcomes, rows = [], []
    for e in events:
        if e[0] == "m":
            outcomes.append(est.update(e[1]))
        elif e[0] == "i":
            est.set_input(e[1], e[2], known=e[3], on_ground=e[4])
        elif est.initialised:
            rows.append(np.concatenate([est.estimate(e[1]), est.estimate(), est.wind, est.disturbance,
                                        est.unmodelled_acceleration(), est.covariance_pv.ravel(),
                                        est.rate_disturbance]))
    return outcomes, np.array(rows)


@pytest.mark.parametrize("seed, rate_disturbance", [(0, 5.0), (1, 5.0), (0, 0.0)])
def test_compiled_filter_agrees_with_numpy_to_1e_9(seed, rate_disturbance):
    """The same filter in C and in numpy: the same outcome for every packet, estimates (now and
    13 ms ahead), wind, b, unmodelled acceleration, covariance and the rate disturbance d_w within
    1e-9 (the rounding differs: BLAS/LAPACK against plain loops), with and without d_w."""
    events = _eventful(seed)
    runs = {}
    for impl in ("numpy", "c"):
        est = build_estimator(PARAMS, EstimatorSettings(implementation=impl, rate_disturbance_noise=rate_disturbance))
        assert est.implementation == impl                  # the C path really ran (gcc present)
        runs[impl] = (_replay(est, events), est.stats)
    (out_n, x_n), stats_n = runs["numpy"]
    (out_c, x_c), stats_c = runs["c"]
    assert out_c == out_n and stats_c == stats_n
    assert stats_n.restarts >= 2 and stats_n.outliers >= 10 and stats_n.stale > 0 and stats_n.nonfinite == 1
    assert np.abs(x_n[:, 26:29]).max() > 0.05              # the wind estimate moved (the law is off)
    assert x_c.shape == x_n.shape and np.abs(x_c - x_n).max() <= 1e-9
    d_w = np.abs(x_n[:, -3:]).max()
    assert (d_w > 0.1) if rate_disturbance else (d_w == 0.0)   # d_w moved (the commands lag nothing)


@pytest.mark.parametrize("implementation", ["numpy", "c"])
def test_rate_disturbance_is_estimated_and_the_feedforward_cancels_it(implementation):
    """A hovering vehicle whose rate loop (w_dot = K (w_sp - w) + d, K = 30/s as the SITL's) is
    pushed by a constant aerodynamic angular acceleration d: the filter's d_w converges to d, and
    sending w_des + rate_feedforward() instead of w_des removes the loop's steady rate error (d/K)."""
    d, K, dt = np.array([0.8, -0.5, 0.3]), 30.0, 0.01
    rng = np.random.default_rng(3)

    def fly(feedforward: bool):
        est = build_estimator(PARAMS, EstimatorSettings(implementation=implementation))
        assert est.implementation == implementation
        w, q, err, dw = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0]), [], None
        hover = PARAMS.mass * PARAMS.gravity
        for k in range(500):
            t = k * dt
            est.update(Odometry(t=t, p=np.array([0.0, 0.0, 2.0]) + rng.normal(0, SIG_P, 3),
                                q=quat.q_mul(q, _small_rotation(rng, SIG_A)), v=rng.normal(0, SIG_V, 3),
                                w=w + rng.normal(0, SIG_W, 3)))
            w_sp = np.zeros(3) + (est.rate_feedforward() if feedforward else 0.0)
            est.set_input(hover, w_sp)
            for _ in range(10):                              # the vehicle's rate loop at 1 kHz
                w = w + 0.001 * (K * (w_sp - w) + d)
                q = quat.normalize(q + 0.001 * quat.q_dot(q, w))
            if k >= 300:
                err.append(w.copy())
            dw = est.rate_disturbance
        return np.sqrt(np.mean(np.square(err), axis=0)), dw

    err_off, dw_off = fly(False)
    err_on, dw_on = fly(True)
    # the filter's lag model (rate_tau 0.03 s) is not the loop's (1/30 s): d_w holds d and the
    # difference of the two lags, within 15 %
    assert np.allclose(dw_off, d, rtol=0.15, atol=0.05) and np.allclose(dw_on, d, rtol=0.15, atol=0.05)
    assert np.allclose(err_off, np.abs(d) / K, rtol=0.1)    # without: the loop's steady error d/K
    assert np.all(err_on < 0.25 * err_off)                   # with: (nearly) gone


def test_compiled_filter_is_deterministic():
    events = _eventful(2)
    a = _replay(build_estimator(PARAMS), events)[1]
    b = _replay(build_estimator(PARAMS), events)[1]
    assert np.array_equal(a, b)


def test_compiled_filter_refuses_a_residual_it_does_not_know():
    class Learned:
        def predict(self, v):
            return np.zeros(3)
    with pytest.raises(ValueError, match="numpy"):
        StateEstimator(PARAMS, EstimatorSettings(implementation="c"), Learned())
    assert StateEstimator(PARAMS, EstimatorSettings(implementation="numpy"), Learned()).implementation == "numpy"


# --- on the vehicle's truth simulator (sitl.simulator), closed loop at 50 Hz ---------------------

def _geometric_command(x, p_ref, v_ref, a_ref, params):
    """A plain position controller (PD on the estimate, attitude by the thrust direction, zero yaw):
    enough to fly the simulator fast so the filter sees drag, motor lag and rate-loop lag."""
    g = np.array([0.0, 0.0, params.gravity])
    a_des = a_ref + 6.0 * (p_ref - x[0:3]) + 4.0 * (v_ref - x[7:10]) + g
    thrust = params.mass * float(np.linalg.norm(a_des))
    q_des = _attitude(a_des)
    q_err = quat.q_mul(quat.q_conj(x[3:7]), q_des)
    rates = 2.0 * 8.0 * np.sign(q_err[0] or 1.0) * q_err[1:]
    return thrust, np.clip(rates, -6.0, 6.0)


def test_filter_on_the_truth_simulator_with_paper_noise():
    """The acceptance number: filtered RMS error at least 30 % below the raw measurement noise,
    for position and velocity, in a 5 m/s circle flown on sitl.simulator with the paper's noise."""
    from sitl.simulator import Simulator
    from models.dynamics import hover_state

    sim = Simulator(PARAMS, noise="paper", seed=3)
    r, om = 3.0, 5.0 / 3.0
    x0 = hover_state((r, 0.0, 2.0))
    x0[7:10] = [0.0, r * om, 0.0]
    sim.reset(x0)
    est = StateEstimator(PARAMS)
    raw_p, raw_v, f_p, f_v = [], [], [], []
    cmd = (PARAMS.mass * PARAMS.gravity, np.zeros(3))
    for k in range(int(8.0 / 0.02)):
        for m in sim.advance(0.02):
            est.update(Odometry(m.t, m.p, m.q, m.v, m.w))
            truth = sim.x if abs(sim.t - m.t) < 1e-9 else None
            if truth is not None and k > 50:   # compare at the sync instant, after 1 s
                xe = est.estimate()
                raw_p.append(m.p - truth[0:3]); raw_v.append(m.v - truth[7:10])
                f_p.append(xe[0:3] - truth[0:3]); f_v.append(xe[7:10] - truth[7:10])
        t = sim.t
        p_ref = np.array([r * np.cos(om * t), r * np.sin(om * t), 2.0])
        v_ref = r * om * np.array([-np.sin(om * t), np.cos(om * t), 0.0])
        a_ref = -r * om**2 * np.array([np.cos(om * t), np.sin(om * t), 0.0])
        cmd = _geometric_command(est.estimate(), p_ref, v_ref, a_ref, PARAMS)
        sim.set_rate_command(*cmd)
        est.set_input(*cmd)
    rp, rv = _rms(np.array(raw_p)), _rms(np.array(raw_v))
    fp, fv = _rms(np.array(f_p)), _rms(np.array(f_v))
    print(f"sim: position raw {rp*1e3:.2f} filtered {fp*1e3:.2f} mm; velocity raw {rv*1e3:.2f} filtered {fv*1e3:.2f} mm/s;"
          f" {est.stats}")
    assert est.stats.restarts == 0
    assert fp < 0.7 * rp
    assert fv < 0.7 * rv
