"""The offboard process and the harness fly the same control step: a proof by replay.

A short lockstep flight of the real processes (``python -m sitl --lockstep`` and ``python -m
offboard --log``, through tools.fly_cmd as `quadgp fly` runs them: a 3 m/s lemniscate mission with
half a lap at the peak, gp-ref with the shipped GP model when there is one). Its flight log holds
what the process's estimator was given, in order (every decoded ODOMETRY, the vehicle's own input
on idle ticks, each control step's time, t_ref and on_ground) and the reference the MPC was
prepared with. Replaying that through a companion built as the harness builds it
(tools.harness.build_companion, the offboard Kalman filter from offboard.estimator.build_estimator)
must give the commands the process sent, to the float32 of the wire (SET_ATTITUDE_TARGET carries
float32 normalised thrust and FRD rates).
"""
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from models import frames
from models.dynamics import NominalModel
from models.gp import default_model_path
from models.mission import write_mission
from models.params import load_params
from offboard.estimator import Odometry, Outcome, build_estimator
from offboard.flightlog import OUTCOMES, load_flight_log
from offboard.mpc import MPC
from offboard.settings import load_residual, read_settings
from offboard.reference.trajectory import Reference
from tools.fly_cmd import FlightSetup, fly
from tools.harness import build_companion
from tools.missions import lemniscate_mission

pytestmark = pytest.mark.timeout(300)

OUTCOME_OF = {v: k for k, v in OUTCOMES.items()}


def _replay(log: dict):
    """Every control step of the flight log, recomputed: (thrust (n,), rates (n,3), x_est (n,13),
    params, the MPC's own rates (n,3): what it planned before the companion's rate feedforward)."""
    meta = log["meta"]
    params = load_params(meta["params"])
    mpc_settings, est_settings, offboard = read_settings(None if meta["settings"] == "default" else meta["settings"])
    residual, _ = load_residual(meta["controller"], meta["model"], params)
    mpc = MPC(NominalModel(params), mpc_settings, meta["controller"], residual)
    ref = Reference(t=log["ref_t"], x_ref=log["ref_x"], u_ref=log["ref_u"], name=meta["ref_name"])
    companion = build_companion(mpc, ref, build_estimator(params, est_settings), offboard.fallback_max)
    # the three records on their one sequence: what the estimator was told, in the order it was told
    order = sorted([(s, "meas", i) for i, s in enumerate(log["meas_seq"])]
                   + [(s, "input", i) for i, s in enumerate(log["input_seq"])]
                   + [(s, "step", i) for i, s in enumerate(log["seq"])])
    n = log["t"].size
    thrust, rates, x_est = np.full(n, np.nan), np.full((n, 3), np.nan), np.full((n, 13), np.nan)
    planned = np.full((n, 3), np.nan)
    for _, kind, i in order:
        if kind == "meas":
            outcome = OUTCOME_OF[int(log["meas_outcome"][i])]
            if outcome == "dropped":            # --drop-telemetry: never reached the estimator
                continue
            x = log["meas"][i]
            got = companion.measure(Odometry(t=log["meas_t"][i], p=x[0:3], q=x[3:7], v=x[7:10], w=x[10:13]))
            assert got is Outcome(outcome), f"measurement {i}: {got} in the replay, {outcome} in the flight"
        elif kind == "input":
            companion.est.set_input(log["input_thrust"][i], log["input_rates"][i], known=bool(log["input_known"][i]),
                                    on_ground=bool(log["input_on_ground"][i]))
        else:
            s = companion.step(log["t"][i], log["t_ref"][i], bool(log["on_ground"][i]))
            thrust[i], rates[i], x_est[i] = s.thrust, s.rates, s.x_est
            if s.ok:
                planned[i] = s.command.body_rates
    return thrust, rates, x_est, params, planned


