"""The rotorpy flight-dynamics backend: UPenn's multirotor model as a truth nobody here wrote.

rotorpy (``pip install -e '.[rotorpy]'``) models what quadgp's own law (sitl.aero) lacks: rotor
drag with its own coefficients (k_d), induced inflow in a climb (k_z), translational lift (k_h),
parasitic body drag (c_D |v| v), rotor flapping (k_flap), and its own first-order motors (tau_m).
This backend therefore *includes* motors and aerodynamics (``includes``): the Simulator does not
apply quadgp's MotorModel lag or sitl.aero on top. quadgp's rate controller and mixer stay in
front: they give rotor thrust commands, the Simulator's MotorModel turns them into clamped rotor
speed commands (its ESC stage, the same k_f as rotorpy's k_eta by the parameter check), and rotorpy
receives those speed commands (its ``cmd_motor_speeds`` abstraction; its own ``cmd_ctbr`` rate
loop, a 1/s gain, is not used).

Integration. rotorpy's ``Multirotor.step`` integrates its ODE with scipy's solve_ivp (adaptive
RK45 restarted every step): ~35x slower than the native backend. Per 1 ms step this backend
instead (1) advances the rotor speeds with the exact solution of rotorpy's motor law
w' = (w_cmd - w) / tau_m (command held over the step), (2) evaluates rotorpy's own body wrench
(``Multirotor.compute_body_wrench``: thrust, aerodynamics, yaw moments) at the new rotor speeds,
the air-relative body velocity and the body rates, and (3) integrates the rigid body (the same
Newton-Euler equations as rotorpy's ``_s_dot_fn``) with the native backend's RK4, wrench held over
the step, as the native backend holds the thrusts and sitl.aero's drag. tests/test_rotorpy.py
checks the result against rotorpy's own ``Multirotor.step`` in forward flight.

Ground: rotorpy's own ground handling is off (it damps horizontal velocity by a fixed factor
every step); the native backend's contact is used (resting until the net force lifts, inelastic
touchdown, settling level), so every backend lands alike.

Frames: rotorpy is z-up with an x-forward, y-left, z-up body, like quadgp, so forces, moments,
rates and body velocities pass unchanged. Its quaternions are scalar-last (x, y, z, w); the only
place they meet quadgp's (w, x, y, z) is :func:`to_rotorpy_state` / :func:`x13_from_rotorpy` here.
Its rotors are numbered differently: :func:`rotor_map` matches quadgp's rotor i to rotorpy's rotor
by hub position, and :func:`mismatches` refuses a parameter set whose allocation, mass, inertia or
rotor limits differ from rotorpy's vehicle (quadgp's mixer must know the vehicle it flies).
"""
from __future__ import annotations

import importlib
import math

import numpy as np

from models.params import VehicleParams

from .physics import NativeFDM

VEHICLES = ("hummingbird", "crazyflie", "crazyfliebrushless", "px4_sihsim_quadx")
POSITION_TOL = 1e-6   # m: hub positions that agree to this are the same rotor
REL_TOL = 1e-9        # relative tolerance of the parameter check (the converter copies values)


def require_rotorpy():
    """rotorpy's multirotor module. A ValueError (what the SITL and the commands report as a setup
    error, not a crash) naming the extra when the package is not installed."""
    try:
        import rotorpy.vehicles.multirotor as multirotor  # noqa: PLC0415
    except ImportError as exc:
        raise ValueError("the rotorpy backend (--fdm rotorpy) needs the rotorpy package: "
                         "pip install -e '.[rotorpy]' (or pip install 'rotorpy>=3,<4')") from exc
    return multirotor


def rotorpy_params(vehicle: str = "hummingbird") -> dict:
    """rotorpy's parameter dictionary of a vehicle (rotorpy.vehicles.<vehicle>_params.quad_params)."""
    if vehicle not in VEHICLES:
        raise ValueError(f"unknown rotorpy vehicle {vehicle!r}: use one of {', '.join(VEHICLES)}")
    require_rotorpy()
    return dict(importlib.import_module(f"rotorpy.vehicles.{vehicle}_params").quad_params)


def rotor_positions(quad_params: dict) -> np.ndarray:
    """rotorpy's rotor hub positions (n, 3), body frame, in rotorpy's rotor order."""
    return np.array([np.asarray(r, float) for r in quad_params["rotor_pos"].values()])


