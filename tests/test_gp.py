"""GP residual models: recovery of a known function, evaluator agreement, model files."""
import json
import zipfile

import casadi as ca
import numpy as np
import pytest
import torch

from models.gp import (CHECK_TOL, FitSettings, GPModelError, TrainInfo, bin_medians, explained_variance,
                       load_model, save_model, train_gp_residual)

torch.set_num_threads(1)

# three different shapes, so a mixed-up axis cannot pass
TRUE = (lambda v: -0.4 * v, lambda v: 0.6 * np.sin(0.8 * v), lambda v: 0.05 * v**2 - 0.3)
NOISE = 0.15
# the paper's form d = g(v) (the rotor-speed scaled form has its own tests below)
FAST = FitSettings(n_dense=150, n_inducing=20, restarts=2, max_iter=100, output_scaling="none")


def truth(v):
    return np.stack([TRUE[i](v[:, i]) for i in range(3)], axis=1)


@pytest.fixture(scope="module")
def data():
    rng = np.random.default_rng(1)
    v = rng.uniform(-6, 6, (4000, 3))
    return v, truth(v) + NOISE * rng.standard_normal(v.shape)


@pytest.fixture(scope="module")
def model(data):
    return train_gp_residual(*data, FAST, TrainInfo(params="test", noise=f"{NOISE}"))


def interior_grid(n=200):
    g = np.linspace(-5.5, 5.5, n)
    return np.stack([g, g[::-1], np.roll(g, 7)], axis=1)


def test_recovers_known_function(model):
    G = interior_grid()
    err = model.predict_batch(G) - truth(G)
    # medians of ~27 samples have noise ~0.15*1.25/sqrt(27) = 0.036; the GP averages further
    assert np.sqrt(np.mean(err**2, axis=0)).max() < 0.04
    assert np.abs(err).max() < 0.12
    for i in range(3):  # the dense GP, too, and the sparse one imitates it
        dense = model.dense_mean(i, G[:, i])
        assert np.abs(dense - truth(G)[:, i]).max() < 0.12
        assert np.abs(dense - model.predict_batch(G)[:, i]).max() < 0.05


def test_axes_fitted_in_threads_are_the_serial_fits(model, data):
    """train fits the three axes in parallel threads: the model is that of the axes fitted one
    after the other, bit for bit."""
    from models.gp import GPResidual, fit_axis
    v, a = data
    serial = GPResidual.from_axes([fit_axis(v[:, i], a[:, i], FAST) for i in range(3)], TrainInfo(), "none")
    got, want = model.arrays(), serial.arrays()
    for name in want:
        assert np.array_equal(got[name], want[name]), name


def test_learned_noise_is_the_label_noise(model):
    # the bin medians are weighted by their sample counts, so sn is the noise of one label
    sn = np.sqrt(model.noise_var)
    assert np.all(np.abs(sn / NOISE - 1) < 0.25), sn


def test_explains_label_variance_on_fresh_data(model):
    rng = np.random.default_rng(99)
    v = rng.uniform(-6, 6, (3000, 3))
    a = truth(v) + NOISE * rng.standard_normal(v.shape)
    r2 = explained_variance(model.predict_batch(v), a)
    best = explained_variance(truth(v), a)  # the noise caps what any model can explain
    assert np.all(r2 > best - 0.01), (r2, best)


def test_each_axis_depends_only_on_its_own_velocity(model):
    v = np.array([1.0, -2.0, 0.5])
    base = model.predict(v)
    for i in range(3):
        w = v.copy()
        w[i] += 1.0
        changed = model.predict(w) != base
        assert changed[i] and changed.sum() == 1


