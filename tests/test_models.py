"""The shared models: parameter sets, quaternions, frames, nominal dynamics (numeric = symbolic)."""
import numpy as np
import pytest

from models import frames
from models import quaternion as quat
from models.dynamics import NominalModel, hover_state
from models.params import ParamsError, load_params


@pytest.mark.parametrize("name", ["hummingbird", "torrente"])
def test_param_sets_load(name):
    p = load_params(name)
    assert p.name == name
    assert p.max_thrust > p.hover_thrust
    # the allocation must reproduce the geometry: total thrust row, and torques from positions
    A = p.allocation
    assert np.allclose(A[0], 1.0)
    assert np.allclose(A[1], p.rotor_positions[:, 1])


def test_hummingbird_values():
    p = load_params("hummingbird")
    assert p.mass == pytest.approx(0.716)
    assert p.max_thrust == pytest.approx(8.54858e-6 * 838**2)
    assert p.layout == "+"


def test_torrente_matches_paper_eq1():
    """The 'x' layout reproduces the torque rows of the paper's eq. (1)."""
    p = load_params("torrente")
    h = p.arm_length * np.sqrt(0.5)
    A = p.allocation
    assert np.allclose(A[1], h * np.array([-1, -1, 1, 1]))
    assert np.allclose(A[2], h * np.array([-1, 1, 1, -1]))
    assert np.allclose(A[3], 0.013 * np.array([-1, 1, -1, 1]))


def test_bad_param_file(tmp_path):
    with pytest.raises(ParamsError, match="bundled sets"):
        load_params("no_such_vehicle")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = 'x'\nmass = [")
    with pytest.raises(ParamsError, match="TOML"):
        load_params(bad)
    missing = tmp_path / "missing.toml"
    missing.write_text("name = 'x'\nmass = 1.0\n")
    with pytest.raises(ParamsError):
        load_params(missing)


def test_quaternion_basics():
    rng = np.random.default_rng(1)
    q = quat.normalize(rng.normal(size=4))
    R = quat.rot_matrix(q)
    assert np.allclose(R @ R.T, np.eye(3))
    assert np.allclose(quat.q_mul(q, quat.q_conj(q)), [1, 0, 0, 0])
    v = rng.normal(size=3)
    assert np.allclose(quat.rotate_inv(q, quat.rotate(q, v)), v)
    qq = quat.from_rot_matrix(R)
    assert np.allclose(quat.rot_matrix(qq), R)
    e = np.array([0.1, -0.2, 0.3])
    assert np.allclose(quat.to_euler(quat.from_euler(*e)), e)
    # a 90 degree yaw takes body x onto world y
    assert np.allclose(quat.rotate(quat.from_euler(0, 0, np.pi / 2), [1, 0, 0]), [0, 1, 0])


def test_frames_round_trip():
    rng = np.random.default_rng(2)
    T = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
    F = np.diag([1.0, -1.0, -1.0])
    for _ in range(10):
        q = quat.normalize(rng.normal(size=4))
        qn = frames.q_enu_flu_to_ned_frd(q)
        assert np.allclose(quat.rot_matrix(qn), T @ quat.rot_matrix(q) @ F)
        back = frames.q_ned_frd_to_enu_flu(qn)
        assert np.allclose(back, q if q[0] >= 0 else -q)
    lat, lon, alt = frames.enu_to_geodetic([10.0, 20.0, 5.0], 47.0, 8.0, 400.0)
    assert np.allclose(frames.geodetic_to_enu(lat, lon, alt, 47.0, 8.0, 400.0), [10, 20, 5], atol=1e-6)


@pytest.mark.parametrize("name", ["hummingbird", "torrente"])
def test_numeric_and_casadi_dynamics_agree(name):
    model = NominalModel(load_params(name))
    f_sym = model.casadi_f()
    F_sym = model.casadi_rk4(0.02)
    rng = np.random.default_rng(3)
    for _ in range(20):
        x = np.concatenate([rng.normal(size=3), quat.normalize(rng.normal(size=4)),
                            3 * rng.normal(size=3), 2 * rng.normal(size=3)])
        u = rng.uniform(0, model.params.max_thrust, size=4)
        d = rng.normal(size=3)
        assert np.abs(np.array(f_sym(x, u, d)).ravel() - model.f(x, u, d)).max() < 1e-9
        assert np.abs(np.array(F_sym(x, u, d)).ravel() - model.rk4(x, u, 0.02, d)).max() < 1e-9


def test_nominal_hover_free_fall_and_torque():
    p = load_params("hummingbird")
    model = NominalModel(p)
    x = hover_state([0, 0, 1])
    assert np.allclose(model.f(x, model.u_hover), 0.0, atol=1e-12)
    xdot = model.f(x, np.zeros(4))
    assert xdot[9] == pytest.approx(-p.gravity)
    du = np.array([0.1, 0.0, -0.1, 0.0])  # front up, back down: pitch torque
    tau = p.allocation[1:] @ du
    xdot = model.f(x, model.u_hover + du)
    assert np.allclose(xdot[10:13], tau / np.array(p.inertia))
    # the correction enters as a body-frame acceleration rotated into the world
    xq = hover_state([0, 0, 1], yaw=np.pi / 2)
    xdot = model.f(xq, model.u_hover, np.array([1.0, 0.0, 0.0]))
    assert np.allclose(xdot[7:10], [0.0, 1.0, 0.0])
