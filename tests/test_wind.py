"""Wind in the offboard stack: the filter's wind estimate (offboard/estimator.py) on the truth simulator.

The filter is the one the process builds (build_estimator: the parameter set's rotor-drag law on
the air-relative velocity v - w), flown closed loop by a plain position controller on
sitl.simulator with the paper's noise, seeded. Tolerance on the wind estimate: the drag law is the
near-hover linearisation of RotorS's rotor drag (the rotor speed varies with thrust: a few per
cent at these tilts) and 1 s of b's random walk is noise of ~0.1 m/s^2, i.e. ~0.5 m/s of wind at
the Hummingbird's 0.2 1/s; the mean over the last 4 s must be within 0.35 m/s of the true wind
(10 % of 3 m/s plus noise), which a filter without a wind estimate (0 m/s) fails by 2.6 m/s.
"""
import math

import numpy as np
import pytest

from models.dynamics import hover_state
from models.params import load_params
from offboard.estimator import EstimatorSettings, Odometry, build_estimator
from sitl.simulator import Simulator
from sitl.wind import WindConfig

from test_estimator import _geometric_command   # noqa: E402  (tests/ is on sys.path under pytest)

P = load_params("hummingbird")


def _circle_flight(wind, duration=12.0, seed=3, settings=None, speed=3.0):
    """A circle of radius 3 m at ``speed`` m/s; returns the estimator, its wind estimates (t, w)
    and the raw / filtered position and velocity errors."""
    sim = Simulator(P, noise="paper", seed=seed, wind=wind)
    r, om = 3.0, speed / 3.0
    x0 = hover_state((r, 0.0, 2.0))
    x0[7:10] = [0.0, r * om, 0.0]
    sim.reset(x0)
    est = build_estimator(P, settings)
    ws, errs = [], {"raw_p": [], "raw_v": [], "f_p": [], "f_v": []}
    for k in range(int(duration / 0.02)):
        for m in sim.advance(0.02):
            est.update(Odometry(m.t, m.p, m.q, m.v, m.w))
            if abs(sim.t - m.t) < 1e-9 and k > 50:
                xe, truth = est.estimate(), sim.x
                errs["raw_p"].append(m.p - truth[0:3]); errs["raw_v"].append(m.v - truth[7:10])
                errs["f_p"].append(xe[0:3] - truth[0:3]); errs["f_v"].append(xe[7:10] - truth[7:10])
        t = sim.t
        p_ref = np.array([r * np.cos(om * t), r * np.sin(om * t), 2.0])
        v_ref = r * om * np.array([-np.sin(om * t), np.cos(om * t), 0.0])
        a_ref = -r * om**2 * np.array([np.cos(om * t), np.sin(om * t), 0.0])
        cmd = _geometric_command(est.estimate(), p_ref, v_ref, a_ref, P)
        sim.set_rate_command(*cmd)
        est.set_input(*cmd)
        ws.append((t, *est.wind))
    rms = {k: float(np.sqrt(np.mean(np.sum(np.array(v) ** 2, axis=1)))) for k, v in errs.items()}
    return est, np.array(ws), rms


@pytest.fixture(scope="module")
def windy():
    return _circle_flight(WindConfig(mean=(3.0, -1.0, 0.0)))


def test_constant_wind_is_estimated(windy):
    est, ws, rms = windy
    late = ws[ws[:, 0] > ws[-1, 0] - 4.0, 1:]
    mean = late.mean(axis=0)
    print("wind estimate, last 4 s:", mean.round(3), "std", late.std(axis=0).round(3), rms)
    assert np.linalg.norm(mean[0:2] - [3.0, -1.0]) < 0.35
    assert mean[2] == 0.0                               # horizontal only
    assert est.stats.restarts == 0


def test_filter_beats_raw_measurements_in_wind(windy):
    _, _, rms = windy
    assert rms["f_p"] < 0.7 * rms["raw_p"]
    assert rms["f_v"] < 0.7 * rms["raw_v"]


def test_no_wind_estimate_stays_near_zero():
    est, ws, rms = _circle_flight(None, duration=8.0)
    late = ws[ws[:, 0] > 4.0, 1:3]
    print("calm: wind estimate max", np.abs(late).max(axis=0).round(3), rms)
    assert np.linalg.norm(late, axis=1).max() < 0.35
    assert rms["f_p"] < 0.7 * rms["raw_p"] and rms["f_v"] < 0.7 * rms["raw_v"]


