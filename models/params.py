"""Vehicle parameter sets, loaded from TOML data files (models/params/*.toml).

A parameter set is data, not code: add a vehicle by writing a TOML file and passing its path
(or the name of a bundled file) to :func:`load_params`.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

PARAMS_DIR = Path(__file__).parent / "params"


class ParamsError(ValueError):
    """A parameter file is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class VehicleParams:
    name: str
    mass: float
    inertia: tuple[float, float, float]
    arm_length: float
    layout: str
    gravity: float
    max_thrust: float                      # N per rotor
    moment_constant: float                 # yaw torque per newton of thrust, m
    spin: tuple[int, int, int, int]
    motor_constant: float | None = None    # k_f; None: no rotor-speed model (thrust lag only)
    max_rotor_speed: float | None = None
    min_rotor_speed: float = 0.0
    time_constant_up: float = 0.0
    time_constant_down: float = 0.0
    rotor_drag_coefficient: float = 0.0
    rolling_moment_coefficient: float = 0.0
    linear_drag: tuple[float, float, float] = (0.0, 0.0, 0.0)
    quadratic_drag: tuple[float, float, float] = (0.0, 0.0, 0.0)
    description: str = ""
    source: str = ""
    rotor_positions: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "rotor_positions", _rotor_positions(self.layout, self.arm_length))

    # Derived quantities ---------------------------------------------------------------------
    @property
    def J(self) -> np.ndarray:
        return np.diag(self.inertia)

    @property
    def hover_thrust(self) -> float:
        """Thrust per rotor at hover, N."""
        return self.mass * self.gravity / 4.0

    @property
    def max_collective_thrust(self) -> float:
        return 4.0 * self.max_thrust

    @property
    def allocation(self) -> np.ndarray:
        """4x4 matrix A with [T_sum, tau_x, tau_y, tau_z] = A @ [T_0..T_3] (body FLU)."""
        x, y = self.rotor_positions[:, 0], self.rotor_positions[:, 1]
        return np.vstack([np.ones(4), y, -x, np.asarray(self.spin, float) * self.moment_constant])

    def thrust_from_speed(self, w):
        if self.motor_constant is None:
            return w
        return self.motor_constant * np.asarray(w) ** 2

    def speed_from_thrust(self, thrust):
        if self.motor_constant is None:
            return thrust
        return np.sqrt(np.maximum(thrust, 0.0) / self.motor_constant)


def _rotor_positions(layout: str, arm: float) -> np.ndarray:
    """Rotor hub positions in the body frame (x fwd, y left, z up), rotors 0..3."""
    if layout == "+":
        # front, left, back, right (RotorS hummingbird order)
        xy = [(arm, 0.0), (0.0, arm), (-arm, 0.0), (0.0, -arm)]
    elif layout == "x":
        # front-right, back-right, back-left, front-left (data_driven_mpc order)
        h = arm * math.cos(math.pi / 4)
        xy = [(h, -h), (-h, -h), (-h, h), (h, h)]
    else:
        raise ParamsError(f"unknown layout {layout!r}: use '+' or 'x'")
    return np.array([[x, y, 0.0] for x, y in xy])


def available_params() -> list[str]:
    return sorted(p.stem for p in PARAMS_DIR.glob("*.toml"))


def load_params(name_or_path: str | Path = "hummingbird") -> VehicleParams:
    """Load a bundled parameter set by name (``hummingbird``, ``torrente``) or a TOML file path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = PARAMS_DIR / f"{name_or_path}.toml"
    if not path.is_file():
        raise ParamsError(
            f"no vehicle parameter file {str(name_or_path)!r}; bundled sets: {', '.join(available_params())}"
        )
    try:
        data = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ParamsError(f"{path}: not valid TOML: {exc}") from exc
    try:
        return _from_dict(data, str(path))
    except (KeyError, TypeError, ValueError) as exc:
        raise ParamsError(f"{path}: {exc}") from exc


def _from_dict(d: dict, source: str) -> VehicleParams:
    rotor = d["rotor"]
    drag = d.get("drag", {})
    k_f = rotor.get("motor_constant")
    w_max = rotor.get("max_rotor_speed")
    if k_f is not None:
        if w_max is None:
            raise ValueError("rotor.motor_constant needs rotor.max_rotor_speed")
        max_thrust = k_f * w_max**2
    else:
        max_thrust = rotor["max_thrust"]
    inertia = tuple(float(v) for v in d["inertia"])
    spin = tuple(int(s) for s in rotor["spin"])
    if len(inertia) != 3 or len(spin) != 4 or any(s not in (-1, 1) for s in spin):
        raise ValueError("inertia needs 3 values and rotor.spin 4 values of +1/-1")
    p = VehicleParams(
        name=d["name"],
        mass=float(d["mass"]),
        inertia=inertia,
        arm_length=float(d["arm_length"]),
        layout=d["layout"],
        gravity=float(d.get("gravity", 9.81)),
        max_thrust=float(max_thrust),
        moment_constant=float(rotor["moment_constant"]),
        spin=spin,
        motor_constant=None if k_f is None else float(k_f),
        max_rotor_speed=None if w_max is None else float(w_max),
        min_rotor_speed=float(rotor.get("min_rotor_speed", 0.0)),
        time_constant_up=float(rotor.get("time_constant_up", 0.0)),
        time_constant_down=float(rotor.get("time_constant_down", 0.0)),
        rotor_drag_coefficient=float(rotor.get("rotor_drag_coefficient", 0.0)),
        rolling_moment_coefficient=float(rotor.get("rolling_moment_coefficient", 0.0)),
        linear_drag=tuple(float(v) for v in drag.get("linear", (0, 0, 0))),
        quadratic_drag=tuple(float(v) for v in drag.get("quadratic", (0, 0, 0))),
        description=d.get("description", ""),
        source=source,
    )
    if p.mass <= 0 or min(p.inertia) <= 0 or p.max_thrust <= p.hover_thrust:
        raise ValueError("mass and inertia must be positive and max thrust above hover thrust")
    return p
