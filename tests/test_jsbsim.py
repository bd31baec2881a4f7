"""JSBSim as an independent engine for the same vehicle (sitl/jsbsim_fdm.py)."""
import math

import numpy as np
import pytest

from models.dynamics import hover_state
from models.params import load_params
from sitl.jsbsim_fdm import FT, JSBSimFDM, aircraft_xml
from sitl.simulator import Simulator

HB = load_params("hummingbird")
TOR = load_params("torrente")


def rotor_sequence(params, t):
    """Hover, collective step, roll doublet, yaw step: rotor thrusts (N) at time t. The
    differentials are sized per vehicle for 2 rad/s^2 of roll and 0.5 rad/s^2 of yaw."""
    u = np.full(4, params.hover_thrust)
    if t >= 0.5:
        u *= 1.1
    y = params.rotor_positions[:, 1]
    roll = np.sign(np.round(y, 9)) * 2.0 * params.inertia[0] / np.abs(y).sum()
    if 1.0 <= t < 1.25:
        u += roll
    elif 1.25 <= t < 1.5:
        u -= roll
    if t >= 2.0:
        u += np.asarray(params.spin, float) * 0.5 * params.inertia[2] / (4 * params.moment_constant)
    return u


def fly_sequence(params, fdm, drag):
    sim = Simulator(params, fdm=fdm, noise="off", drag=drag)
    sim.reset(hover_state([0, 0, 2]))
    xs = []
    for _ in range(3000):
        sim.set_rotor_command(rotor_sequence(params, sim.t))
        sim.step()
        xs.append(sim.x)
    return np.array(xs)


def attitude_error_deg(qa, qb):
    dots = np.clip(np.abs(np.sum(qa * qb, axis=1)), 0.0, 1.0)
    return np.degrees(2 * np.arccos(dots))


@pytest.mark.parametrize("params", [HB, TOR], ids=["hummingbird", "torrente"])
@pytest.mark.parametrize("drag", [False, True], ids=["no-drag", "drag-as-external-force"])
def test_native_and_jsbsim_agree_over_3s(params, drag):
    a = fly_sequence(params, "native", drag)
    b = fly_sequence(params, "jsbsim", drag)
    # the sequence really moves the vehicle: metres and tens of degrees, not a hover
    assert np.ptp(a[:, 1]) > 0.5 or np.ptp(a[:, 0]) > 0.5
    assert np.abs(a[:, 12]).max() > 0.3
    pos_err = np.linalg.norm(a[:, :3] - b[:, :3], axis=1)
    att_err = attitude_error_deg(a[:, 3:7], b[:, 3:7])
    assert pos_err.max() < 0.01, f"max position difference {pos_err.max() * 1000:.2f} mm"
    assert att_err.max() < 0.5, f"max attitude difference {att_err.max():.3f} deg"


def test_same_gravity_as_the_parameter_set():
    fdm = JSBSimFDM(HB, 1e-3)
    fdm.reset(hover_state([0, 0, 10]))
    for _ in range(1000):
        fdm.step([0.0] * 4)
    g_eff = -fdm.state[9]
    # WGS84 at 47 deg would give 9.8087 m/s^2 effective; the generated planet gives the set's g
    assert g_eff == pytest.approx(HB.gravity, rel=1e-5)


def test_generated_aircraft_carries_the_parameter_set():
    fdm = JSBSimFDM(TOR, 1e-3)
    slug = 14.59390294
    assert fdm.fdm["inertia/mass-slugs"] * slug == pytest.approx(TOR.mass, rel=1e-6)
    for axis, i in zip("xyz", TOR.inertia):
        assert fdm.fdm[f"inertia/i{axis}{axis}-slugs_ft2"] * slug * FT ** 2 == pytest.approx(i, rel=2e-4)
    xml = aircraft_xml(TOR, "v", fdm.s)
    assert xml.count('<contact type="STRUCTURE"') == 4 and xml.count("<force ") == 7


def _altitude_hold(sim, z_ref):
    """A PD altitude loop for the test: collective thrust towards z_ref, level."""
    m, g = sim.params.mass, sim.params.gravity
    z, vz = sim.x[2], sim.x[9]
    sim.set_rate_command(m * (g - 6.0 * (z - z_ref) - 4.0 * vz), (0, 0, 0))


def test_jsbsim_rests_takes_off_hovers_and_lands():
    sim = Simulator(HB, fdm="jsbsim", noise="off")
    sim.advance(1.0)
    assert sim.on_ground and abs(sim.x[2]) < 1e-3 and np.abs(sim.x[7:10]).max() < 1e-3
    for _ in range(300):                       # 3 s towards 1 m
        _altitude_hold(sim, 1.0)
        sim.advance(0.01)
    assert not sim.on_ground and sim.x[2] == pytest.approx(1.0, abs=0.05)
    z_ref, touchdown = 1.0, None
    for _ in range(600):                       # descend at 0.3 m/s to below the ground
        z_ref -= 0.003
        _altitude_hold(sim, max(z_ref, -0.2))
        sim.advance(0.01)
        if sim.on_ground and touchdown is None:
            touchdown = sim.t
    assert touchdown is not None
    sim.set_rate_command(0.0, (0, 0, 0))
    sim.advance(1.0)
    assert sim.on_ground and abs(sim.x[2]) < 2e-3 and np.abs(sim.x[7:10]).max() < 1e-3


def test_jsbsim_hover_holds_with_rate_controller():
    sim = Simulator(HB, fdm="jsbsim", noise="off")
    sim.reset(hover_state([0, 0, 1]))
    sim.set_rate_command(HB.mass * HB.gravity, (0, 0, 0))
    sim.advance(3.0)
    assert np.linalg.norm(sim.x[:3] - [0, 0, 1]) < 0.01


def test_bad_jsbsim_settings_are_rejected():
    with pytest.raises(ValueError, match="unknown keys"):
        JSBSimFDM(HB, 1e-3, {"sprung": 1.0})
    with pytest.raises(ValueError, match="fdm"):
        Simulator(HB, fdm="gazebo")
