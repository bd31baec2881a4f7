"""The native truth physics: rigid body, motors, rotor drag, ground contact (sitl/)."""
import math

import numpy as np
import pytest

from models import quaternion as quat
from models.dynamics import NominalModel, hover_state
from models.params import load_params
from sitl.aero import AeroModel
from sitl.motors import MotorModel
from sitl.physics import NativeFDM, rotate_body_to_world, rotate_world_to_body
from sitl.simulator import Simulator

HB = load_params("hummingbird")


def test_float_rotations_match_models_quaternion():
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = quat.normalize(rng.standard_normal(4))
        v = rng.standard_normal(3)
        np.testing.assert_allclose(rotate_body_to_world(q, v), quat.rotate(q, v), atol=1e-12)
        np.testing.assert_allclose(rotate_world_to_body(q, v), quat.rotate_inv(q, v), atol=1e-12)


def test_rigid_body_matches_nominal_model_without_drag():
    """Same thrusts, no drag, in the air: the truth rigid body integrates eq. (2) like the nominal RK4."""
    rng = np.random.default_rng(2)
    x0 = hover_state([0, 0, 5])
    x0[7:10] = rng.normal(0, 1, 3)
    x0[10:13] = rng.normal(0, 0.5, 3)
    u = HB.hover_thrust + rng.normal(0, 0.2, 4)
    fdm, model = NativeFDM(HB, 1e-3), NominalModel(HB)
    fdm.reset(x0)
    x = x0.copy()
    for _ in range(500):
        fdm.step(list(u))
        x = model.rk4(x, u, 1e-3)
        x[3:7] = quat.normalize(x[3:7])
    np.testing.assert_allclose(fdm.state, x, atol=1e-9)


def test_hover_equilibrium_drift_below_1cm_over_10s():
    sim = Simulator(HB, noise="off", drag=True)
    sim.reset(hover_state([0, 0, 1]))
    sim.set_rate_command(HB.mass * HB.gravity, (0, 0, 0))
    sim.advance(10.0)
    assert np.linalg.norm(sim.x[:3] - [0, 0, 1]) < 0.01
    assert not sim.on_ground


def test_free_fall():
    fdm = NativeFDM(HB, 1e-3)
    fdm.reset(hover_state([0, 0, 10]))
    for _ in range(1000):
        fdm.step([0.0] * 4)
    assert fdm.state[2] == pytest.approx(10 - 0.5 * HB.gravity, abs=1e-9)
    assert fdm.state[9] == pytest.approx(-HB.gravity, abs=1e-9)
    assert fdm.state[0:2] == [0.0, 0.0]


@pytest.mark.parametrize("axis", [0, 1, 2])
def test_torque_step_gives_inverse_inertia_times_torque(axis):
    fdm = NativeFDM(HB, 1e-3)
    fdm.reset(hover_state([0, 0, 10]))
    tau = [0.0, 0.0, 0.0]
    tau[axis] = 0.01
    for _ in range(100):
        fdm.step([HB.hover_thrust] * 4, torque_b=tau)
    w_dot = np.array(fdm.state[10:13]) / 0.1
    np.testing.assert_allclose(w_dot, np.array(tau) / np.array(HB.inertia), rtol=1e-9, atol=1e-9)


def test_rotor_thrust_differential_gives_allocation_torque():
    fdm = NativeFDM(HB, 1e-3)
    fdm.reset(hover_state([0, 0, 10]))
    u = np.full(4, HB.hover_thrust)
    u[1] += 0.1   # left rotor up: positive roll (x) torque, plus its yaw reaction
    fdm.step(list(u))
    tau = HB.allocation[1:] @ u
    np.testing.assert_allclose(np.array(fdm.state[10:13]) / 1e-3, tau / np.array(HB.inertia), rtol=1e-6, atol=1e-6)


