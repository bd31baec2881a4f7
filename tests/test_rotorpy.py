"""The rotorpy backend (sitl/rotorpy_fdm.py): an independent truth model behind the same SITL.

Skipped only when rotorpy is not importable (CI installs it: the `dev` extra includes `rotorpy`).

Bounds, and why:
- agreement with rotorpy's own Multirotor.step (solve_ivp, tight tolerances) over 0.3 s of an
  aggressive open-loop manoeuvre from 10 m/s: 2 mm / 1 cm/s / 0.01 rad/s. The backend holds the
  wrench over each 1 ms step; the measured difference is ~0.2 mm and 2e-3 rad/s, a wrong frame,
  rotor order or quaternion order gives metres and rad/s.
- hover under quadgp's rate loop from a 0.5 rad/s tumble: rates back below 0.01 rad/s and the
  altitude within 10 cm over 3 s (constant hover thrust; a wrong mixer order diverges in tenths of
  a second).
- aerodynamics: at 10 m/s forward, rotorpy's body-x drag is more than twice the native RotorS
  law's (measured -5.5 vs -2.0 m/s^2) and it has translational lift (+2.7 m/s^2 along body z,
  where the native law has none); climbing at 3 m/s rotorpy's induced inflow gives < -2 m/s^2
  (measured -2.8; native: none at hover speeds).
"""
import sys
from pathlib import Path

import numpy as np
import pytest

from models.dynamics import hover_state
from models.params import load_params
from sitl.simulator import Simulator

rotorpy = pytest.importorskip("rotorpy", reason="rotorpy is not installed: pip install -e '.[rotorpy]'")

from sitl import rotorpy_fdm as rf  # noqa: E402

PARAMS = "rotorpy_hummingbird"


@pytest.fixture(scope="module")
def qp():
    return rf.rotorpy_params("hummingbird")


def test_shipped_set_is_what_the_converter_writes(tmp_path):
    from tools.cli import main
    out = tmp_path / "rotorpy_hummingbird.toml"
    assert main(["params", "from-rotorpy", "hummingbird", "-o", str(out)]) == 0
    shipped = Path(__file__).resolve().parents[1] / "models" / "params" / "rotorpy_hummingbird.toml"
    assert out.read_text() == shipped.read_text(), "regenerate: quadgp params from-rotorpy hummingbird -o " + str(shipped)


def test_allocation_matrices_agree(qp):
    p = load_params(PARAMS)
    order = rf.rotor_map(p, qp)
    A_q, A_r = rf.allocation_quadgp(p), rf.allocation_rotorpy(qp, order)
    np.testing.assert_allclose(A_q, A_r, rtol=1e-9, atol=1e-15)
    assert rf.mismatches(p, qp) == []
    # rotorpy numbers FL, FR, BR, BL; quadgp's "x" layout FR, BR, BL, FL
    assert order == (1, 2, 3, 0)


def test_rotor_order_or_spin_mismatch_is_caught(qp):
    p = load_params(PARAMS)
    swapped = (2, 1, 3, 0)                                  # two rotors exchanged
    bad = rf.mismatches(p, qp, order=swapped)
    assert any("allocation" in b for b in bad), bad
    from dataclasses import replace
    flipped = replace(p, spin=tuple(-s for s in p.spin))   # every rotor spun the wrong way
    assert any("allocation" in b for b in rf.mismatches(flipped, qp))
    # another vehicle (RotorS hummingbird, "+" layout) cannot drive rotorpy's: refused with the fix
    with pytest.raises(ValueError, match="rotorpy_hummingbird"):
        Simulator("hummingbird", fdm="rotorpy")
    with pytest.raises(ValueError, match="allocation"):
        rf.RotorpyFDM(flipped, 0.001)


def test_missing_package_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "rotorpy.vehicles.multirotor", None)
    with pytest.raises(ValueError, match=r"pip install -e '\.\[rotorpy\]'"):
        Simulator(PARAMS, fdm="rotorpy")