def rotor_map(params: VehicleParams, quad_params: dict) -> tuple[int, ...]:
    """For each quadgp rotor i, the index of the rotorpy rotor at the same hub position."""
    theirs = rotor_positions(quad_params)
    if len(theirs) != 4:
        raise ValueError(f"rotorpy vehicle has {len(theirs)} rotors; quadgp flies quadrotors")
    out = []
    for i, r in enumerate(params.rotor_positions):
        d = np.linalg.norm(theirs - r, axis=1)
        j = int(np.argmin(d))
        if d[j] > POSITION_TOL:
            raise ValueError(f"quadgp rotor {i} at {np.round(r, 4).tolist()} m has no rotorpy rotor there "
                             f"(rotorpy's hubs: {np.round(theirs, 4).tolist()})")
        out.append(j)
    if sorted(out) != [0, 1, 2, 3]:
        raise ValueError(f"rotor map {out} is not a permutation")
    return tuple(out)


def allocation_quadgp(params: VehicleParams) -> np.ndarray:
    """[T, tau_x, tau_y, tau_z] = A @ w^2 in quadgp's rotor order (rotor speeds squared)."""
    if params.motor_constant is None:
        raise ValueError(f"vehicle {params.name!r} has no rotor-speed model (rotor.motor_constant)")
    return params.allocation * params.motor_constant


def allocation_rotorpy(quad_params: dict, order: tuple[int, ...]) -> np.ndarray:
    """rotorpy's own allocation (its Multirotor.f_to_TM times k_eta: rotor speeds squared to
    thrust and body torques), columns taken in quadgp's rotor order ``order``."""
    multirotor = require_rotorpy()
    m = multirotor.Multirotor(quad_params)
    return (m.f_to_TM * m.k_eta)[:, list(order)]


def mismatches(params: VehicleParams, quad_params: dict, order: tuple[int, ...] | None = None) -> list[str]:
    """What differs between a quadgp parameter set and rotorpy's vehicle (empty: they agree).
    ``order`` is the rotor map to check (default: matched by hub position)."""
    out = []
    try:
        order = rotor_map(params, quad_params) if order is None else tuple(order)
    except ValueError as exc:
        return [str(exc)]
    close = lambda a, b: bool(np.allclose(a, b, rtol=REL_TOL, atol=0.0))  # noqa: E731
    if not close(params.mass, quad_params["mass"]):
        out.append(f"mass {params.mass} kg vs rotorpy {quad_params['mass']} kg")
    J = (quad_params["Ixx"], quad_params["Iyy"], quad_params["Izz"])
    if not close(params.inertia, J) or any(quad_params.get(k, 0.0) for k in ("Ixy", "Ixz", "Iyz")):
        out.append(f"inertia {list(params.inertia)} vs rotorpy diag {list(J)} (off-diagonal terms unsupported)")
    if not close(params.gravity, 9.81):
        out.append(f"gravity {params.gravity} vs rotorpy's 9.81 m/s^2")
    if params.motor_constant is None:
        out.append("no rotor-speed model (rotor.motor_constant): rotorpy takes rotor speed commands")
        return out
    A_q, A_r = allocation_quadgp(params), allocation_rotorpy(quad_params, order)
    if not np.allclose(A_q, A_r, rtol=1e-6, atol=1e-12 * np.abs(A_r).max()):
        out.append("allocation (rotor speed^2 -> thrust, torques) differs: rotor order, spin, arm geometry "
                   f"or k_eta/k_m; quadgp\n{A_q}\nrotorpy (map {list(order)})\n{A_r}")
    if not close(params.max_rotor_speed, quad_params["rotor_speed_max"]) or \
            not close(params.min_rotor_speed, quad_params["rotor_speed_min"]):
        out.append(f"rotor speed range [{params.min_rotor_speed}, {params.max_rotor_speed}] vs rotorpy "
                   f"[{quad_params['rotor_speed_min']}, {quad_params['rotor_speed_max']}] rad/s")
    return out


# -- the state at the boundary ----------------------------------------------------------------
def to_rotorpy_state(x13, rotor_speeds, order: tuple[int, ...], wind=(0.0, 0.0, 0.0)) -> dict:
    """quadgp x13 [p, q(w,x,y,z), v, w] + rotor speeds (quadgp order) -> rotorpy's state dict."""
    x = np.asarray(x13, float)
    speeds = np.zeros(4)
    speeds[list(order)] = rotor_speeds
    return {"x": x[0:3].copy(), "v": x[7:10].copy(), "q": np.array([x[4], x[5], x[6], x[3]]),
            "w": x[10:13].copy(), "wind": np.asarray(wind, float).copy(), "rotor_speeds": speeds}