def test_evaluators_agree(model):
    rng = np.random.default_rng(3)
    V = np.concatenate([rng.uniform(-12, 12, (300, 3)), interior_grid(50)])
    batch = model.predict_batch(V)
    single = np.array([model.predict(v) for v in V])
    sx = ca.SX.sym("v", 3)
    mx = ca.MX.sym("v", 3)
    f_sx = ca.Function("f", [sx], [model.casadi(sx)]).map(len(V))
    f_mx = ca.Function("f", [mx], [model.casadi(mx)])
    cas_sx = np.array(f_sx(V.T)).T
    cas_mx = np.array([np.array(f_mx(v)).ravel() for v in V[:30]])
    assert np.abs(single - batch).max() <= 1e-9
    assert np.abs(cas_sx - batch).max() <= 1e-9
    assert np.abs(cas_mx - batch[:30]).max() <= 1e-9
    assert model.predict(V[0]).shape == (3,)
    with pytest.raises(ValueError):
        model.predict_batch(V[:, :2])


def test_prior_mean_is_one_function_in_numpy_torch_casadi(model):
    """The drag-shaped mean c0 + c1 v + c2 v|v|: the training path (torch, standardised units,
    coefficients mapped back by unscale_mean) and the flown evaluators compute the same values."""
    from models.gp import _nlml, prior_mean, unscale_mean

    rng = np.random.default_rng(5)
    x = np.sort(rng.uniform(-9, 9, 40))
    y = -0.4 * x - 0.03 * x * np.abs(x) + 0.1 * rng.standard_normal(40)
    xs, ym, ys = float(np.std(x)), float(np.mean(y)), float(np.std(y))
    X = torch.tensor((x - x.mean()) / xs)
    Xu = torch.tensor(x / xs)
    raw = torch.tensor([0.0, 0.0, np.log(0.1)], dtype=torch.float64)
    _, beta = _nlml(raw, X, Xu, torch.tensor((y - ym) / ys), torch.ones(40), 1e-6, 0.02, 2.0, 1e-6)
    c = unscale_mean(beta.numpy(), xs, ym, ys)
    m_torch = ym + ys * prior_mean(beta, Xu, torch.abs).numpy()
    m_np = prior_mean(c, x)
    v = ca.SX.sym("v")
    m_ca = np.array(ca.Function("m", [v], [prior_mean(c, v, ca.fabs)]).map(40)(x)).ravel()
    assert np.abs(m_torch - m_np).max() <= 1e-9 and np.abs(m_ca - m_np).max() <= 1e-9
    assert c[1] < 0 and c[2] < 0   # it found the drag
    # and in the flown model: far from the data the GP is its prior mean, in every evaluator
    far = np.array([[60.0, -70.0, 80.0]])
    expect = np.array([prior_mean(model.mean_coef[i], far[0, i]) for i in range(3)])
    sx = ca.SX.sym("v", 3)
    assert np.abs(model.predict_batch(far)[0] - expect).max() <= 1e-9
    assert np.abs(model.predict(far[0]) - expect).max() <= 1e-9
    assert np.abs(np.array(ca.Function("f", [sx], [model.casadi(sx)])(far[0])).ravel() - expect).max() <= 1e-9


def test_extrapolates_linear_drag_where_the_constant_mean_does_not():
    """Synthetic rotor drag a = -0.35 v (+ noise) trained on |v| <= 6 m/s, predicted at 1.5x
    the range (9 m/s, truth -/+3.15 m/s^2): the drag-shaped mean is within TOL, the version-1
    constant mean (same data, same settings otherwise) fails the same check. (The constant
    mean does not miss by much more: the RBF's long length scale carries the trend part of
    the way; at 10 m/s on rotorpy's truth it missed by 4 m/s^2.)"""
    TOL = 0.25
    rng = np.random.default_rng(7)
    v = rng.uniform(-6, 6, (3000, 3))
    a = -0.35 * v + NOISE * rng.standard_normal(v.shape)
    q = np.array([[9.0, -9.0, 9.0], [-9.0, 9.0, -9.0]])
    err = {}
    for mean in ("drag", "constant"):
        m = train_gp_residual(v, a, FitSettings(n_dense=150, n_inducing=20, restarts=2, max_iter=100, mean=mean,
                                                     output_scaling="none"))
        err[mean] = np.abs(m.predict_batch(q) + 0.35 * q).max()
    assert err["drag"] < TOL, err
    assert err["constant"] > TOL, err


