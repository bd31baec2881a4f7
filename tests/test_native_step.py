"""The compiled native physics step (sitl/native_step.c) against the Python step it replaces."""
import numpy as np
import pytest

from models.dynamics import hover_state
from models.params import load_params
from sitl import native_step
from sitl.simulator import SETTINGS_PATH, Simulator, load_settings
from sitl.wind import WindConfig


def _command(sim, z_ref: float, wobble: float, t: float):
    """A little altitude-and-level controller on the truth (the flight test's, not the vehicle's):
    collective thrust towards z_ref, body rates levelling the vehicle, plus a wobble of rates."""
    x = sim.x
    qw, qx, qy, qz = x[3:7]
    roll = np.arctan2(2 * (qw * qx + qy * qz), 1 - 2 * (qx * qx + qy * qy))
    pitch = np.arcsin(np.clip(2 * (qw * qy - qz * qx), -1, 1))
    W = sim.params.mass * sim.params.gravity
    vz_ref = np.clip(1.5 * (z_ref - x[2]), -0.5, 1.0)
    thrust = W * (1.0 + 0.8 * (vz_ref - x[9])) / max(np.cos(roll) * np.cos(pitch), 0.5)
    w = wobble * np.array([np.sin(7 * t), np.cos(5 * t), 0.5 * np.sin(3 * t)])
    return thrust, (-6 * roll + w[0], -6 * pitch + w[1], w[2])


def _flight(step: str, params: str = "hummingbird", **kw):
    """A flight-like sequence on the truth: resting under too little thrust, a take-off, wobbling
    flight at 1.5 m, a descent to a touchdown, resting, a second take-off, a flip and a crash, then
    rotor commands in single steps. Returns the truth every 10 ms, the measurements, the rotor
    speeds and the simulator."""
    sim = Simulator(params, noise="paper", seed=11, native_step=step, **kw)
    W = sim.params.mass * sim.params.gravity
    xs, ms, rotors = [], [], []

    def fly(seconds, command):
        for _ in range(int(round(seconds / 0.01))):
            sim.set_rate_command(*command())
            ms.extend(m.x for m in sim.advance(0.01))
            xs.append(sim.x)
            rotors.append(sim.truth.rotor_speed)

    fly(0.5, lambda: (0.5 * W, (0.0, 0.0, 0.0)))                      # resting: too little thrust
    fly(4.0, lambda: _command(sim, 1.5, 1.0, sim.t))                  # take-off, wobbling flight
    fly(5.0, lambda: _command(sim, -0.5, 0.2, sim.t))                 # down at 0.5 m/s: touchdown
    fly(0.5, lambda: (0.5 * W, (0.0, 0.0, 0.0)))                      # resting
    fly(1.0, lambda: _command(sim, 2.0, 0.0, sim.t))                  # second take-off
    fly(0.5, lambda: (1.6 * W, (3.0, 1.0, 0.0)))                      # flip over ...
    fly(3.0, lambda: (0.1 * W, (0.0, 0.0, 0.0)))                      # ... and crash
    sim.set_rotor_command([1.3 * sim.params.hover_thrust] * 4)
    for _ in range(300):                                              # rotor mode, single steps
        sim.step()
        xs.append(sim.x)
    return np.array(xs), np.array(ms), np.array(rotors), sim


@pytest.mark.parametrize("kw", [{}, {"wind": WindConfig((2.0, -1.0, 0.0), (0.6, 0.6, 0.3))},
                                {"params": "torrente"}, {"drag": False}], ids=["drag", "wind", "torrente", "no-drag"])
def test_compiled_step_equals_the_python_step(kw):
    a, ma, ra, sa = _flight("python", **kw)
    b, mb, rb, sb = _flight("compiled", **kw)
    assert sb.native_step == "compiled" and sa.native_step == "python"
    np.testing.assert_allclose(b, a, rtol=0, atol=1e-9)
    np.testing.assert_allclose(mb, ma, rtol=0, atol=1e-9)
    np.testing.assert_allclose(rb, ra, rtol=0, atol=1e-9)
    # the sequence did what it says: a touchdown (rested, took off again) and a crash
    assert sa.touchdown is not None and sa.crash is not None
    assert (sb.touchdown.t, sb.crash.t) == (sa.touchdown.t, sa.crash.t)
    assert sb.crash.speed == pytest.approx(sa.crash.speed, abs=1e-9)
    # the same operations in the same order: in fact equal, bit for bit (stated in docs/sitl-physics.md)
    assert np.array_equal(a, b) and np.array_equal(ma, mb)


def test_compiled_step_is_deterministic():
    a, ma, _, _ = _flight("compiled")
    b, mb, _, _ = _flight("compiled")
    assert np.array_equal(a, b) and np.array_equal(ma, mb)


def test_paths_mix_step_by_step():
    """The state of record stays in the Python objects: switching paths mid-flight changes nothing."""
    params = load_params("hummingbird")
    ref = Simulator(params, noise="paper", seed=2, native_step="python")
    mixed = Simulator(params, noise="paper", seed=2, native_step="compiled")
    for sim in (ref, mixed):
        sim.reset(hover_state([0.0, 0.0, 3.0]))
        sim.set_rate_command(params.mass * params.gravity, (0.4, -0.2, 0.3))
    for i in range(40):
        ref.advance(0.005)
        if i % 2:
            mixed.advance(0.005)
        else:
            mixed.native_step, compiled, mixed._compiled = "python", mixed._compiled, None
            mixed.advance(0.005)                         # the Python step on the same objects
            mixed.native_step, mixed._compiled = "compiled", compiled
    assert ref.x.tolist() == mixed.x.tolist()


def test_the_setting_chooses_the_path(tmp_path):
    assert load_settings().native_step == "compiled"
    bad = tmp_path / "sim.toml"
    bad.write_text(SETTINGS_PATH.read_text().replace('step = "compiled"', 'step = "fast"'))
    with pytest.raises(ValueError, match=r"\[native\] step"):
        load_settings(bad)
    with pytest.raises(ValueError, match=r"\[native\] step"):
        Simulator("hummingbird", native_step="fast")
    assert Simulator("hummingbird", fdm="jsbsim").native_step is None


def test_without_gcc_the_python_step_runs_and_says_so(monkeypatch, capsys):
    from models import cbuild
    monkeypatch.setattr(cbuild.shutil, "which", lambda name: None)
    monkeypatch.setattr(cbuild, "cache_dir", lambda: native_step.Path("/nonexistent-quadgp-cache"))
    import sitl.simulator as simulator
    monkeypatch.setattr(simulator, "_FALLBACK_TOLD", False)
    sim = Simulator("hummingbird", native_step="compiled")
    Simulator("hummingbird", native_step="compiled")
    assert sim.native_step == "python"
    err = capsys.readouterr().err
    assert err.count("gcc not found") == 1 and '[native] step = "python"' in err


def test_build_is_cached_by_source_hash(tmp_path):
    so = native_step.build(cache=tmp_path)
    assert so.exists() and native_step.build(cache=tmp_path) == so
    other = native_step.build(native_step.SOURCE.read_text() + "\n/* changed */\n", cache=tmp_path)
    assert other != so
    with pytest.raises(native_step.CompileError, match="gcc failed"):
        native_step.build("this is not C", cache=tmp_path)
