"""The body-rate controller and mixer (sitl/rate_controller.py) inside the simulator."""
import math

import numpy as np
import pytest

from models.dynamics import hover_state
from models.params import load_params
from sitl.rate_controller import Mixer
from sitl.simulator import Simulator

HB = load_params("hummingbird")


def _step_response(params, axis, amplitude, duration=0.4):
    sim = Simulator(params, noise="off", drag=False)
    sim.reset(hover_state([0, 0, 5]))
    rates = [0.0, 0.0, 0.0]
    rates[axis] = amplitude
    sim.set_rate_command(params.mass * params.gravity, rates)
    t, w = [], []
    for _ in range(int(duration * sim.physics_rate)):
        sim.step()
        t.append(sim.t)
        w.append(sim.x[10 + axis])
    return np.array(t), np.array(w)


# Yaw steps are smaller: the rotors' reaction torque (k_m T) gives little yaw authority, so a
# 1 rad/s yaw step saturates the mixer; the torrente set (k_m 0.013 m, J_z 0.06) cannot reach even
# 0.3 rad/s in 0.1 s at hover thrust (0.13 N m max, 2.1 rad/s^2), so its yaw is not in this test.
@pytest.mark.parametrize("params, axis, amp", [
    (HB, 0, 1.0), (HB, 1, 1.0), (HB, 2, 0.3), (HB, 0, -2.0),
    (load_params("torrente"), 0, 1.0), (load_params("torrente"), 1, -1.0),
], ids=["hb-roll", "hb-pitch", "hb-yaw", "hb-roll-neg", "torrente-roll", "torrente-pitch"])
def test_rate_step_rises_within_100ms_with_overshoot_below_20pc(params, axis, amp):
    t, w = _step_response(params, axis, amp)
    y = w / amp                                         # normalised response
    t90 = t[np.argmax(y >= 0.9)]
    assert y.max() >= 0.9 and t90 <= 0.1, f"rise to 90 % at {t90:.3f} s"
    assert y.max() < 1.2, f"overshoot {100 * (y.max() - 1):.1f} %"
    assert y[-1] == pytest.approx(1.0, abs=0.02)        # settles on the command (no steady error)


def test_collective_thrust_is_delivered():
    sim = Simulator(HB, noise="off", drag=False)
    sim.reset(hover_state([0, 0, 5]))
    sim.set_rate_command(1.5 * HB.mass * HB.gravity, (0, 0, 0))
    sim.advance(0.2)
    assert sum(sim.truth.rotor_thrust) == pytest.approx(1.5 * HB.mass * HB.gravity, rel=1e-6)


def test_mixer_exact_inside_limits():
    mix = Mixer(HB)
    wrench = np.array([7.0, 0.05, -0.03, 0.01])
    u = mix.mix(*wrench)
    np.testing.assert_allclose(HB.allocation @ u, wrench, atol=1e-12)


def test_mixer_sacrifices_yaw_before_roll_pitch_and_keeps_collective():
    mix = Mixer(HB)
    A = HB.allocation
    # hover collective, modest roll torque, huge yaw torque: yaw is cut, roll and thrust kept
    u = np.array(mix.mix(7.0, 0.2, 0.0, 5.0))
    T, tx, ty, tz = A @ u
    assert np.all(u >= 0) and np.all(u <= HB.max_thrust)
    assert (T, tx, ty) == pytest.approx((7.0, 0.2, 0.0), abs=1e-9)
    assert 0 < tz < 5.0
    # roll/pitch beyond what the rotors can give: scaled keeping direction, collective kept, no yaw
    u = np.array(mix.mix(7.0, 3.0, 1.5, 0.5))
    T, tx, ty, tz = A @ u
    assert T == pytest.approx(7.0, abs=1e-9)
    assert tx / ty == pytest.approx(2.0, rel=1e-9) and 0 < tx < 3.0
    assert tz == pytest.approx(0.0, abs=1e-12)
    assert min(u) == pytest.approx(0.0, abs=1e-12) or max(u) == pytest.approx(HB.max_thrust)
    # impossible collective: clipped to what four rotors give
    assert np.array(mix.mix(1e3, 0, 0, 0)) == pytest.approx([HB.max_thrust] * 4)
    assert mix.mix(-5.0, 0.1, 0.1, 0.1) == [0.0] * 4


def test_rate_command_rejects_nan():
    sim = Simulator(HB, noise="off")
    with pytest.raises(ValueError, match="finite"):
        sim.set_rate_command(math.nan, (0, 0, 0))
    with pytest.raises(ValueError, match="3 finite rates"):
        sim.set_rate_command(5.0, (0, 0))
    with pytest.raises(ValueError, match="4 finite"):
        sim.set_rotor_command([1, 2, 3])
    with pytest.raises(ValueError, match="4 finite"):
        sim.set_rotor_command(None)
    with pytest.raises(ValueError, match="finite thrust"):
        sim.set_rate_command("fast", 3.0)
    with pytest.raises(ValueError, match="13-element"):
        sim.reset([0.0] * 5)


def test_settings_file_errors_are_clear(tmp_path):
    from sitl.simulator import load_settings
    bad = tmp_path / "sim.toml"
    bad.write_text("[rates]\nphysics = 1000\nrate_controller = 500\nsensors = 100\n"
                   "[rate_controller]\ngains = [30.0, -1.0, 30.0]\n")
    with pytest.raises(ValueError, match="positive"):
        Simulator(HB, settings=bad)
    bad.write_text("[rates\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_settings(bad)
    with pytest.raises(ValueError, match="not found"):
        load_settings(tmp_path / "missing.toml")
    with pytest.raises(ValueError, match="divide the physics rate"):
        Simulator(HB, rate_ctrl_rate=300)
    with pytest.raises(ValueError, match=">= 500"):
        Simulator(HB, physics_rate=250)