def test_rotor_drag_against_hand_computation():
    aero = AeroModel(HB)
    w_h = math.sqrt(HB.hover_thrust / HB.motor_constant)
    assert w_h == pytest.approx(453.0, abs=0.5)
    (fx, fy, fz), (mx, my, mz) = aero.wrench((1.0, 0.0, 0.0), (0, 0, 0), [w_h] * 4)
    # F = -sum|w_i| c_d v_perp: 4 * 453 * 8.06428e-5 = 0.146 N, i.e. 0.204 m/s^2 on 0.716 kg
    assert fx == pytest.approx(-4 * w_h * HB.rotor_drag_coefficient, rel=1e-12)
    assert -fx / HB.mass == pytest.approx(0.204, abs=0.002)
    assert (fy, fz) == (0.0, 0.0)
    # rolling moment -|w| c_r v_perp about x; no pitch, no yaw from symmetric hubs
    assert mx == pytest.approx(-4 * w_h * HB.rolling_moment_coefficient, rel=1e-12)
    assert (my, mz) == pytest.approx((0.0, 0.0), abs=1e-15)
    # the component along the rotor axis is removed: vertical speed gives no drag
    (fx, fy, fz), _ = aero.wrench((0.3, -0.4, 5.0), (0, 0, 0), [w_h] * 4)
    k = -4 * w_h * HB.rotor_drag_coefficient
    assert (fx, fy, fz) == pytest.approx((0.3 * k, -0.4 * k, 0.0), rel=1e-12)


def test_rotor_drag_of_yaw_rotation_is_a_yaw_moment():
    """w x r_i: spinning about z moves each hub tangentially; the forces cancel, the moment is
    -4 |w| c_d L^2 r."""
    aero = AeroModel(HB)
    (fx, fy, fz), (mx, my, mz) = aero.wrench((0, 0, 0), (0, 0, 2.0), [400.0] * 4)
    assert (fx, fy, fz) == pytest.approx((0, 0, 0), abs=1e-15)
    assert mz == pytest.approx(-4 * 400.0 * HB.rotor_drag_coefficient * HB.arm_length ** 2 * 2.0, rel=1e-12)


def test_simulated_drag_deceleration_near_hover():
    sim = Simulator(HB, noise="off", drag=True)
    x0 = hover_state([0, 0, 5])
    x0[7] = 1.0
    sim.reset(x0)
    sim.set_rate_command(HB.mass * HB.gravity, (0, 0, 0))
    sim.advance(0.05)
    a = (sim.x[7] - 1.0) / 0.05
    assert a == pytest.approx(-0.204, rel=0.05)


def test_body_drag_quadratic_and_linear():
    tor = load_params("torrente")
    (fx, fy, fz), _ = AeroModel(tor).wrench((2.0, -1.0, 3.0), (0, 0, 0), [math.nan] * 4)
    assert fx == pytest.approx(-0.3 * 2 - 0.08 * 4)
    assert fy == pytest.approx(0.3 + 0.08)
    assert fz == pytest.approx(-0.08 * 9)


def test_motor_lag_is_asymmetric_first_order():
    m = MotorModel(HB, 1e-3)
    w_lo, w_hi = 300.0, 600.0
    m.reset([HB.motor_constant * w_lo ** 2] * 4)
    m.set_thrust_command([HB.motor_constant * w_hi ** 2] * 4)
    for _ in range(20):
        m.step()
    # x(t) = x_cmd + (x0 - x_cmd) exp(-t / tau_up)
    assert m.state[0] == pytest.approx(w_hi + (w_lo - w_hi) * math.exp(-0.02 / HB.time_constant_up), rel=1e-9)
    m.reset([HB.motor_constant * w_hi ** 2] * 4)
    m.set_thrust_command([HB.motor_constant * w_lo ** 2] * 4)
    for _ in range(20):
        m.step()
    assert m.state[0] == pytest.approx(w_lo + (w_hi - w_lo) * math.exp(-0.02 / HB.time_constant_down), rel=1e-9)
    m.set_thrust_command([100.0] * 4)  # beyond the motor: clamped to max rotor speed
    assert m.command[0] == HB.max_rotor_speed


def test_rests_on_ground_then_takes_off_and_lands_without_bounce_or_slide():
    sim = Simulator(HB, noise="off")
    assert sim.on_ground and sim.x[2] == 0.0
    sim.set_rate_command(0.5 * HB.mass * HB.gravity, (0, 0, 0))  # not enough to lift
    sim.advance(1.0)
    assert sim.on_ground and sim.x[2] == 0.0 and np.all(sim.x[7:13] == 0)
    sim.set_rate_command(1.3 * HB.mass * HB.gravity, (0.0, 0.2, 0.0))  # tilt a little: drift sideways
    sim.advance(0.8)
    assert not sim.on_ground and sim.x[2] > 0.3
    sim.set_rate_command(0.7 * HB.mass * HB.gravity, (0.0, -0.2, 0.0))
    zs, xs = [], []
    for _ in range(4000):
        sim.step()
        zs.append(sim.x[2])
        xs.append(sim.x[0])
    landed = int(np.argmax(np.array(zs) <= 0.0))
    assert 0 < landed < 3000 and sim.on_ground
    after = np.array(zs[landed:])
    assert np.all(after == 0.0)                       # no sinking, no bounce
    assert np.ptp(xs[landed:]) == 0.0                 # no sliding
    q = sim.x[3:7]
    assert abs(q[1]) < 1e-12 and abs(q[2]) < 1e-12    # resting level