def _filter_replay(log: dict, implementation: str):
    """The flight's filter inputs (measurements, the vehicle's input, each step's command) replayed
    through build_estimator's filter with ``implementation``: (outcomes, x_est at every step)."""
    params = load_params(log["meta"]["params"])
    est_settings = read_settings(None if log["meta"]["settings"] == "default" else log["meta"]["settings"])[1]
    est = build_estimator(params, replace(est_settings, implementation=implementation))
    assert est.implementation == implementation
    order = sorted([(s, "meas", i) for i, s in enumerate(log["meas_seq"])]
                   + [(s, "input", i) for i, s in enumerate(log["input_seq"])]
                   + [(s, "step", i) for i, s in enumerate(log["seq"])])
    outcomes, x_est = [], np.full((log["t"].size, 13), np.nan)
    for _, kind, i in order:
        if kind == "meas" and OUTCOME_OF[int(log["meas_outcome"][i])] != "dropped":
            x = log["meas"][i]
            outcomes.append(est.update(Odometry(t=log["meas_t"][i], p=x[0:3], q=x[3:7], v=x[7:10], w=x[10:13])).value)
        elif kind == "input":
            est.set_input(log["input_thrust"][i], log["input_rates"][i], known=bool(log["input_known"][i]),
                          on_ground=bool(log["input_on_ground"][i]))
        elif kind == "step":
            x_est[i] = est.estimate(log["t"][i])
            est.set_input(log["cmd_thrust"][i], log["cmd_rates"][i], on_ground=bool(log["on_ground"][i]))
    return outcomes, x_est


def _wire(thrust, rates, params):
    """What SET_ATTITUDE_TARGET carries: float32 normalised thrust and FRD body rates."""
    t = np.array([min(1.0, max(0.0, frames.thrust_to_normalized(f, params.max_collective_thrust))) for f in thrust])
    r = np.array([frames.flu_to_frd(w) for w in rates])
    return t.astype(np.float32), r.astype(np.float32)


@pytest.mark.parametrize("offset_free", [False, True])
def test_the_harness_companion_replays_a_process_flight(tmp_path, offset_free):
    """Default settings in calm air; offset-free in wind and gusts (the companion then also adds
    the filter's rate feedforward to the rates it sends: the replay must send the same)."""
    controller = "gp-ref" if default_model_path().is_file() else "nominal"
    extra = {}
    if offset_free:
        default = Path(__file__).resolve().parents[1] / "offboard" / "settings" / "default.toml"
        of = tmp_path / "of.toml"
        of.write_text(default.read_text().replace("offset_free = false", "offset_free = true"))
        extra = dict(settings=str(of), wind=(3.0, 0.0, 0.0), gusts=1.0)
    mission = tmp_path / "lemniscate.waypoints"      # half a lap at the peak: every phase, a shorter flight
    write_mission(mission, lemniscate_mission(load_params("hummingbird"), 3.0, laps_at_peak=0.5))
    summary = fly(FlightSetup(out=tmp_path / "flight", mission=mission, controller=controller, seed=1, timeout=240.0,
                              **extra), plot=None)
    assert summary["offboard_exit_code"] == 0, summary
    log = load_flight_log(tmp_path / "flight" / "flight.npz")
    assert log["meta"]["controller"] == controller and log["t"].size > 500
    thrust, rates, x_est, params, planned = _replay(log)
    np.testing.assert_array_equal(x_est, log["x_est"])              # the same estimates, exactly
    sent_thrust, sent_rates = _wire(log["cmd_thrust"], log["cmd_rates"], params)
    replay_thrust, replay_rates = _wire(thrust, rates, params)
    np.testing.assert_array_equal(replay_thrust, sent_thrust)
    np.testing.assert_array_equal(replay_rates, sent_rates)
    # the process's filter is the compiled one; numpy's arithmetic (today's reference) gives the
    # same outcomes and estimates within 1e-9 on this flight
    assert log["meta"]["estimator_implementation"] == "c"
    flown = [OUTCOME_OF[int(o)] for o in log["meas_outcome"] if OUTCOME_OF[int(o)] != "dropped"]
    outcomes, x_numpy = _filter_replay(log, "numpy")
    assert outcomes == flown
    assert np.abs(x_numpy - log["x_est"]).max() <= 1e-9
    # the rate feedforward (-rate_tau d_w) is sent with offset-free only, on every airborne step
    ff = np.abs(rates - planned)[np.isfinite(planned[:, 0]) & ~log["on_ground"]]
    if offset_free:
        assert np.percentile(ff.max(axis=1), 50) > 1e-3
    else:
        assert ff.max() == 0.0