def test_drag_terms_of_the_mean_never_push_along_the_velocity():
    """Labels that grow less than linearly with speed (a = -0.5 v + 0.02 v|v| on |v| <= 8: an
    unconstrained fit gives c2 > 0, a mean that peaks at 12.5 m/s and turns to push forward
    beyond). The fit keeps c1 <= 0 and c2 <= 0, so the mean's magnitude grows with speed
    beyond the data; and labels that really are linear with an opposing quadratic keep their
    (negative) c2."""
    from models.gp import prior_mean

    rng = np.random.default_rng(3)
    v = rng.uniform(-8, 8, (3000, 3))
    a = np.stack([-0.5 * v[:, 0] + 0.02 * v[:, 0] * np.abs(v[:, 0]),     # sub-linear: c2 -> 0
                  0.3 * v[:, 1],                                          # pushes along: c1 -> 0
                  -0.2 * v[:, 2] - 0.03 * v[:, 2] * np.abs(v[:, 2])], axis=1)
    m = train_gp_residual(v, a + NOISE * rng.standard_normal(v.shape), FAST)
    assert np.all(m.mean_coef[:, 1:] <= 0.0), m.mean_coef
    assert m.mean_coef[0, 2] == 0.0 and m.mean_coef[1, 1] == 0.0
    assert abs(m.mean_coef[2, 2] + 0.03) < 0.01 and abs(m.mean_coef[2, 1] + 0.2) < 0.05, m.mean_coef
    far = np.array([[20.0, 20.0, 20.0], [30.0, 30.0, 30.0]])
    mean = np.array([[prior_mean(m.mean_coef[i], f[i]) for i in range(3)] for f in far])
    assert np.all(mean[1, [0, 2]] < mean[0, [0, 2]])    # x, z: ever more opposing with speed
    free = train_gp_residual(v, a + NOISE * rng.standard_normal(v.shape),
                             FitSettings(n_dense=150, n_inducing=20, restarts=2, max_iter=100, signed_drag=False,
                                         output_scaling="none"))
    assert free.mean_coef[0, 2] > 0.005 and free.mean_coef[1, 1] > 0.1   # the ablation: unconstrained


def test_variance_small_near_data_and_prior_far_away(model):
    near = model.variance_batch(interior_grid(20))
    far = model.variance_batch(100 * model.lengthscale[None, :])
    assert np.all(near >= 0) and np.all(far >= 0)
    # (x is linear: the drag-shaped mean explains it all, sf2 falls to ~1e-14 and the variance
    # to rounding; hence the absolute floor)
    assert np.all(near.max(axis=0) < 0.05 * model.signal_var + 1e-12)
    assert np.allclose(far[0], model.signal_var, rtol=1e-6)
    for i in range(3):  # the dense GP's variance (rebuilt from the stored points) agrees in kind
        dv = model.dense_var(i, interior_grid(20)[:, i])
        assert np.all(dv >= 0) and dv.max() < 0.05 * model.signal_var[i] + 1e-12
    noisy = model.variance_batch(interior_grid(20), include_noise=True)
    assert np.allclose(noisy - near, model.noise_var)


def test_bin_medians_reject_label_outliers():
    x = np.repeat(np.arange(10.0), 11)
    y = np.zeros_like(x)
    y[::11] = 1e3  # one wild label per bin
    xm, ym, n = bin_medians(x, y, 10)
    assert np.allclose(xm, np.arange(10.0)) and np.allclose(ym, 0.0) and np.all(n == 11)


# ---- model files -------------------------------------------------------------------------------
def test_roundtrip(model, tmp_path):
    path = save_model(model, tmp_path / "m.npz")
    back = load_model(path)
    V = interior_grid(30)
    assert np.array_equal(back.predict_batch(V), model.predict_batch(V))
    assert np.array_equal(back.variance_batch(V), model.variance_batch(V))
    assert back.info.params == "test" and back.info.settings["n_dense"] == 150
    assert len(back.info.summary) == 3
    with np.load(path, allow_pickle=False) as z:  # plain data: loads without pickles
        assert set(z.files) >= {"format", "version", "metadata", "Z", "alpha"}