def test_reset_rejects_bad_state():
    fdm = NativeFDM(HB, 1e-3)
    with pytest.raises(ValueError, match="13"):
        fdm.reset([0.0] * 12)
    with pytest.raises(ValueError, match="finite"):
        fdm.reset([math.nan] * 13)
    with pytest.raises(ValueError, match="quaternion"):
        fdm.reset([0.0] * 13)


# -- the commands -------------------------------------------------------------------------------
def _cli_json(capsys, argv):
    import json

    from tools.cli import main
    rc = main(argv)
    out = capsys.readouterr().out
    return rc, json.loads(out)


@pytest.mark.parametrize("fdm", ["native", "jsbsim"])
def test_quadgp_sim_flies_the_scripted_flight(capsys, fdm):
    rc, s = _cli_json(capsys, ["sim", "--fdm", fdm, "--json"])
    assert rc == 0 and s["landed"] and s["fdm"] == fdm
    assert s["hover_error_m"] < 0.01 and s["final_position_error_m"] < 0.01
    assert 0.0 < s["step_rise_time_s"] < 3.0 and abs(s["yaw_error_deg"]) < 1.0
    assert 5.0 < s["max_tilt_deg"] < 40.0
    assert s["final_position"][2] == pytest.approx(0.0, abs=2e-3)


def test_quadgp_bench_physics_json(capsys):
    rc, b = _cli_json(capsys, ["bench", "physics", "--steps", "300", "--repeats", "1", "--json"])
    assert rc == 0 and [r["fdm"] for r in b["results"]] == ["native", "native", "jsbsim", "rotorpy"]
    assert [r["step"] for r in b["results"]] == ["compiled", "python", "python", "python"]
    # each backend flies its own parameter set by default (rotorpy: its converted Hummingbird)
    assert [r["params"] for r in b["results"]] == ["hummingbird", "hummingbird", "hummingbird", "rotorpy_hummingbird"]
    for r in b["results"]:
        assert r["steps_per_s_cpu"] > 0 and r["steps"] == 300
        assert (r["backend_only_steps_per_s_cpu"] is None) == (r["step"] == "compiled")
        assert r["backend_only_steps_per_s_cpu"] is None or r["backend_only_steps_per_s_cpu"] > 0
        assert r["physics_rate_hz"] == 1000 and r["rate_ctrl_rate_hz"] == 500


@pytest.mark.parametrize("argv", [["sim", "--help"], ["bench", "--help"]])
def test_commands_have_help(capsys, argv):
    from tools.cli import main
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 0 and "usage" in capsys.readouterr().out


def test_quadgp_sim_rejects_bad_input(capsys):
    from tools.cli import main
    assert main(["sim", "--altitude", "nan"]) == 2
    assert main(["sim", "--params", "no-such-vehicle"]) == 2
    assert "bundled sets" in capsys.readouterr().err


# -- wind ---------------------------------------------------------------------------------------
def test_constant_wind_pushes_a_hovering_vehicle_downwind():
    from sitl.wind import WindConfig
    sim = Simulator(HB, noise="off", wind=WindConfig(mean=(2.0, 0.0, 0.0)))
    sim.reset(hover_state([0, 0, 5]))
    sim.set_rate_command(HB.mass * HB.gravity, (0, 0, 0))
    sim.advance(0.05)
    # air-relative velocity -2 m/s: rotor drag accelerates it downwind at 0.204 per m/s
    assert sim.x[7] / 0.05 == pytest.approx(0.204 * 2.0, rel=0.05)
    assert sim.truth.wind.tolist() == [2.0, 0.0, 0.0]


