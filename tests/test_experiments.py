"""The experiment layer: specs, metrics, executors (local pool and Ray), aggregation, commands."""
from __future__ import annotations

import json
from pathlib import Path
import math

import numpy as np
import pytest

from tools import experiments as ex
from tools.evaluation import EvaluationError
from tools.cli import main


# ----------------------------------------------------------------------------- metrics
def test_tracking_errors_true_rms_and_mean_euclidean():
    p_ref = np.zeros((4, 3))
    p = np.array([[0.3, 0.4, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    e = ex.tracking_errors(p, p_ref)
    # |e| = 0.5, 0, 1, 0
    assert e["mean"] == pytest.approx(1.5 / 4)
    assert e["rms"] == pytest.approx(math.sqrt((0.25 + 1.0) / 4))
    assert e["rms"] >= e["mean"]
    assert e["max"] == pytest.approx(1.0)
    assert e["mean_xy"] == pytest.approx(0.5 / 4)


def test_tracking_errors_rejects_bad_shapes():
    with pytest.raises(EvaluationError, match=r"\(n,3\)"):
        ex.tracking_errors(np.zeros((3, 2)), np.zeros((3, 2)))


def test_spec_validates_with_a_clear_message():
    with pytest.raises(ex.ExperimentError, match="gp-ref"):
        ex.FlightSpec(controller="gp", max_speed=5.0)
    with pytest.raises(ex.ExperimentError, match="noise"):
        ex.FlightSpec(controller="nominal", max_speed=5.0, noise="loud")


def test_failed_flight_is_reported_not_raised(monkeypatch):
    def crashing(spec):
        raise RuntimeError("no_such_flight")
    monkeypatch.setitem(ex.BACKENDS, "harness", crashing)
    res = ex.run_flight(ex.FlightSpec(controller="nominal", max_speed=3.0, backend="harness"))
    assert not res.ok and "no_such_flight" in res.error
    assert math.isnan(res.rms_error)


# ----------------------------------------------------------------------------- aggregation
def _synthetic_grid(seeds=(0, 1, 2), speeds=(2.0, 8.0)):
    return ex.specs_grid(ex.CONTROLLERS, speeds, ["paper"], seeds, backend="synthetic")


def test_aggregate_spread_over_seeds():
    results = ex.run_flights(_synthetic_grid(), progress=False)
    groups = ex.aggregate(results)
    assert len(groups) == 3 * 2
    g = groups[("gp-ref", 8.0, "paper")]
    assert g.seeds == [0, 1, 2] and g.n_failed == 0
    vals = [r.rms_error for r in results if ex.group_key(r.spec) == ("gp-ref", 8.0, "paper")]
    assert g.stats["rms_error"].mean == pytest.approx(np.mean(vals))
    assert g.stats["rms_error"].std == pytest.approx(np.std(vals, ddof=1))
    assert g.pooled_solve_time["median"] > 0
    red = ex.paired_reduction(results, "gp-ref", "paper", 8.0)
    assert red.n == 3


# ----------------------------------------------------------------------------- executors
def test_local_pool_matches_serial_in_order():
    specs = _synthetic_grid(seeds=(0, 1), speeds=(3.0,))
    serial = ex.run_flights(specs, workers=1, progress=False)
    pooled = ex.run_flights(specs, workers=2, progress=False)
    assert [r.spec for r in pooled] == specs
    assert [r.numbers() for r in pooled] == [r.numbers() for r in serial]


NUMBER_FIELDS = ("rms_error", "mean_error", "max_error", "rms_error_xy", "mean_error_xy", "peak_speed",
                 "n_steps", "solver_failures")


def _sweep_json(capsys, executor: str, backend: str, extra: list[str]) -> list[dict]:
    rc = main(["sweep", "--backend", backend, "--executor", executor, "--workers", "2", "--no-progress",
               "--json", "--plot", "", *extra])
    flights = json.loads(capsys.readouterr().out)["flights"]
    assert rc == 0, [f["error"] for f in flights if f["error"]]
    return flights


def test_sweep_ray_executor_equals_local_synthetic(capsys):
    """`quadgp sweep --executor ray` on a local 2-CPU Ray instance = the local pool, same seeds."""
    pytest.importorskip("ray", reason="Ray is not installed: pip install -e '.[ray]' (it is in the dev extra)")
    extra = ["--speeds", "2,5", "--seeds", "2"]
    local = _sweep_json(capsys, "local", "synthetic", extra)
    on_ray = _sweep_json(capsys, "ray", "synthetic", extra)
    assert len(local) == len(on_ray) == 2 * 2 * 3
    assert [f["spec"] for f in on_ray] == [f["spec"] for f in local]
    assert [[f[k] for k in NUMBER_FIELDS] for f in on_ray] == [[f[k] for k in NUMBER_FIELDS] for f in local]
    assert all(f["worker"] and f["worker"] != local[0]["worker"] for f in on_ray)


# ----------------------------------------------------------------------------- commands
def test_table_command_synthetic_markdown_and_json(capsys):
    assert main(["table", "--backend", "synthetic", "--seeds", "2", "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "SYNTHETIC" in out and "127.7" in out and "GPy-MPC" in out and "mean Eucl." in out
    assert main(["table", "--backend", "synthetic", "--seeds", "2", "--no-progress", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    # noise off: one flight per controller (the seed enters nothing); the paper's noise: 2 seeds
    assert data["seeds"] == [0, 1] and len(data["flights"]) == 3 + 2 * 3
    assert {c["name"] for c in data["checks"]} and "gp-ref" in data["timing_s"]


def test_sweep_command_writes_png(tmp_path, capsys):
    png = tmp_path / "fig5.png"
    assert main(["sweep", "--backend", "synthetic", "--speeds", "2,6", "--workers", "1",
                 "--no-progress", "--plot", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "peak reached" in capsys.readouterr().out


def test_sweep_rejects_bad_speeds(capsys):
    assert main(["sweep", "--backend", "synthetic", "--speeds", "0,3", "--no-progress"]) == 2
    assert "positive" in capsys.readouterr().err


def test_results_command_writes_page_and_figures(tmp_path):
    out = tmp_path / "docs"
    assert main(["results", "--backend", "synthetic", "--out-dir", str(out), "--seeds", "2", "--sweep-seeds", "1",
                 "--speeds", "2,8", "--workers", "1", "--no-progress"]) == 0
    text = (out / "results.md").read_text()
    for needle in ("quadgp results", "## Table I", "Fig. 5", "cores", "python", "SYNTHETIC"):
        assert needle in text
    for png in ("fig5_sweep.png", "flight.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    flights = json.loads((out / "results_table.json").read_text())
    assert len(flights) == 3 + 2 * 3 and flights[0]["solve_times"]   # noise off: one flight per controller


# ----------------------------------------------------------------------------- real flights (harness)
def _harness_available() -> bool:
    try:
        import offboard.mpc  # noqa: F401
        import tools.harness  # noqa: F401
    except ImportError:
        return False
    return True


@pytest.mark.skipif(not _harness_available(), reason="needs tools/harness.py and offboard/mpc.py")
def test_sweep_ray_executor_equals_local_harness_flights(capsys):
    """The issue's test: a tiny `quadgp sweep --executor ray` (local Ray, 2 workers) of real closed-loop
    flights (in-process harness backend: SITL physics + MPC, paper's noise) gives the same numbers as
    the local process pool for the same seeds. gp-ref uses the analytic drag law as its residual here,
    so the test does not depend on a trained GP file."""
    pytest.importorskip("ray", reason="Ray is not installed: pip install -e '.[ray]' (it is in the dev extra)")
    extra = ["--speeds", "2,3", "--seeds", "1", "--seed-base", "7", "--controllers", "nominal,gp-ref",
             "--model", "analytic"]
    local = _sweep_json(capsys, "local", "harness", extra)
    on_ray = _sweep_json(capsys, "ray", "harness", extra)
    assert len(local) == 4
    assert [[f[k] for k in NUMBER_FIELDS] for f in on_ray] == [[f[k] for k in NUMBER_FIELDS] for f in local]
    for f in local:
        assert f["n_steps"] > 100 and f["solver_failures"] == 0
        assert 0.0 < f["mean_error"] <= f["rms_error"] < 0.2          # it tracked, with a real error
        assert f["peak_speed"] > 0.9 * f["spec"]["max_speed"]           # it really flew the speed


def test_table_through_real_processes_same_numbers_on_ray(capsys):
    """`quadgp table` flies real SITL + offboard processes; one lockstep flight run by the local
    executor and again as a Ray task gives the same numbers (the determinism the executors rely on)."""
    pytest.importorskip("ray", reason="Ray is not installed: pip install -e '.[ray]' (it is in the dev extra)")
    argv = ["table", "--backend", "processes", "--controllers", "nominal", "--noise", "paper", "--seeds", "1",
            "--max-speed", "3", "--no-progress", "--json"]
    runs = []
    for executor in ("local", "ray"):
        rc = main(argv + ["--executor", executor])
        data = json.loads(capsys.readouterr().out)
        assert rc == 0, [f["error"] for f in data["flights"]]
        runs.append(data["flights"][0])
    local, on_ray = runs
    # the same code flew both (a tree that changed between them is a different flight), in both processes
    assert local["extra"]["code"] == on_ray["extra"]["code"]
    assert local["extra"]["code"]["offboard"] == local["extra"]["code"]["sitl"]
    # a SITL that gave up waiting for its partner ran part of the flight in real time: say so first
    assert (local["extra"]["lockstep_fallbacks"], on_ray["extra"]["lockstep_fallbacks"]) == (0, 0)
    assert local["n_steps"] > 500 and local["solver_failures"] == 0
    assert 0.0 < local["mean_error"] <= local["rms_error"] < 0.2
    assert local["peak_speed"] > 2.7
    assert local["solve_time_median"] > 0
    for k in ("rms_error", "mean_error", "max_error", "peak_speed"):
        assert on_ray[k] == pytest.approx(local[k], rel=0.02), k
    assert abs(on_ray["n_steps"] - local["n_steps"]) <= 2
    # lockstep: the same spec gives bit-identical numbers whichever executor runs it (before the
    # offboard keep-alives repeated the last acked time, the arming instant depended on how long the
    # MPC build took in wall time and shifted by a 20 ms step between runs)
    assert [local[k] for k in NUMBER_FIELDS] == [on_ray[k] for k in NUMBER_FIELDS]

def test_results_page_describes_the_reference_each_backend_flies():
    """processes flights track the lemniscate *mission* as the offboard process rebuilds it, the
    harness the parametric curve: the page must say which, with that reference's own peak."""
    from tools.results_cmd import reference_note
    proc, harn = reference_note("hummingbird", 6.0, "processes"), reference_note("hummingbird", 6.0, "harness")
    assert "mission of" in proc and "flown_reference" in proc
    assert "parametric" in harn and "mission" not in harn
    peak = float(proc.split("its peak speed ")[1].split(" m/s")[0])
    assert 5.8 <= peak <= 6.0 and "its peak speed 6.00 m/s" in harn


def test_table_flies_a_settings_file(tmp_path, capsys):
    """--settings reaches every flight's MPC (harness: another rate_lead changes the result) and a
    broken file is refused before any flight."""
    base = ["table", "--backend", "harness", "--max-speed", "3", "--seeds", "1", "--noise", "off",
            "--controllers", "nominal", "--no-progress", "--json"]
    default = (Path(__file__).resolve().parents[1] / "offboard" / "settings" / "default.toml").read_text()
    node1 = tmp_path / "node1.toml"
    node1.write_text(default.replace("rate_lead = 0.045", "rate_lead = 0.1"))
    assert "rate_lead = 0.1" in node1.read_text()
    rms = []
    for extra in ([], ["--settings", str(node1)]):
        assert main(base + extra) == 0
        rms.append(json.loads(capsys.readouterr().out)["flights"][0]["rms_error"])
    assert rms[0] != rms[1]
    bad = tmp_path / "bad.toml"
    bad.write_text("[mpc]\nrate_lead = 5.0\n")
    assert main(base + ["--settings", str(bad)]) != 0
    assert "rate_lead" in capsys.readouterr().err


def test_grid_flies_a_flight_the_seed_does_not_enter_once():
    specs = ex.specs_grid(["nominal", "gp-ref"], [3.0], ["off", "paper"], [4, 5, 6], backend="synthetic")
    off = [s for s in specs if s.noise == "off"]
    assert [(s.controller, s.seed) for s in off] == [("nominal", 4), ("gp-ref", 4)]
    assert len([s for s in specs if s.noise == "paper"]) == 6
    # the controllers' order alternates from group to group (groups 3, 4, 5: reversed, given, reversed)
    paper = [(s.controller, s.seed) for s in specs if s.noise == "paper"]
    assert paper == [("gp-ref", 4), ("nominal", 4), ("nominal", 5), ("gp-ref", 5), ("gp-ref", 6), ("nominal", 6)]
    gusty = ex.specs_grid(["nominal"], [3.0], ["off"], [0, 1], backend="synthetic", wind=(3.0, 0.0, 0.0), gusts=1.0)
    assert [s.seed for s in gusty] == [0, 1]          # the gusts are drawn from the seed


@pytest.mark.skipif(not _harness_available(), reason="needs tools/harness.py and offboard/mpc.py")
def test_without_noise_or_gusts_the_seed_changes_nothing():
    """The premise of flying a noise-free flight once: two seeds give the same flight, bit for bit
    (in-process harness: the same SITL physics, sensors and MPC as the processes)."""
    a, b = (ex.run_flight(ex.FlightSpec(controller="nominal", max_speed=2.0, noise="off", seed=s, backend="harness"))
            for s in (0, 9))
    assert a.ok and b.ok and a.n_steps > 100
    assert [getattr(a, k) for k in NUMBER_FIELDS] == [getattr(b, k) for k in NUMBER_FIELDS]
    c = ex.run_flight(ex.FlightSpec(controller="nominal", max_speed=2.0, noise="paper", seed=9, backend="harness"))
    assert c.rms_error != a.rms_error                  # and with noise it does (the test can fail)


@pytest.mark.skipif(not _harness_available(), reason="needs tools/harness.py and offboard/mpc.py")
def test_serial_harness_flights_of_one_seed_fly_side_by_side_as_the_same_flights(tmp_path):
    """The serial executor flies a seed's calm harness controllers one step of each in turn (their
    solve times under the same load); each flight is still fly_harness's, bit for bit. A windy or
    processes spec flies alone, and a controller whose model is missing fails alone."""
    specs = ex.specs_grid(["nominal", "gp-ref"], [3.0], ["paper"], [4], backend="harness", model="analytic")
    windy = ex.FlightSpec("nominal", 3.0, "paper", 4, backend="harness", wind=(1.0, 0.0, 0.0))
    assert ex.side_by_side(specs + [windy]) == [[0, 1], [2]]
    assert ex.side_by_side([ex.replace(s, backend="processes") for s in specs]) == [[0], [1]]
    together = ex.run_flights(specs, workers=1, progress=False)
    alone = [ex.run_flight(s) for s in specs]
    assert [r.numbers() for r in together] == [r.numbers() for r in alone]
    assert all(r.ok and len(r.solve_times) == r.n_steps > 100 for r in together)
    missing = ex.replace(specs[1], model=str(tmp_path / "no_such_model.npz"))
    res = ex.fly_harness_side_by_side([specs[0], missing])
    assert res[0].ok and res[0].numbers() == alone[0].numbers()
    assert not res[1].ok and "no_such_model" in res[1].error