def _rewrite(src, dst, **changes):
    with np.load(src, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    data.update(changes)
    np.savez(dst, **data)
    return dst


def test_rejects_missing_and_garbage_files(tmp_path):
    with pytest.raises(GPModelError, match="does not exist.*quadgp train"):
        load_model(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    with pytest.raises(GPModelError, match="not a readable npz"):
        load_model(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", a=np.zeros(3))
    with pytest.raises(GPModelError, match="not a quadgp GP model"):
        load_model(tmp_path / "other.npz")


def test_rejects_truncated_and_bitflipped_files(model, tmp_path):
    path = save_model(model, tmp_path / "m.npz")
    raw = path.read_bytes()
    (tmp_path / "cut.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(GPModelError):
        load_model(tmp_path / "cut.npz")
    # flip a byte inside the stored alpha array (npz is an uncompressed zip: CRC catches it)
    with zipfile.ZipFile(path) as zf:
        info = zf.getinfo("alpha.npy")
    flipped = bytearray(raw)
    flipped[info.header_offset + 30 + len(info.filename) + info.extra.__len__() + 200] ^= 0xFF
    (tmp_path / "flip.npz").write_bytes(bytes(flipped))
    with pytest.raises(GPModelError):
        load_model(tmp_path / "flip.npz")


def test_rejects_edited_wrong_version_and_wrong_shape(model, tmp_path):
    path = save_model(model, tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as z:
        alpha = z["alpha"].copy()
        Z = z["Z"]
    alpha[0, 3] += 1e-3  # a plausible, silent edit: only the content hash can see it
    with pytest.raises(GPModelError, match="content hash"):
        load_model(_rewrite(path, tmp_path / "edit.npz", alpha=alpha))
    with pytest.raises(GPModelError, match="version 7.*reads version 3.*quadgp gp-default"):
        load_model(_rewrite(path, tmp_path / "v7.npz", version=np.array(7)))
    with pytest.raises(GPModelError, match="version 1 .*constant prior mean.*`quadgp gp-default`.*`quadgp train"):
        load_model(_rewrite(path, tmp_path / "v1.npz", version=np.array(1)))
    with pytest.raises(GPModelError, match="version 2 .*no rotor-speed output scaling.*`quadgp gp-default`"):
        load_model(_rewrite(path, tmp_path / "v2.npz", version=np.array(2)))
    with pytest.raises(GPModelError, match="output_scaling 'linear' missing or unknown"):
        load_model(_rewrite(path, tmp_path / "sc.npz", output_scaling=np.array("linear")))
    with pytest.raises(GPModelError, match="version -1"):
        load_model(_rewrite(path, tmp_path / "vs.npz", version=np.array("one")))
    with pytest.raises(GPModelError, match="'Z' has shape"):
        load_model(_rewrite(path, tmp_path / "shape.npz", Z=Z[:2]))
    with pytest.raises(GPModelError, match="missing arrays"):
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files if k != "A_chol"}
        np.savez(tmp_path / "miss.npz", **data)
        load_model(tmp_path / "miss.npz")


def test_rejects_consistent_file_whose_predictions_disagree(model, tmp_path):
    """A file that is internally consistent (hash recomputed) but whose checks disagree."""
    from models.gp import _content_hash

    path = save_model(model, tmp_path / "m.npz")
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    data["check_mean"] = data["check_mean"] + 10 * CHECK_TOL
    arrays = {k: v for k, v in data.items() if k not in ("format", "version", "metadata")}
    meta = json.loads(str(data["metadata"]))
    meta["content_sha256"] = _content_hash(arrays)
    data["metadata"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "bad.npz", **data)
    with pytest.raises(GPModelError, match="differ from the stored checks"):
        load_model(tmp_path / "bad.npz")


def test_implements_the_residual_model_protocol(model):
    from models.residual import ResidualModel

    assert isinstance(model, ResidualModel)
    assert model.variance_batch(np.zeros((4, 3))).shape == (4, 3)


def test_bench_command_reports_agreement(model, tmp_path, capsys):
    from tools.cli import main

    path = save_model(model, tmp_path / "m.npz")
    assert main(["bench", "gp", "--model", str(path), "--repeats", "1"]) == 0
    out = capsys.readouterr().out
    assert "max |casadi - batch|" in out and "DISAGREE" not in out


def test_shipped_model_loads_and_matches_its_checks():
    """The default model in models/data/ (regenerate: `quadgp gp-default`)."""
    from models.gp import default_model_path

    path = default_model_path()
    model = load_model(path)  # verifies the content hash and the stored checks
    with np.load(path, allow_pickle=False) as z:
        cv, ct, cm, cvar = z["check_v"], z["check_thrust"], z["check_mean"], z["check_var"]
    assert np.abs(model.predict_batch(cv, ct) - cm).max() <= CHECK_TOL
    assert np.abs(np.array([model.predict(v, t) for v, t in zip(cv, ct)]) - cm).max() <= CHECK_TOL
    sym, tsym = ca.SX.sym("v", 3), ca.SX.sym("T")
    f = ca.Function("f", [sym, tsym], [model.casadi(sym, tsym)])
    assert np.abs(np.array([np.array(f(v, t)).ravel() for v, t in zip(cv, ct)]) - cm).max() <= CHECK_TOL
    assert np.abs(model.variance_batch(cv, thrust=ct) - cvar).max() <= CHECK_TOL
    # the shipped form: rotor drag scales with rotor speed, s(T) from the hummingbird's thrusts
    from models.params import load_params
    p = load_params("hummingbird")
    assert model.output_scaling == "rotor_speed"
    assert model.thrust_scale.tolist() == pytest.approx([p.mass * p.gravity, p.max_collective_thrust])
    assert model.info.params == "hummingbird" and model.info.noise == "paper"
    assert model.info.n_samples >= 9000 and "gp-default" in model.info.notes
    # what it learned is rotor drag: along x and y it opposes the body velocity
    for i in (0, 1):
        v = np.zeros(3)
        v[i] = 3.0
        assert model.predict(v)[i] < model.predict(np.zeros(3))[i] < model.predict(-v)[i]
    # held-out flights: the bar with the paper's noise (>= 50 % of the label variance)
    (scores,) = model.info.evaluation.values()
    assert min(scores["estimate"][:2]) >= 0.5


def test_extrapolation_band_is_past_the_training_range_only():
    from tools.gp_extrapolation_cmd import band_mask

    v = np.array([-9.0, -7.3, -7.0, -6.5, 0.0, 5.0, 5.1, 6.0, 6.1])
    # training range [-6.5, 5.0], 20 %: (5.0, 6.0] and [-7.8, -6.5)
    assert band_mask(v, -6.5, 5.0, 0.2).tolist() == [False, True, True, False, False, False, True, True, False]


# --- the rotor-speed scaled residual d = s(T) g(v) (model file version 3) ----------------------
HOVER, TMAX = 6.0, 24.0      # a vehicle's collective hover and maximum thrust (N)


def _scaled_data(n=4000, seed=2):
    """Rotor drag as RotorS has it: proportional to rotor speed, s(T) = sqrt(T / hover), with the
    thrust varying independently of the velocity (so a GP of v alone cannot explain it)."""
    rng = np.random.default_rng(seed)
    v = rng.uniform(-6, 6, (n, 3))
    T = rng.uniform(0.4, 2.0, n) * HOVER
    return v, T, truth(v) * np.sqrt(T / HOVER)[:, None] + NOISE * rng.standard_normal(v.shape)


@pytest.fixture(scope="module")
def scaled():
    from dataclasses import replace
    v, T, a = _scaled_data()
    return train_gp_residual(v, a, replace(FAST, output_scaling="rotor_speed"), TrainInfo(params="test"),
                             thrust=T, thrust_scale=(HOVER, TMAX))


def test_scaled_model_learns_g_and_predicts_s_times_g(scaled):
    from dataclasses import replace
    v, T, a = _scaled_data(2000, seed=3)
    G = interior_grid()
    assert scaled.output_scaling == "rotor_speed" and scaled.thrust_scale.tolist() == [HOVER, TMAX]
    # without a thrust: g(v), the residual at hover rotor speed
    assert np.sqrt(np.mean((scaled.predict_batch(G) - truth(G)) ** 2, axis=0)).max() < 0.05
    Tg = np.linspace(0.5, 2.0, len(G)) * HOVER
    want = truth(G) * np.sqrt(Tg / HOVER)[:, None]
    assert np.sqrt(np.mean((scaled.predict_batch(G, Tg) - want) ** 2, axis=0)).max() < 0.06
    # on fresh data the scaled form explains more than the paper's g(v) trained on the same labels
    v0, T0, a0 = _scaled_data()
    plain = train_gp_residual(v0, a0, FAST)
    r2_scaled = explained_variance(scaled.predict_batch(v, T), a)
    r2_plain = explained_variance(plain.predict_batch(v, T), a)     # "none": the thrust is ignored
    assert np.all(r2_scaled > r2_plain + 0.02), (r2_scaled, r2_plain)
    assert np.array_equal(plain.predict_batch(v, T), plain.predict_batch(v))
    with pytest.raises(ValueError, match="needs the samples' thrust"):
        train_gp_residual(v0, a0, replace(FAST, output_scaling="rotor_speed"))


def test_scaled_model_clips_the_thrust_and_all_evaluators_agree(scaled):
    from models.gp import THRUST_FLOOR_RATIO, rotor_speed_factor
    V = interior_grid(25)
    T = np.linspace(-0.5, 1.3, 25) * TMAX                  # negative, inside, beyond the maximum
    s = rotor_speed_factor(T, HOVER, TMAX)
    assert s.min() == pytest.approx(np.sqrt(THRUST_FLOOR_RATIO)) and s.max() == pytest.approx(2.0)
    batch = scaled.predict_batch(V, T)
    assert np.allclose(batch, scaled.predict_batch(V) * s[:, None], rtol=0, atol=1e-12)
    one = np.array([scaled.predict(v, t) for v, t in zip(V, T)])
    vs, ts = ca.SX.sym("v", 3), ca.SX.sym("T")
    f = ca.Function("f", [vs, ts], [scaled.casadi(vs, ts)])
    sym = np.array([np.array(f(v, t)).ravel() for v, t in zip(V, T)])
    assert np.abs(one - batch).max() < 1e-12 and np.abs(sym - batch).max() < 1e-12
    # the Jacobian in T stays finite at and below zero thrust (gp-full's QP needs it)
    J = ca.Function("J", [vs, ts], [ca.jacobian(scaled.casadi(vs, ts), ts)])
    for t in (-1.0, 0.0, 1e-9, HOVER):
        assert np.all(np.isfinite(np.array(J(V[3], t))))
    var = scaled.variance_batch(V, thrust=T)
    assert np.allclose(var, scaled.variance_batch(V) * s[:, None] ** 2, rtol=0, atol=1e-15)


def test_scaled_model_roundtrip(scaled, tmp_path):
    back = load_model(save_model(scaled, tmp_path / "s.npz"))
    V, T = interior_grid(30), np.linspace(-1.0, 30.0, 30)
    assert back.output_scaling == "rotor_speed" and back.thrust_scale.tolist() == [HOVER, TMAX]
    assert np.array_equal(back.predict_batch(V, T), scaled.predict_batch(V, T))


def test_gp_default_prints_each_step_as_it_runs_it(tmp_path, capsys):
    """`quadgp gp-default --no-progress` says each step's command with the flag it adds, so the
    line can be run by hand; a failing step stops the recipe with its exit code."""
    from tools.cli import main
    rc = main(["gp-default", "-o", str(tmp_path / "m.npz"), "--workdir", str(tmp_path / "w"),
               "--params", str(tmp_path / "no_such_vehicle.toml"), "--no-progress"])
    out = capsys.readouterr().out
    first = next(line for line in out.splitlines() if line.startswith("$ quadgp collect"))
    assert rc != 0 and first.endswith("--no-progress"), out
    assert "the shipped model was not changed" in out and not (tmp_path / "m.npz").exists()
