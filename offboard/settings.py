"""The offboard process's settings, read in one place: the settings TOML ([mpc], [estimator],
[offboard]), the controller choice ("auto") and the residual model a controller flies with.

Used by the process (offboard.app), the harness and the experiment layer (tools/), so that every
flight of a controller is configured the same way.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, fields
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SETTINGS_DIR = Path(__file__).parent / "settings"
DEFAULT_SETTINGS = SETTINGS_DIR / "default.toml"
ANALYTIC_MODEL = "analytic"   # a "model" that is the parameter set's rotor-drag law, not a GP


class OffboardError(RuntimeError):
    """The flight cannot go on as asked; the message says what to do."""


@dataclass(frozen=True)
class OffboardSettings:
    """[offboard] in the settings file: timeouts and the shape of the flight around the mission."""

    link_timeout: float = 0.5          # s without telemetry: link lost, setpoints stop
    heartbeat_timeout: float = 0.0     # wall s to wait for the vehicle's first HEARTBEAT; 0: for ever
    arm_timeout: float = 120.0         # wall s to wait for a ground station to arm (without --arm)
    command_timeout: float = 0.5       # simulated s per COMMAND_LONG attempt
    command_retries: int = 4
    takeoff_timeout: float = 20.0      # simulated s for AUTO.TAKEOFF to reach the altitude
    land_timeout: float = 40.0         # simulated s for LAND to end disarmed on the ground
    climb_speed: float = 1.5           # m/s, peak speed of the leg to the reference start
    hold_before: float = 1.0           # s hover at the reference start before it runs
    hold_after: float = 2.0            # s hover at the reference end before HOLD
    fallback_max: float = 0.2          # s on the shifted last good solution before HOLD
    prestream: float = 0.2             # s of setpoints before asking for OFFBOARD
    mission_timeout: float = 1.0       # wall s per mission-protocol step (5 retries)
    keepalive: float = 0.5             # wall s between lockstep keep-alives while busy
    max_estimator_restarts: int = 3    # more restarts than this in one flight: it did not track (exit 5)
    max_tilt: float = 90.0             # deg, estimated tilt beyond which the flight did not track (exit 5)

    @classmethod
    def from_dict(cls, d: dict) -> "OffboardSettings":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise OffboardError(f"[offboard]: unknown keys {sorted(unknown)}; known: {sorted(names)}")
        ints = ("command_retries", "max_estimator_restarts")
        s = cls(**{k: (int(v) if k in ints else float(v)) for k, v in d.items()})
        for f in fields(cls):
            v = getattr(s, f.name)
            if f.name == "heartbeat_timeout" and v == 0:
                continue                          # wait for the vehicle for ever (started by hand, later)
            if not (math.isfinite(v) and v > 0) and f.name not in ("prestream", "max_estimator_restarts"):
                raise OffboardError(f"[offboard] {f.name} must be a finite positive number, got {v}")
        if s.max_estimator_restarts < 0:
            raise OffboardError(f"[offboard] max_estimator_restarts must be >= 0, got {s.max_estimator_restarts}")
        if not s.max_tilt < 180.0:
            raise OffboardError(f"[offboard] max_tilt is in degrees and must be below 180, got {s.max_tilt}")
        return s


def bundled_settings(vehicle: str | None = None) -> Path:
    """The bundled settings of a parameter set: ``settings/<vehicle>.toml`` where the defaults
    assume something that set lacks (rotorpy_hummingbird: no drag law, see that file), else
    ``default.toml``. Like PX4's airframe defaults: chosen by the vehicle, overridden by --settings."""
    own = SETTINGS_DIR / f"{vehicle}.toml" if vehicle else None
    return own if own is not None and own.is_file() else DEFAULT_SETTINGS


def settings_file(path: str | Path | None, vehicle: str | None = None) -> Path:
    """The settings a flight reads: the file given, else the vehicle's bundled one."""
    return Path(path) if path else bundled_settings(vehicle)