def x13_from_rotorpy(state: dict) -> np.ndarray:
    """rotorpy's state dict -> quadgp x13 (quaternion to scalar-first)."""
    qx, qy, qz, qw = (float(c) for c in state["q"])
    return np.concatenate([state["x"], [qw, qx, qy, qz], state["v"], state["w"]]).astype(float)


class RotorpyFDM:
    """rotorpy's wrench and motors on the native rigid body + ground (see the module docstring).
    The NativeFDM interface (state, on_ground, rates, air_velocity_body, reset), stepped with
    rotor speed commands instead of thrusts: ``includes`` says so to the Simulator."""

    name = "rotorpy"
    includes = frozenset({"motors", "aero"})

    def __init__(self, params: VehicleParams, dt: float, settings: dict | None = None, aero: bool = True):
        s = dict(settings or {})
        unknown = set(s) - {"vehicle"}
        if unknown:
            raise ValueError(f"[rotorpy] settings: unknown keys {sorted(unknown)}; known: ['vehicle']")
        self.vehicle = str(s.get("vehicle", "hummingbird"))
        multirotor = require_rotorpy()
        self.quad_params = qp = rotorpy_params(self.vehicle)
        bad = mismatches(params, qp)
        if bad:
            raise ValueError(
                f"parameter set {params.name!r} does not describe rotorpy's {self.vehicle} (quadgp's rate "
                f"controller and mixer must know the vehicle they fly): {'; '.join(bad)}. Use the parameter set "
                f"rotorpy_{self.vehicle} (--params; quadgp sitl: --vehicle), written by "
                f"`quadgp params from-rotorpy {self.vehicle}`")
        self.params, self.dt = params, dt
        self.order = rotor_map(params, qp)
        self.model = multirotor.Multirotor(qp, aero=bool(aero), enable_ground=False)
        self._lo, self._hi = float(qp["rotor_speed_min"]), float(qp["rotor_speed_max"])
        # exact discretisation of w' = (w_cmd - w) / tau_m over dt, command held
        self._a = math.exp(-dt / qp["tau_m"]) if qp["tau_m"] > 0 else 0.0
        self.body = NativeFDM(params, dt)
        self._speeds = [0.0] * 4   # rotor speeds, rad/s, quadgp order
        self._order = list(self.order)

    # -- state -----------------------------------------------------------------------------
    def reset(self, x13=None, thrusts=(0.0, 0.0, 0.0, 0.0)) -> None:
        """As NativeFDM.reset; the rotors start in steady state at ``thrusts`` (N)."""
        self.body.reset(x13)
        k = self.params.motor_constant
        self._speeds = [min(max(math.sqrt(max(t, 0.0) / k), self._lo), self._hi) for t in thrusts]

    @property
    def state(self) -> list[float]:
        return self.body.state

    @property
    def on_ground(self) -> bool:
        return self.body.on_ground

    @property
    def contact(self) -> tuple[float, float, float] | None:
        """The rigid body's last ground contact (the native ground model), for the crash verdict."""
        return self.body.contact

    @contact.setter
    def contact(self, value) -> None:
        self.body.contact = value

    def rates(self) -> tuple[float, float, float]:
        return self.body.rates()

    def air_velocity_body(self, wind_world=None) -> tuple[float, float, float]:
        return self.body.air_velocity_body(wind_world)

    def rotor_speeds(self) -> list[float]:
        return list(self._speeds)

    def thrusts(self) -> list[float]:
        """Each rotor's k_eta w^2, N (rotorpy adds translational lift on top in its wrench)."""
        k = self.params.motor_constant
        return [k * w * w for w in self._speeds]

    # -- dynamics --------------------------------------------------------------------------
    def wrench(self, wind_world=None) -> tuple[np.ndarray, np.ndarray]:
        """rotorpy's body force and moment (FLU, about the centre of mass) at the current state."""
        speeds = np.empty(4)
        speeds[self._order] = self._speeds
        v_air = np.array(self.body.air_velocity_body(wind_world))
        return self.model.compute_body_wrench(np.array(self.body.rates()), speeds, v_air)

    def step_rotors(self, speed_commands, wind_world=None) -> None:
        """Advance dt with rotor speed commands (rad/s, quadgp order) held over the step."""
        a, lo, hi = self._a, self._lo, self._hi
        s = self._speeds
        for i, c in enumerate(speed_commands):
            c = lo if c < lo else hi if c > hi else c
            s[i] = c + (s[i] - c) * a
        force, moment = self.wrench(wind_world)
        self.body.step((0.0, 0.0, 0.0, 0.0), tuple(float(f) for f in force), tuple(float(m) for m in moment))
