"""The results page's sections (tools.results_sections), the GP trained on a flight's own truth
(tools.truth_gp, `quadgp table --gp-train`) and the refusal of another vehicle's model."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from tools import experiments as ex
from tools import results_sections as rs
from tools import table_cmd, truth_gp
from tools.cli import main


# ----------------------------------------------------------------------------- choosing sections
def test_sections_default_all_in_page_order_and_skip_removes():
    assert rs.choose("all", "") == rs.SECTIONS
    assert rs.choose("all", "rotorpy,wind") == ("table", "fig4", "fig5", "flight")
    assert rs.choose("wind,table", "") == ("table", "wind")       # page order, not the order given


def test_sections_refuse_unknown_names_and_a_flight_plot_without_its_table():
    with pytest.raises(rs.SectionError, match="unknown section"):
        rs.choose("all", "rotorpi")
    with pytest.raises(rs.SectionError, match="draws the flights of 'table'"):
        rs.choose("flight,wind", "")
    with pytest.raises(rs.SectionError, match="no section"):
        rs.choose("wind", "wind")


def test_timer_times_each_section_and_the_page_names_the_skipped():
    t = rs.Timer()
    with t.section("wind"):
        sum(range(10_000))
    with pytest.raises(KeyError), t.section("table"):   # a failing section is still timed
        raise KeyError("x")
    assert set(t.wall) == {"wind", "table"} and all(v >= 0 for v in t.wall.values())
    text = "\n".join(t.markdown(("table", "wind")))
    assert "wind row" in text and "skipped (`--skip rotorpy`)" in text and "skipped (`--skip fig5`)" in text


def test_results_skip_leaves_the_section_out_and_says_so(tmp_path):
    out = tmp_path / "docs"
    assert main(["results", "--backend", "synthetic", "--out-dir", str(out), "--seeds", "1", "--sweep-seeds", "1",
                 "--speeds", "2", "--no-progress", "--skip", "rotorpy,fig5"]) == 0
    text = (out / "results.md").read_text()
    assert "## Wall time per section" in text and "## In wind" in text and "What each part of the stack" in text
    rotorpy = text.split("## Table I on rotorpy's truth")[1].split("##")[0]
    assert "Not run in this generation" in rotorpy and "|" not in rotorpy
    assert not (out / "results_rotorpy.json").exists() and not (out / "fig5_sweep.png").exists()
    times = json.loads((out / "results_sections.json").read_text())
    assert "rotorpy" not in times["wall_s"] and "wind" in times["wall_s"] and "table" in times["wall_s"]
    assert main(["results", "--backend", "synthetic", "--out-dir", str(out), "--skip", "table"]) == 2


# ----------------------------------------------------------------------------- the wind row
def test_offset_free_settings_differ_from_the_default_in_that_key_only(tmp_path):
    from offboard.mpc import MPCSettings
    path = rs.offset_free_settings(tmp_path / "of.toml")
    on, off = MPCSettings.load(path), MPCSettings.load()
    assert on.offset_free and not off.offset_free
    assert {k: v for k, v in vars(on).items() if k != "offset_free"} == \
           {k: v for k, v in vars(off).items() if k != "offset_free"}


def _result(controller: str, windy: bool, offset_free: bool, rms: float) -> ex.FlightResult:
    spec = ex.FlightSpec(controller, rs.WIND_SPEED, "paper", 0, wind=rs.WIND if windy else None,
                         gusts=rs.GUSTS if windy else 0.0, backend="synthetic",
                         options=ex.make_options(settings="/x/of.toml" if offset_free else None))
    return ex.FlightResult(spec=spec, rms_error=rms)


def test_wind_row_checks_the_issue_claims_on_its_own_numbers():
    res = [_result("gp-ref", False, False, 0.020), _result("gp-ref", True, False, 0.060),
           _result("gp-ref", False, True, 0.017), _result("gp-ref", True, True, 0.0221),
           _result("nominal", False, False, 0.092), _result("nominal", True, False, 0.138),
           _result("nominal", False, True, 0.029), _result("nominal", True, True, 0.125)]
    row = rs.WindRow(res)
    assert row.rms_mm("gp-ref", rs.SETTINGS_OFFSET_FREE, True) == pytest.approx(22.1)
    passed = [ok for ok, _ in row.checks()]
    assert passed == [False, True, False]          # 3.0x; 1.30x; nominal 125 mm is not below 124
    text = "\n".join(row.markdown())
    assert "| gp-ref | offset-free | 17.0 | 22.1 | 1.30 x |" in text


def test_wind_specs_fly_both_settings_calm_and_windy():
    specs = rs.wind_specs("m.npz", "harness", [0], Path("/s.toml"))
    assert len(specs) == 2 * 2 * len(rs.WIND_CONTROLLERS)
    assert {(s.windy, bool(s.option_dict.get("settings"))) for s in specs} == \
           {(False, False), (True, False), (False, True), (True, True)}
    assert all(s.max_speed == 8.0 and s.noise == "paper" and s.model == "m.npz" for s in specs)


# ----------------------------------------------------------------------------- a GP for the vehicle flown
def _table_args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    table_cmd.configure(p)
    return p.parse_args(list(argv))


def test_another_vehicles_model_is_refused_before_any_flight():
    from models.gp import default_model_path
    args = _table_args("--fdm", "rotorpy", "--backend", "harness", "--model", str(default_model_path()))
    with pytest.raises(ex.ExperimentError, match="trained for the 'hummingbird' parameter set"):
        table_cmd.settle_model(args)


def test_never_training_refuses_the_shipped_model_of_another_vehicle():
    args = _table_args("--fdm", "rotorpy", "--backend", "harness", "--gp-train", "never")
    with pytest.raises(ex.ExperimentError, match="not for 'rotorpy_hummingbird'"):
        table_cmd.settle_model(args)


def test_auto_trains_only_when_the_shipped_model_is_another_vehicles(monkeypatch, tmp_path):
    calls = []

    def fake_train(workdir, fdm, params, noise, backend, samples, plan=None, seed=0, reuse=False, progress=True):
        calls.append((fdm, params, noise, backend, samples, plan))
        return truth_gp.TruthGP(workdir / "model.npz", workdir / "train.npz", ("quadgp collect ...",))

    monkeypatch.setattr(truth_gp, "train_on_truth", fake_train)
    native = _table_args("--backend", "harness")
    assert "shipped" in table_cmd.settle_model(native) and native.model is None and not calls
    nominal_only = _table_args("--fdm", "rotorpy", "--backend", "harness", "--controllers", "nominal")
    assert table_cmd.settle_model(nominal_only) == "no GP flights" and not calls
    rp = _table_args("--fdm", "rotorpy", "--backend", "harness", "--gp-workdir", str(tmp_path))
    how = table_cmd.settle_model(rp)
    assert calls == [("rotorpy", "rotorpy_hummingbird", "paper", "harness", 10_000, table_cmd.ROTORPY_PLAN)]
    assert rp.model == str(tmp_path / "model.npz") and "in this run" in how
    always = _table_args("--backend", "harness", "--gp-train", "always", "--gp-workdir", str(tmp_path))
    table_cmd.settle_model(always)
    assert calls[-1][:2] == ("native", "hummingbird") and calls[-1][5] is None


def test_collect_argv_is_the_collect_command_a_user_would_type():
    argv = truth_gp.collect_argv(Path("d.npz"), "rotorpy", "rotorpy_hummingbird",
                                 "paper", "processes", 500, "lemniscate:5", 3)
    p = argparse.ArgumentParser()
    from tools import collect_cmd
    collect_cmd.configure(p)
    a = p.parse_args(argv[1:])
    assert (a.fdm, a.params, a.noise, a.backend, a.samples, a.plan, a.seed) == \
           ("rotorpy", "rotorpy_hummingbird", "paper", "processes", 500, "lemniscate:5", 3)


def test_a_processes_flight_that_ended_early_is_a_failed_flight(monkeypatch):
    """exit 5 ("did not track": HOLD, LAND) leaves errors over a cut window: never a good flight."""
    import numpy as np

    from tools import fly_cmd

    class Ev:
        t, p, p_ref, v = np.arange(3.0), np.zeros((3, 3)), np.zeros((3, 3)), np.ones((3, 3))
        solve_times, solver_failures = [1e-3] * 3, 0

    def fake(setup, code=5):
        return Ev(), {"offboard_exit_code": code, "crash": False, "step_time_ms": {"median": 1.0, "p95": 1.0},
                      "lockstep_fallbacks": 0, "code": {"offboard": "0" * 16, "sitl": "0" * 16},
                      "events": ["flight ended early: did not track: 4 estimator restarts"]}

    monkeypatch.setattr(fly_cmd, "fly_evaluated", fake)
    bad = ex.run_flight(ex.FlightSpec("nominal", 3.0, backend="processes"))
    assert not bad.ok and "exit code 5" in bad.error and "did not track" in bad.error
    monkeypatch.setattr(fly_cmd, "fly_evaluated", lambda setup: fake(setup, 0))
    assert ex.run_flight(ex.FlightSpec("nominal", 3.0, backend="processes")).ok


def test_results_rotorpy_table_is_rotorpys_set_with_a_gp_trained_there(tmp_path):
    """The page's rotorpy table never flies the native GP: no --model, its own set, training forced."""
    from tools import results_cmd
    p = argparse.ArgumentParser()
    results_cmd.configure(p)
    args = p.parse_args(["--out-dir", str(tmp_path), "--model", "native.npz", "--rotorpy-seeds", "2",
                         "--rotorpy-settings", "x.toml"])
    t = results_cmd.rotorpy_args(args)
    assert (t.fdm, t.params, t.model, t.model_noisy, t.gp_train, t.seeds, t.noise) == \
           ("rotorpy", None, None, None, "always", 2, "paper")
    assert t.gp_workdir == args.gp_workdir / "rotorpy" and t.settings == Path("x.toml")
    failed = ex.FlightResult(spec=ex.FlightSpec("nominal", 11.24, "paper", 0, fdm="rotorpy"),
                             error="ExperimentError: offboard exit code 5: did not track\ntrace")
    assert results_cmd.failure_lines([failed])[2] == \
        "- nominal v=11.24 noise=paper seed=0: ExperimentError: offboard exit code 5: did not track"


def test_the_page_shows_what_a_settings_file_changed(tmp_path):
    from offboard.settings import DEFAULT_SETTINGS
    from tools.results_cmd import settings_diff
    f = tmp_path / "s.toml"
    f.write_text(Path(DEFAULT_SETTINGS).read_text().replace("disturbance_noise = 1.5", "disturbance_noise = 3.0"))
    lines = settings_diff(f)
    changed = [x.strip() for x in lines if x.startswith("    ")]
    assert len(changed) == 2 and changed[0].startswith("-disturbance_noise = 1.5")
    assert changed[1].startswith("+disturbance_noise = 3.0")
    assert settings_diff(None) == []


def test_the_analytic_stand_in_is_no_model_file_and_fits_every_vehicle():
    args = _table_args("--fdm", "rotorpy", "--backend", "harness", "--model", "analytic")
    assert table_cmd.settle_model(args) == "given: `--model analytic`" and args.model == "analytic"
