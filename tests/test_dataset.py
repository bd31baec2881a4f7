"""Eq. (8) labels from consecutive states, the dataset file, and train/plot commands on it."""
import numpy as np
import pytest

from models import quaternion as quat
from models.dataset import (DatasetError, compute_labels, load_dataset, samples_from_log, save_dataset,
                            to_body)
from models.dynamics import Q, V, W, NominalModel, hover_state
from models.params import load_params

PARAMS = load_params("hummingbird")
NOM = NominalModel(PARAMS)
DRAG = np.array([-0.35, -0.25, -0.05])  # a known body-frame residual: linear drag, per axis


def residual(x):
    return DRAG * quat.rotate_inv(x[Q], x[V])


def fly(n=300, dt=0.02, seed=0, spin=True):
    """A wandering flight of the nominal model plus the known residual (the 'true' vehicle)."""
    rng = np.random.default_rng(seed)
    x = hover_state((0, 0, 2))
    x[V] = [3.0, -1.0, 0.5]
    x[Q] = quat.from_euler(0.15, -0.2, 0.4)
    xs, us = [], []
    for k in range(n):
        u = NOM.u_hover * (1 + 0.1 * rng.standard_normal(4)) if spin else NOM.u_hover * 1.02
        xs.append(x.copy())
        us.append(u)
        x = NOM.rk4(x, u, dt, residual(x))
        x[Q] = quat.normalize(x[Q])
    return np.arange(n) * dt, np.array(xs), np.array(us)


def test_to_body_matches_quaternion_module():
    rng = np.random.default_rng(0)
    q = np.array([quat.normalize(rng.standard_normal(4)) for _ in range(20)])
    v = rng.standard_normal((20, 3))
    expect = np.array([quat.rotate_inv(qi, vi) for qi, vi in zip(q, v)])
    assert np.allclose(to_body(q, v), expect, atol=1e-12)


def test_labels_recover_the_known_residual_exactly_without_rotation():
    t, x, u = fly(100, spin=False)
    assert np.allclose(x[:, W], 0)  # equal thrusts: the body rates stay zero
    lab = compute_labels(NOM, x[:-1], x[1:], u[:-1], np.diff(t))
    assert np.allclose(lab.label, residual_batch(x[:-1]), atol=1e-9)


def test_labels_recover_the_known_residual_while_rotating():
    t, x, u = fly(300)
    lab = compute_labels(NOM, x[:-1], x[1:], u[:-1], np.diff(t))
    truth = residual_batch(x[:-1])
    # d is applied as R(q(t)) d over the step, the label rotates with q_k: they differ by about
    # |d| * (rotation angle over the step) / 2; allow twice that
    angle = 0.02 * np.maximum(np.linalg.norm(x[:-1, W], axis=1), np.linalg.norm(x[1:, W], axis=1))
    assert angle.max() > 0.01  # the test flight really rotates
    err = np.linalg.norm(lab.label - truth, axis=1)
    assert np.all(err <= np.linalg.norm(truth, axis=1) * angle + 1e-9)
    assert np.allclose(lab.v_body, to_body(x[:-1, Q], x[:-1, V]))


def residual_batch(x):
    return np.array([residual(xi) for xi in x])


def test_samples_from_log_drops_gaps_and_invalid_steps():
    t, x, u = fly(60)
    t = t.copy()
    t[30:] += 0.5  # a gap between steps 29 and 30
    valid = np.ones(60, bool)
    valid[10] = False  # samples 9->10 and 10->11 must go
    ds = samples_from_log(NOM, t, x, u, x_true=x, valid=valid, flight=3)
    kept = {int(np.flatnonzero(t == tk)[0]) for tk in ds.t}
    assert 9 not in kept and 10 not in kept and 29 not in kept and 59 not in kept
    assert len(ds) == 59 - 3
    assert np.all(ds.flight == 3)
    assert np.allclose(ds.est.label, ds.truth.label)
    with pytest.raises(ValueError, match="shapes"):
        samples_from_log(NOM, t, x[:, :12], u)


