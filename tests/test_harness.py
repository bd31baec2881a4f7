"""Closed loop on the truth simulator: lemniscate tracking, and the GP corrections' benefit.

Bounds (noise-free, Hummingbird with RotorS rotor drag, N=10, T=1 s, default weights): the
nominal MPC at 5 m/s measured 70 mm RMS / 120 mm max when this was written; the test allows
0.12 m RMS and 0.25 m max. At 8 m/s the analytic drag residual (the same interface the GP uses)
must cut the nominal's RMS error by at least 40 % for both gp-ref and gp-full (measured ~69 %).
"""
import numpy as np
import pytest

from models.dynamics import NominalModel
from models.params import load_params
from models.residual import AnalyticDragResidual
from offboard.mpc import MPC
from offboard.reference.trajectory import lemniscate
from sitl.simulator import Simulator
from tools.harness import fly

P = load_params("hummingbird")
MODEL = NominalModel(P)
RES = AnalyticDragResidual(P)


def _fly(controller, speed):
    mpc = MPC(MODEL, controller=controller, residual=None if controller == "nominal" else RES)
    return fly(mpc, lemniscate(P, speed), Simulator(P, noise="off"))


def test_nominal_tracks_lemniscate_at_5():
    r = _fly("nominal", 5.0)
    assert r.failures == 0 and r.finite
    assert r.rms_error < 0.12
    assert r.max_error < 0.25
    assert r.mean_error <= r.rms_error
    speed = np.linalg.norm(r.x_true[:, 7:10], axis=1)
    assert speed.max() > 4.8                       # it really flew the 5 m/s lemniscate


@pytest.fixture(scope="module")
def at_8():
    return {c: _fly(c, 8.0) for c in ("nominal", "gp-ref", "gp-full")}


@pytest.mark.parametrize("controller", ["gp-ref", "gp-full"])
def test_drag_residual_cuts_error_at_8(at_8, controller):
    nom, r = at_8["nominal"], at_8[controller]
    for x in (nom, r):
        assert x.failures == 0 and x.finite
    assert r.rms_error <= 0.6 * nom.rms_error, (r.summary(), nom.summary())


def test_gp_ref_uses_the_reference_table_on_track(at_8):
    r = at_8["gp-ref"]
    assert r.deviation_steps == 0                  # never 0.5 m off the reference
    assert set(r.d_source) == {"reference"}
    assert np.abs(r.d[:, 1:]).max() > 1.0          # drag of m/s^2 order at 8 m/s was applied


def test_noisy_lemniscate_with_the_kalman_filter():
    """The paper's noise (7 mm, 0.4 deg, ...): the offboard Kalman filter in the loop beats raw measurements."""
    from offboard.estimator import build_estimator
    ref = lemniscate(P, 5.0)
    raw = fly(MPC(MODEL), ref, Simulator(P, noise="paper", seed=1))
    kf = fly(MPC(MODEL), ref, Simulator(P, noise="paper", seed=1), estimator=build_estimator(P))
    for r in (raw, kf):
        assert r.failures == 0 and r.finite
        assert r.rms_error < 0.15
    # noise-driven command jitter is what a filter removes
    assert np.std(np.diff(kf.rates, axis=0)) < np.std(np.diff(raw.rates, axis=0))


def test_mission_from_the_ground_to_the_ground():
    """A square mission (take-off, four waypoints, land) -> reference -> MPC on the truth simulator."""
    from models.px4 import Cmd
    from models.mission import local_item
    from offboard.reference.mission import from_mission
    items = [local_item(0, Cmd.NAV_TAKEOFF, 0, 0, -3), local_item(1, Cmd.NAV_WAYPOINT, 20, 0, -3),
             local_item(2, Cmd.NAV_WAYPOINT, 20, 20, -3), local_item(3, Cmd.NAV_WAYPOINT, 0, 20, -3),
             local_item(4, Cmd.NAV_WAYPOINT, 0, 0, -3), local_item(5, Cmd.NAV_LAND, 0, 0, 0)]
    ref = from_mission(items, P)
    assert ref.speed.max() <= 5.0 * 1.01 and 0 <= ref.u_ref.min() and ref.u_ref.max() <= P.max_thrust
    sim = Simulator(P, noise="off")
    r = fly(MPC(MODEL), ref, sim)
    assert r.failures == 0 and r.finite
    assert r.rms_error < 0.2
    # ends at rest just above the touch-down point (cutting the motors is the vehicle's landing
    # logic, not the reference's)
    assert np.linalg.norm(r.x_true[-1, 0:3]) < 0.05 and np.linalg.norm(r.x_true[-1, 7:10]) < 0.05


def test_gp_ref_with_the_shipped_gp_model(at_8):
    """The GP behind the same interface as the drag law (models.gp.GPResidual, trained on SITL flights)."""
    from models.gp import default_model_path, load_model
    path = default_model_path()
    if not path.exists():
        pytest.skip(f"no shipped GP model at {path}")
    r = fly(MPC(MODEL, controller="gp-ref", residual=load_model(path)), lemniscate(P, 8.0), Simulator(P, noise="off"))
    assert r.failures == 0 and r.finite
    assert r.rms_error <= 0.6 * at_8["nominal"].rms_error, r.summary()