def test_agrees_with_rotorpy_own_integration(qp):
    from rotorpy.vehicles.multirotor import Multirotor
    p = load_params(PARAMS)
    fdm = rf.RotorpyFDM(p, 0.001)
    ref = Multirotor(qp, integrator_kwargs={"method": "RK45", "rtol": 1e-10, "atol": 1e-10})
    x = hover_state([0.0, 0.0, 5.0])
    x[7], x[9], x[10:13] = 10.0, 1.0, [0.3, -0.2, 0.1]
    fdm.reset(x, thrusts=[p.hover_thrust] * 4)
    state = rf.to_rotorpy_state(x, fdm.rotor_speeds(), fdm.order)
    np.testing.assert_allclose(rf.x13_from_rotorpy(state), fdm.state, atol=1e-12)   # the boundary round-trips
    cmd = [480.0, 460.0, 470.0, 475.0]                     # unequal: rolls, pitches and yaws
    rotorpy_cmd = np.zeros(4)
    rotorpy_cmd[list(fdm.order)] = cmd
    for _ in range(300):
        fdm.step_rotors(cmd)
        state = ref.step(state, {"cmd_motor_speeds": rotorpy_cmd}, 0.001)
    ours, theirs = np.array(fdm.state), rf.x13_from_rotorpy(state)
    assert np.abs(ours[7] - x[7]) > 1.0                    # it really decelerated: drag is in both
    assert np.abs(ours[0:3] - theirs[0:3]).max() < 2e-3
    assert np.abs(ours[3:7] - theirs[3:7]).max() < 1e-2
    assert np.abs(ours[7:10] - theirs[7:10]).max() < 1e-2
    assert np.abs(ours[10:13] - theirs[10:13]).max() < 1e-2
    np.testing.assert_allclose(fdm.rotor_speeds(), state["rotor_speeds"][list(fdm.order)], rtol=1e-6)


def test_hover_holds_altitude_under_quadgp_rate_loop():
    sim = Simulator(PARAMS, fdm="rotorpy", noise="off")
    x = hover_state([0.0, 0.0, 5.0])
    x[10:13] = [0.5, -0.5, 0.3]                            # tumbling at the start
    sim.reset(x)
    sim.set_rate_command(sim.params.mass * sim.params.gravity, (0.0, 0.0, 0.0))
    zs = [m.x[2] for m in sim.advance(3.0)]
    assert np.abs(sim.x[10:13]).max() < 0.01, sim.x[10:13]
    assert max(abs(z - 5.0) for z in zs) < 0.10, (min(zs), max(zs))
    assert not sim.on_ground
    assert np.all(np.isfinite(sim.truth.rotor_speed))


def _accel_body(sim, v_world):
    """Body-frame acceleration of the aerodynamics at hover rotor speeds, level, at v_world."""
    x = hover_state([0.0, 0.0, 5.0])
    x[7:10] = v_world
    sim.reset(x)
    if sim.fdm_name == "rotorpy":
        force, _ = sim.fdm.wrench()
        return np.asarray(force) / sim.params.mass - [0.0, 0.0, sim.params.gravity]
    force, _ = sim.aero.wrench(sim.fdm.air_velocity_body(None), sim.fdm.rates(), sim.motors.state)
    return np.asarray(force) / sim.params.mass


def test_aerodynamics_differ_from_quadgp_law():
    rp = Simulator(PARAMS, fdm="rotorpy", noise="off")
    nat = Simulator("hummingbird", fdm="native", noise="off")
    a_rp, a_nat = _accel_body(rp, [10.0, 0.0, 0.0]), _accel_body(nat, [10.0, 0.0, 0.0])
    assert a_nat[0] < 0 and a_rp[0] < 2.0 * a_nat[0], (a_rp, a_nat)     # drag more than twice the native law's
    assert a_rp[2] > 1.5 and abs(a_nat[2]) < 1e-9                        # translational lift
    climb = _accel_body(rp, [0.0, 0.0, 3.0])
    assert climb[2] < -2.0, climb                                          # induced inflow in a climb
    # and quadgp's own law is not applied on top: the Simulator knows rotorpy includes it
    assert rp.fdm.includes >= {"motors", "aero"}


def test_wind_reaches_rotorpy_as_air_velocity():
    """Hovering still in a 5 m/s east wind is flying 5 m/s west in still air, for rotorpy's wrench."""
    from sitl.wind import WindConfig
    p = load_params(PARAMS)
    fdm = rf.RotorpyFDM(p, 0.001)
    fdm.reset(hover_state([0.0, 0.0, 5.0]), thrusts=[p.hover_thrust] * 4)
    f_wind, m_wind = fdm.wrench((5.0, 0.0, 0.0))
    x = hover_state([0.0, 0.0, 5.0])
    x[7] = -5.0
    fdm.reset(x, thrusts=[p.hover_thrust] * 4)
    f_still, m_still = fdm.wrench(None)
    np.testing.assert_allclose(f_wind, f_still, atol=1e-12)
    np.testing.assert_allclose(m_wind, m_still, atol=1e-12)
    assert f_wind[0] > 0.5                                  # pushed downwind (east = body x here)
    sim = Simulator(PARAMS, fdm="rotorpy", noise="off", wind=WindConfig(mean=(5.0, 0.0, 0.0)))
    sim.reset(hover_state([0.0, 0.0, 5.0]))
    sim.advance(0.5)
    assert sim.x[7] > 0.3                                   # and it drifts with the wind