def test_file_roundtrip_and_errors(tmp_path):
    t, x, u = fly(50)
    rng = np.random.default_rng(5)
    noisy = x + 1e-3 * rng.standard_normal(x.shape)
    ds = samples_from_log(NOM, t, noisy, u, x_true=x)
    ds.metadata = {"params": "hummingbird", "noise": "test"}
    path = save_dataset(ds, tmp_path / "d.npz")
    back = load_dataset(path)
    assert len(back) == len(ds) and back.metadata["params"] == "hummingbird"
    assert "convention" in back.metadata
    assert np.array_equal(back.label, ds.label) and np.array_equal(back.truth.label, ds.truth.label)
    with pytest.raises(DatasetError, match="does not exist"):
        load_dataset(tmp_path / "none.npz")
    (tmp_path / "bad.npz").write_bytes(path.read_bytes()[:100])
    with pytest.raises(DatasetError, match="not a readable npz"):
        load_dataset(tmp_path / "bad.npz")
    with np.load(path, allow_pickle=False) as z:
        data = {k: z[k] for k in z.files}
    data["label"] = data["label"][:, :2]
    np.savez(tmp_path / "shape.npz", **data)
    with pytest.raises(DatasetError, match="'label' has shape"):
        load_dataset(tmp_path / "shape.npz")
    np.savez(tmp_path / "v2.npz", **(data | {"label": back.label, "version": np.array(2)}))
    with pytest.raises(DatasetError, match="version 2"):
        load_dataset(tmp_path / "v2.npz")


def test_train_and_plot_commands_recover_the_drag(tmp_path, capsys):
    """End to end: flights of a vehicle with known drag -> file -> `quadgp train` -> `plot gp`."""
    from models.dataset import concatenate
    from models.gp import load_model
    from tools.cli import main

    parts = []
    for s in range(4):
        t, x, u = fly(400, seed=s)
        parts.append(samples_from_log(NOM, t, x, u, x_true=x, flight=s))
    ds = concatenate(parts, {"params": "hummingbird", "noise": "none"})
    path = save_dataset(ds, tmp_path / "d.npz")
    out = tmp_path / "m.npz"
    rc = main(["train", str(path), "-o", str(out), "--n-dense", "100", "--restarts", "1", "--holdout", "3"])
    assert rc == 0
    assert "GP axes" in capsys.readouterr().err           # a progress bar by default
    model = load_model(out)
    assert model.info.params == "hummingbird" and len(model.info.dataset_sha256) == 64
    # the default form scales by rotor speed, s(T) from the data's parameter set; the paper's on request
    p = load_params("hummingbird")
    assert model.output_scaling == "rotor_speed"
    assert model.thrust_scale.tolist() == pytest.approx([p.mass * p.gravity, p.max_collective_thrust])
    plain = tmp_path / "plain.npz"
    assert main(["train", str(path), "-o", str(plain), "--n-dense", "100", "--restarts", "1",
                 "--output-scaling", "none", "--no-progress"]) == 0
    assert "GP axes" not in capsys.readouterr().err       # and none when asked (logs, `results --no-progress`)
    assert load_model(plain).output_scaling == "none"
    r2 = model.info.evaluation["held-out flights 3"]["truth"]  # the held-out score is stored
    assert len(r2) == 3 and min(r2) > 0.9
    held = ds.select(ds.flight == 3)
    pred = model.predict_batch(held.v_body, held.u.sum(axis=1))   # the shipped form scales by s(T)
    assert np.abs(pred - held.label).max() < 0.05 * np.abs(held.label).max() + 0.02
    png = tmp_path / "fig4.png"
    assert main(["plot", "gp", str(out), str(path), "-o", str(png)]) == 0
    assert png.stat().st_size > 10_000
    assert main(["plot", "gp", str(out), "-o", str(tmp_path / "own.png")]) == 0  # from the model alone


def test_flight_log_adapter_selects_tracking_steps_and_matches_truth():
    from tools.gp_data import dataset_from_logs

    t, x, u = fly(40, spin=False)  # equal thrusts: the equal split of the collective is exact
    n = len(t)
    flog = {"t": t, "x_est": x, "cmd_thrust": u.sum(axis=1), "cmd_rates": np.zeros((n, 3)),
            "phase": np.full(n, 2, np.int8), "cmd_ok": np.ones(n, bool), "fallback": np.zeros(n, np.int32),
            "meta": {"phases": {"ground": 0, "takeoff": 1, "track": 2, "hold": 3, "land": 4}}}
    flog["phase"][:5] = 1          # take-off: not used
    flog["cmd_ok"][20] = False     # a failed solve
    flog["fallback"][30] = 1       # a step on the shifted old solution
    fine = np.arange(0, t[-1] + 0.02, 0.001)  # a 1 kHz truth log, states held between steps
    truth = {"t": fine, "x": x[np.minimum(np.round(fine / 0.02).astype(int), n - 1)]}
    ds = dataset_from_logs(NOM, flog, truth, flight=2)
    steps = {int(np.flatnonzero(t == tk)[0]) for tk in ds.t}
    assert not steps & {0, 1, 2, 3, 4, 19, 20, 29, 30, n - 1}
    assert len(steps) == n - 1 - 5 - 4
    assert np.allclose(ds.truth.label, ds.est.label, atol=1e-9)
    assert np.allclose(ds.est.label, residual_batch(ds.est.x), atol=1e-9)
    with pytest.raises(ValueError, match="does not cover"):
        dataset_from_logs(NOM, flog, {"t": fine[:500], "x": truth["x"][:500]})