def test_gusts_have_the_configured_statistics_and_are_seeded():
    from sitl.wind import Wind, WindConfig
    cfg = WindConfig(mean=(1.0, 0.0, 0.0), gust_sigma=(0.5, 0.5, 0.2), gust_time_constant=0.05)
    w = Wind(cfg, 1e-3, seed=4)
    samples = np.array([w.step() for _ in range(100_000)])
    np.testing.assert_allclose(samples.mean(axis=0), cfg.mean, atol=0.05)
    np.testing.assert_allclose(samples.std(axis=0), cfg.gust_sigma, rtol=0.1)
    lag = int(cfg.gust_time_constant / 1e-3)    # autocorrelation exp(-1) one time constant apart
    g = samples[:, 0] - 1.0
    assert np.corrcoef(g[:-lag], g[lag:])[0, 1] == pytest.approx(math.exp(-1), abs=0.05)
    again = Wind(cfg, 1e-3, seed=4)
    assert [again.step() for _ in range(5)] == [tuple(s) for s in samples[:5]]
    with pytest.raises(ValueError, match="gust"):
        WindConfig(gust_sigma=(-1.0, 0.0, 0.0))


def _rk4_loop_step(fdm, thrusts, force_b, torque_b):
    """The RK4 step written as loops over the state (the form NativeFDM.step unrolls), airborne."""
    fx, fy, fz, tx, ty, tz = fdm._body_wrench(thrusts, force_b, torque_b)
    s, h = list(fdm.state), fdm.dt
    d = fdm._deriv

    def k(y):
        return d(y[0], y[1], y[2], y[3], y[7], y[8], y[9], fx, fy, fz, tx, ty, tz)
    y1 = s[3:13]
    k1 = k(y1)
    y2 = [a + 0.5 * h * b for a, b in zip(y1, k1)]
    k2 = k(y2)
    y3 = [a + 0.5 * h * b for a, b in zip(y1, k2)]
    k3 = k(y3)
    y4 = [a + h * b for a, b in zip(y1, k3)]
    k4 = k(y4)
    h6 = h / 6.0
    p = [s[i] + h6 * (y1[4 + i] + 2.0 * (y2[4 + i] + y3[4 + i]) + y4[4 + i]) for i in range(3)]
    out = p + [a + h6 * (b + 2.0 * (c + e) + f) for a, b, c, e, f in zip(y1, k1, k2, k3, k4)]
    n = math.sqrt(sum(c * c for c in out[3:7]))
    return out[:3] + [c / n for c in out[3:7]] + out[7:]


def test_unrolled_step_is_the_loop_form_bit_for_bit():
    """The unrolled RK4, drag and motor lag do the same operations in the same order as their loop
    forms: the same flight, bit for bit (not merely to 1e-9)."""
    params = load_params("hummingbird")
    rng = np.random.default_rng(7)
    fdm = NativeFDM(params, 1e-3)
    fdm.reset(hover_state([0.0, 0.0, 20.0]))
    aero = AeroModel(params)
    for _ in range(300):
        u = list(params.hover_thrust * rng.uniform(0.5, 1.5, size=4))
        f, t = tuple(rng.normal(scale=0.1, size=3)), tuple(rng.normal(scale=0.01, size=3))
        expected = _rk4_loop_step(fdm, u, f, t)
        fdm.step(u, f, t)
        assert fdm.state == expected
    # drag: the unrolled rotor sum against the per-rotor loop
    v, w, om = tuple(rng.normal(size=3)), tuple(rng.normal(size=3)), list(rng.uniform(300, 800, size=4))
    fx = fy = mx = my = mz = 0.0
    for (rx, ry, rz), o in zip(aero.rotors, om):
        a = abs(o)
        hx, hy = v[0] + w[1] * rz - w[2] * ry, v[1] + w[2] * rx - w[0] * rz
        gx, gy = -a * aero.c_d * hx, -a * aero.c_d * hy
        fx, fy = fx + gx, fy + gy
        mx += -rz * gy - a * aero.c_r * hx
        my += rz * gx - a * aero.c_r * hy
        mz += rx * gy - ry * gx
    (gfx, gfy, _), (gmx, gmy, gmz) = aero.wrench(v, w, om)
    lx, ly, _ = aero.lin
    qx, qy, _ = aero.quad
    assert gfx == fx - (lx * v[0] + qx * v[0] * abs(v[0])) and gfy == fy - (ly * v[1] + qy * v[1] * abs(v[1]))
    assert (gmx, gmy, gmz) == (mx, my, mz)
    # motor lag: one step against the loop form
    motors = MotorModel(params, 1e-3)
    motors.reset([params.hover_thrust] * 4)
    motors.set_thrust_command(list(params.hover_thrust * rng.uniform(0.2, 1.8, size=4)))
    s0, c = list(motors.state), list(motors.command)
    motors.step()
    for i in range(4):
        a = motors.alpha_up if c[i] > s0[i] else motors.alpha_down
        assert motors.state[i] == a * s0[i] + (1.0 - a) * c[i]