def test_rests_on_the_ground_takes_off_and_lands():
    sim = Simulator(PARAMS, fdm="rotorpy", noise="off")
    sim.reset()
    weight = sim.params.mass * sim.params.gravity
    sim.set_rate_command(0.5 * weight, (0.0, 0.0, 0.0))
    sim.advance(0.5)
    assert sim.on_ground and sim.x[2] == 0.0
    sim.set_rate_command(1.3 * weight, (0.0, 0.0, 0.0))
    sim.advance(1.0)
    assert not sim.on_ground and sim.x[2] > 0.5
    sim.set_rate_command(0.0, (0.0, 0.0, 0.0))
    sim.advance(3.0)
    assert sim.on_ground and sim.x[2] == 0.0 and np.abs(sim.x[7:13]).max() == 0.0


def test_harness_flight_on_rotorpy_truth():
    """The experiment layer flies the rotorpy truth in the harness backend (FlightSpec.fdm)."""
    from tools.experiments import FlightSpec, run_flight
    # half a lap at the peak (the shortest lemniscate that crosses it): rotorpy's Python step is the cost
    res = run_flight(FlightSpec(controller="nominal", max_speed=3.0, params=PARAMS, fdm="rotorpy", backend="harness",
                                options=(("laps_at_peak", 0.5),)))
    assert res.ok, res.error
    assert res.rms_error < 0.2, res.rms_error


@pytest.mark.timeout(300)
def test_loopback_flight_on_rotorpy_lands(tmp_path):
    """Real SITL (--fdm rotorpy) and offboard processes, lockstep: a slow lemniscate (half a lap at
    its 2 m/s peak) with the nominal MPC on the converted parameter set, which knows none of
    rotorpy's aerodynamics."""
    from models.mission import write_mission
    from sitl.truth_log import load_truth_log
    from tools.fly_cmd import FlightSetup, fly
    from tools.missions import lemniscate_mission
    from tools.processes import FlightPaths
    mission = tmp_path / "lemniscate.waypoints"
    write_mission(mission, lemniscate_mission(load_params(PARAMS), 2.0, laps_at_peak=0.5))
    setup = FlightSetup(out=tmp_path / "rotorpy", mission=mission, controller="nominal", params=PARAMS,
                        fdm="rotorpy", seed=1, timeout=240.0)
    summary = fly(setup, plot=None)
    paths = FlightPaths.of(setup.out)
    assert summary["offboard_exit_code"] == 0, paths.offboard_log.read_text()[-2000:]
    assert "(rotorpy)" in paths.sitl_log.read_text(), paths.sitl_log.read_text()[-2000:]
    assert summary["rms_error"] < 0.15, summary["rms_error"]
    truth = load_truth_log(paths.truth)
    assert not truth["armed"][-1] and abs(truth["x"][-1, 2]) < 0.05     # landed and disarmed
    assert truth["x"][:, 2].max() > 1.0                                  # after really flying
    assert summary["peak_speed"] > 0.9 * 2.0                             # through the peak


def test_fdm_travels_through_the_experiment_layer(tmp_path):
    """--fdm reaches both backends: the SITL's command line (processes) and the specs of
    table/sweep, each with the backend's own parameter set unless --params names one."""
    import argparse

    from tools import table_cmd
    from tools.experiments import ExperimentError, FlightSpec
    from tools.processes import PairSetup, ProcessPair
    _, sitl = ProcessPair(PairSetup(out=tmp_path / "p", params=PARAMS, fdm="rotorpy")).commands(14540, 14550)
    assert "--fdm=rotorpy" in sitl and f"--vehicle={PARAMS}" in sitl
    with pytest.raises(ExperimentError, match="unknown fdm"):
        FlightSpec(controller="nominal", max_speed=2.0, fdm="gazebo")
    p = argparse.ArgumentParser()
    table_cmd.configure(p)
    specs = table_cmd.build_specs(p.parse_args(["--fdm", "rotorpy", "--seeds", "1"]), [3.0], ["off"])
    assert {(s.fdm, s.params) for s in specs} == {("rotorpy", PARAMS)}
    specs = table_cmd.build_specs(p.parse_args(["--seeds", "1"]), [3.0], ["off"])
    assert {(s.fdm, s.params) for s in specs} == {("native", "hummingbird")}