def test_collect_plan_parsing():
    from tools.collect_cmd import parse_plan

    plan = parse_plan("lemniscate, random:6, lemniscate:8", random_speed=10.0)
    assert [(p.kind, p.speed) for p in plan] == [("lemniscate", 11.24), ("random", 6.0), ("lemniscate", 8.0)]
    for bad in ("", "circle", "random:fast", "lemniscate:-1"):
        with pytest.raises(ValueError):
            parse_plan(bad, 10.0)


def test_collect_flies_the_real_processes(tmp_path):
    """One short random flight through `python -m sitl` + `python -m offboard` (lockstep)."""
    from tools.cli import main

    out = tmp_path / "d.npz"
    rc = main(["collect", "-o", str(out), "--plan", "random:6", "--random-waypoints", "3", "--samples", "50",
               "--max-flights", "1", "--noise", "off", "--seed", "3", "--timeout", "240"])
    assert rc == 0
    ds = load_dataset(out)
    assert len(ds) > 50 and ds.truth is not None
    assert np.allclose(ds.dt, 0.02, atol=1e-6)
    assert ds.metadata["noise"] == "off" and ds.metadata["flights"][0]["kind"] == "random"
    assert np.abs(ds.truth.v_body[:, :2]).max() > 1.5  # the vehicle really flew
    # without noise the filtered estimate stays close to the truth (one control step of
    # acceleration is ~0.1 m/s, so a flight log matched to the truth one step apart fails this),
    # and the labels from it follow the truth labels (its attitude lags a little: the filter
    # blends the measured attitude in gradually)
    assert np.abs(ds.est.v_body - ds.truth.v_body).max() < 0.05
    for i in range(3):
        assert np.corrcoef(ds.est.label[:, i], ds.truth.label[:, i])[0, 1] > 0.8


def test_collect_in_process_backend(tmp_path, capsys):
    """--backend harness: the same simulator, filter and MPC in one process, same file format."""
    from tools.cli import main

    out = tmp_path / "h.npz"
    rc = main(["collect", "-o", str(out), "--backend", "harness", "--plan", "lemniscate:4", "--laps-at-peak", "0.5",
               "--samples", "50", "--max-flights", "1", "--noise", "off", "--seed", "2", "--no-progress"])
    assert rc == 0
    assert "samples:" not in capsys.readouterr().err     # --no-progress: no bar
    ds = load_dataset(out)
    assert ds.metadata["backend"] == "harness" and len(ds) > 200
    assert np.abs(ds.truth.v_body[:, :2]).max() > 2.0
    assert np.abs(ds.est.v_body - ds.truth.v_body).max() < 0.05
    for i in range(2):
        assert np.corrcoef(ds.est.label[:, i], ds.truth.label[:, i])[0, 1] > 0.8


def test_collect_workers_give_the_same_data_set(tmp_path):
    """--workers 2 flies two flights at once; each lockstep flight is a function of its seed, so the
    data set is the serial one, and a flight still in the air when --samples was reached is dropped."""
    from tools.cli import main

    def collect(name, workers, samples, flights):
        out = tmp_path / f"{name}.npz"
        assert main(["collect", "-o", str(out), "--plan", "random:6", "--random-waypoints", "2", "--samples",
                     str(samples), "--max-flights", str(flights), "--seed", "5", "--workers", str(workers),
                     "--timeout", "240", "--no-progress"]) == 0
        return load_dataset(out)

    serial, parallel = collect("serial", 1, 10**6, 2), collect("parallel", 2, 10**6, 2)
    assert [f["seed"] for f in parallel.metadata["flights"]] == [5, 6]
    for name in ("v_body", "label"):
        assert np.array_equal(getattr(serial.est, name), getattr(parallel.est, name))
        assert np.array_equal(getattr(serial.truth, name), getattr(parallel.truth, name))
    first = collect("first", 2, 50, 3)                  # flight 1 flew beside flight 0 and was dropped
    assert [f["seed"] for f in first.metadata["flights"]] == [5]
    n0 = serial.metadata["flights"][0]["samples"]
    assert len(first) == n0 and np.array_equal(first.est.label, serial.est.label[:n0])