def test_wind_estimate_off_leaves_it_to_b():
    """wind_time_constant = 0: no wind estimate; b carries the wind's drag instead."""
    s = EstimatorSettings(wind_time_constant=0.0)
    est, ws, _ = _circle_flight(WindConfig(mean=(3.0, 0.0, 0.0)), duration=4.0, settings=s)
    assert np.all(ws[:, 1:] == 0.0)
    assert est.disturbance[0] > 0.3                     # ~0.2 1/s x 3 m/s downwind
    with pytest.raises(ValueError, match="finite"):
        EstimatorSettings.from_dict({"max_wind": math.inf})


# --- wind through the experiment layer and the command lines -----------------------------------

def test_wind_options_reach_the_sitl_and_are_checked(tmp_path):
    from tools import experiments as ex
    from tools.processes import PairSetup, ProcessPair, parse_gusts, parse_wind
    assert parse_wind("3,0,-0.5") == (3.0, 0.0, -0.5)
    for bad in ("3,0", "a,b,c", "nan,0,0", "inf,0,0"):
        with pytest.raises(ValueError, match="E,N,U"):
            parse_wind(bad)
    with pytest.raises(ValueError, match=">= 0"):
        parse_gusts("-1")
    _, sitl = ProcessPair(PairSetup(out=tmp_path, wind=(3.0, 0.0, 0.0), gusts=1.0)).commands(14540, 14550)
    assert "--wind=3,0,0" in sitl and "--gusts=1.0" in sitl
    _, calm = ProcessPair(PairSetup(out=tmp_path)).commands(14540, 14550)
    assert not any(a.startswith(("--wind", "--gusts")) for a in calm)
    spec = ex.FlightSpec("nominal", 4.0, wind=[3, 0, 0], gusts=1.0)
    assert spec.wind == (3.0, 0.0, 0.0) and spec.windy and "wind=3,0,0+1" in spec.label()
    assert spec.wind_config().gust_sigma == (1.0, 1.0, 1.0)
    assert ex.FlightSpec("nominal", 4.0).wind_config() is None
    with pytest.raises(ex.ExperimentError, match="wind"):
        ex.FlightSpec("nominal", 4.0, wind=(3.0, 0.0))
    with pytest.raises(ex.ExperimentError, match="gusts"):
        ex.FlightSpec("nominal", 4.0, gusts=-1.0)


def test_sitl_takes_gusts():
    import argparse
    from sitl.app import _wind_config, SitlError
    ns = argparse.Namespace(wind="2,0,0", gusts=0.5)
    w = _wind_config(ns)
    assert w.mean == (2.0, 0.0, 0.0) and w.gust_sigma == (0.5, 0.5, 0.5)
    assert _wind_config(argparse.Namespace(wind=None, gusts=0.0)) is None
    with pytest.raises(SitlError, match="gusts"):
        _wind_config(argparse.Namespace(wind=None, gusts=float("nan")))


def test_offset_free_holds_nominal_in_wind_in_the_harness(tmp_path):
    """The harness backend in a 3 m/s wind flies the Kalman filter; nominal with offset_free on
    must beat it off by a wide margin (processes, 8 m/s: 124 -> 31 mm, docs/mpc.md)."""
    from pathlib import Path
    from tools import experiments as ex
    default = Path(__file__).resolve().parents[1] / "offboard" / "settings" / "default.toml"
    on = tmp_path / "of.toml"
    on.write_text(default.read_text().replace("offset_free = false", "offset_free = true"))
    res = {}
    for name, settings in (("off", None), ("on", str(on))):
        spec = ex.FlightSpec("nominal", 5.0, noise="paper", wind=(3.0, 0.0, 0.0), backend="harness",
                             options=ex.make_options(settings=settings))
        res[name] = ex.fly_harness(spec)
        assert res[name].ok and res[name].extra["estimator"] == "kalman"
    print({k: round(r.rms_error * 1e3, 1) for k, r in res.items()})
    assert res["on"].rms_error < 0.6 * res["off"].rms_error


@pytest.mark.parametrize("command", ["table", "sweep"])
def test_table_and_sweep_take_wind(command):
    import argparse
    import importlib
    mod = importlib.import_module(f"tools.{command}_cmd")
    from tools.table_cmd import build_specs
    p = argparse.ArgumentParser()
    mod.configure(p)
    args = p.parse_args(["--wind", "3,0,0", "--gusts", "1", "--seeds", "1", "--controllers", "nominal"])
    specs = build_specs(args, [8.0], ["paper"])
    assert specs and all(s.wind == (3.0, 0.0, 0.0) and s.gusts == 1.0 for s in specs)
    with pytest.raises(SystemExit):
        p.parse_args(["--wind", "3,0"])