def read_settings(path: str | Path | None, vehicle: str | None = None):
    """(MPCSettings, EstimatorSettings, OffboardSettings) from one TOML file (``settings_file``)."""
    from .estimator import EstimatorSettings
    from .mpc import MPCError, MPCSettings
    path = settings_file(path, vehicle)
    if not path.is_file():
        raise OffboardError(f"no settings file {path}; the bundled one is {SETTINGS_DIR / 'default.toml'}")
    try:
        data = tomllib.loads(path.read_text())
        mpc = MPCSettings.load(path)
        est = EstimatorSettings.from_dict(data.get("estimator", {}))
        off = OffboardSettings.from_dict(data.get("offboard", {}))
    except (tomllib.TOMLDecodeError, MPCError, ValueError, TypeError) as exc:
        raise OffboardError(f"{path}: {exc}") from exc
    return mpc, est, off


@dataclass(frozen=True)
class ControllerChoice:
    """What a flight flies: the controller and its GP model file (None for nominal or the drag
    law), and a sentence saying why, for people."""
    controller: str
    model: str | None
    note: str


def choose_controller(controller: str = "auto", model: str | None = None,
                      vehicle: str | None = None) -> ControllerChoice:
    """The one "auto" rule: gp-ref when a GP model is at hand (``model``, or the shipped default
    if it was trained for ``vehicle``, the parameter set's name), else nominal, and say so. An
    explicit controller keeps the model as given (None: the shipped default for the GP
    controllers; :func:`load_residual` then checks that it fits the vehicle)."""
    from models import gp
    shipped = gp.default_model_path()
    if controller == "auto":
        if model:
            return ControllerChoice("gp-ref", model, f"gp-ref with the model {model}")
        if not shipped.is_file():
            return ControllerChoice("nominal", None, "nominal (no GP model is shipped and none was given: pass "
                                                     "--model FILE for gp-ref)")
        trained_for = model_vehicle(shipped)
        if vehicle is not None and trained_for != vehicle:
            return ControllerChoice("nominal", None, f"nominal (the shipped GP model is for the {trained_for!r} "
                                                     f"parameter set, this vehicle is {vehicle!r}: collect and "
                                                     "train one for it and pass --model FILE for gp-ref)")
        return ControllerChoice("gp-ref", str(shipped), f"gp-ref with the shipped model {shipped.name}")
    if controller == "nominal":
        return ControllerChoice("nominal", None, "nominal")
    if model is None:
        return ControllerChoice(controller, str(shipped), f"{controller} with the shipped model {shipped.name}")
    return ControllerChoice(controller, model, f"{controller} with the model {model}")


def model_vehicle(path: str | Path) -> str:
    """The parameter set a GP model file was trained for (its metadata's ``params``)."""
    from models import gp
    try:
        return gp.load_model(path).info.params
    except gp.GPModelError as exc:
        raise OffboardError(str(exc)) from exc


def load_residual(controller: str, model: str | None, params=None, allow_other_vehicle: bool = False,
                  warn=None):
    """The residual model of a controller: None for nominal; the parameter set's rotor-drag law
    for ``model="analytic"`` (needs ``params``); else the GP file ``model``, or the shipped default.
    Returns (residual, path or None).

    A GP trained for another parameter set than ``params`` is refused (a GP learns one vehicle's
    residual dynamics), unless ``allow_other_vehicle``: then ``warn(message)`` is called."""
    if controller == "nominal":
        return None, None
    if model == ANALYTIC_MODEL:
        if params is None:
            raise OffboardError('model "analytic" needs the vehicle parameter set')
        from models.residual import AnalyticDragResidual
        return AnalyticDragResidual(params), None
    from models import gp
    path = Path(model) if model else gp.default_model_path()
    if model is None and not path.is_file():
        raise OffboardError(f"controller {controller!r} needs a GP model and none is shipped yet "
                            f"({path} is missing): pass --model FILE (`quadgp train`) or use --controller nominal")
    try:
        residual = gp.load_model(path)
    except gp.GPModelError as exc:
        raise OffboardError(str(exc)) from exc
    trained_for = residual.info.params
    if params is not None and trained_for != params.name:
        what = (f"the GP model {path} was trained for the {trained_for!r} parameter set, and this flight flies "
                f"{params.name!r}")
        if not allow_other_vehicle:
            raise OffboardError(f"{what}: collect and train a model for this vehicle (`quadgp collect --params "
                                f"{params.name}`, `quadgp train`), fly --controller nominal, or pass "
                                "--allow-model-mismatch to fly it anyway")
        if warn is not None:
            warn(f"warning: {what} (--allow-model-mismatch): its corrections are another vehicle's")
    return residual, str(path)
