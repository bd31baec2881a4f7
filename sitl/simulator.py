"""The truth simulator of the vehicle: physics + motors + rate controller + sensors (+ wind).

    sim = Simulator(load_params("hummingbird"), fdm="native", noise=NoiseConfig.off(), seed=0)
    sim.reset(hover_state([0, 0, 1]))              # or reset(): resting on the ground
    sim.set_rate_command(thrust_collective_n, body_rates_flu)
    measurements = sim.advance(0.5)                # fixed physics steps, 100 Hz measurements

One physics step (default 1 ms): the rate controller runs when due (default every 2 ms) on the
true body rates and sets the rotor thrust commands; the motors lag towards them; the drag of
sitl.aero is computed from the air-relative velocity; the backend (native rigid body or JSBSim)
integrates; a measurement is taken when due. A backend that models motors and aerodynamics itself
(rotorpy: ``fdm.includes``) gets the clamped rotor speed commands instead, and neither quadgp's
motor lag nor sitl.aero is applied on top of it. Time is an integer step count, so long runs do not
drift and the same seed gives the same run.

Ground contacts are judged here, on the truth: a contact faster than CRASH_SPEED or more tilted
than CRASH_TILT is a crash (``crash``, the first one, an :class:`Impact`); slower and more level
ones are touchdowns (``touchdown``, the last one). Both end at rest on the ground, so without
this a crash would read as a landing.
"""
from __future__ import annotations

import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from models.params import VehicleParams, load_params

from .aero import AeroModel
from .motors import MotorModel
from .physics import NativeFDM, contact_tilt, is_resting
from .rate_controller import RateController, RateGains
from .sensors import Measurement, NoiseConfig, StateSensor
from .wind import Wind, WindConfig

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SETTINGS_PATH = Path(__file__).with_name("simulator.toml")
_FALLBACK_TOLD = False             # the compiled step's fallback is reported once per process
CRASH_SPEED = 2.0                  # m/s: a ground contact faster than this is a crash
CRASH_TILT = math.radians(45.0)    # rad: a ground contact more tilted than this is a crash
FDMS = ("native", "jsbsim", "rotorpy")
NATIVE_STEPS = ("compiled", "python")   # the native backend's step: sitl/native_step.c or the Python modules
# The parameter set each backend flies when none is named: rotorpy's truth is rotorpy's own vehicle,
# and quadgp's rate controller and mixer must describe it (sitl.rotorpy_fdm.mismatches).
FDM_DEFAULT_PARAMS = {"native": "hummingbird", "jsbsim": "hummingbird", "rotorpy": "rotorpy_hummingbird"}


def default_params(fdm: str) -> str:
    """The bundled parameter set of ``fdm`` (see FDM_DEFAULT_PARAMS)."""
    if fdm not in FDM_DEFAULT_PARAMS:
        raise ValueError(f"unknown fdm {fdm!r}: use one of {', '.join(FDMS)}")
    return FDM_DEFAULT_PARAMS[fdm]


@dataclass(frozen=True)
class SimSettings:
    physics_rate: int
    rate_ctrl_rate: int
    sensor_rate: int
    gains: RateGains
    jsbsim: dict = field(default_factory=dict)
    rotorpy: dict = field(default_factory=dict)
    native_step: str = "compiled"    # [native] step: "compiled" (sitl/native_step.c) or "python"


def load_settings(path: str | Path | None = None) -> SimSettings:
    path = Path(path) if path is not None else SETTINGS_PATH
    try:
        d = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise ValueError(f"simulator settings file {path} not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML: {exc}") from exc
    try:
        r = d["rates"]
        return SimSettings(physics_rate=int(r["physics"]), rate_ctrl_rate=int(r["rate_controller"]),
                           sensor_rate=int(r["sensors"]), gains=RateGains.from_dict(d["rate_controller"]),
                           jsbsim=dict(d.get("jsbsim", {})), rotorpy=dict(d.get("rotorpy", {})),
                           native_step=_native_step(d.get("native", {}).get("step", "compiled")))
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{path}: {exc!r}; see sitl/simulator.toml for the expected sections") from exc


def _native_step(value: str) -> str:
    if value not in NATIVE_STEPS:
        raise ValueError(f"[native] step = {value!r}: use one of {', '.join(NATIVE_STEPS)}")
    return value


@dataclass(frozen=True)
class Impact:
    """A ground contact, as it happened (before the ground stopped the vehicle)."""
    t: float          # simulated s
    speed: float      # m/s, |v|
    v_z: float        # m/s, vertical (negative: downwards)
    tilt: float       # rad, body z from vertical
    crash: bool

    @property
    def text(self) -> str:
        return f"crash: impact {self.speed:.1f} m/s, tilt {math.degrees(self.tilt):.0f} deg"

    def as_dict(self) -> dict:
        return {"t": round(self.t, 6), "speed": round(self.speed, 4), "v_z": round(self.v_z, 4),
                "tilt_deg": round(math.degrees(self.tilt), 3), "crash": self.crash}


@dataclass(frozen=True)
class TrueState:
    t: float
    x: np.ndarray             # (13,) [p, q, v_world, w_body]
    rotor_speed: np.ndarray   # (4,) rad/s (NaN without a rotor-speed model)
    rotor_thrust: np.ndarray  # (4,) N, actual (lagged)
    on_ground: bool
    wind: np.ndarray          # (3,) m/s world
    crash: Impact | None = None   # the first crash so far


def _divisor(rate: int, physics_rate: int, what: str, minimum: int) -> int:
    if rate < minimum or physics_rate % rate:
        raise ValueError(f"{what} {rate} Hz must be >= {minimum} Hz and divide the physics rate "
                         f"{physics_rate} Hz exactly")
    return physics_rate // rate


class Simulator:
    """The vehicle's truth. See the module docstring and docs/interfaces.md."""

    def __init__(self, params: VehicleParams | str = "hummingbird", fdm: str = "native",
                 physics_rate: int | None = None, rate_ctrl_rate: int | None = None,
                 sensor_rate: int | None = None, noise: NoiseConfig | str | None = None,
                 drag: bool = True, wind: WindConfig | None = None, seed: int = 0,
                 settings: SimSettings | str | Path | None = None, native_step: str | None = None):
        self.params = load_params(params) if isinstance(params, (str, Path)) else params
        st = settings if isinstance(settings, SimSettings) else load_settings(settings)
        self.settings = st
        self.physics_rate = int(physics_rate or st.physics_rate)
        if self.physics_rate < 500:
            raise ValueError(f"physics_rate {self.physics_rate} Hz: use >= 500 Hz (1000 is the default)")
        self.dt = 1.0 / self.physics_rate
        self._rc_every = _divisor(int(rate_ctrl_rate or st.rate_ctrl_rate), self.physics_rate,
                                  "rate_ctrl_rate", 200)
        self._sensor_every = _divisor(int(sensor_rate or st.sensor_rate), self.physics_rate, "sensor_rate", 1)
        self.rate_ctrl_rate = self.physics_rate // self._rc_every
        self.sensor_rate = self.physics_rate // self._sensor_every
        self.noise = NoiseConfig.preset(noise) if isinstance(noise, str) else (noise or NoiseConfig())
        self.drag = bool(drag)
        self.wind_config = wind
        self.seed = int(seed)
        if fdm not in FDMS:
            raise ValueError(f"unknown fdm {fdm!r}: use one of {', '.join(FDMS)}")
        self.fdm_name = fdm
        self.motors = MotorModel(self.params, self.dt)
        self.rate_controller = RateController(self.params, st.gains)
        self.fdm = self._make_fdm(fdm)
        includes = getattr(self.fdm, "includes", frozenset())
        # a backend with its own motors takes the motors' (clamped rotor speed) commands
        self._fdm_motors = "motors" in includes
        self.aero = AeroModel(self.params)
        self._use_aero = (self.drag and "aero" not in includes
                          and (self.aero.has_rotor_drag or self.aero.has_body_drag))
        self._watch_contacts = not hasattr(self.fdm, "contact")   # NativeFDM records its own
        self.native_step = _native_step(native_step or st.native_step) if fdm == "native" else None
        self._compiled = self._compiled_step() if self.native_step == "compiled" else None
        self.reset()

    def _make_fdm(self, fdm: str):
        if fdm == "native":
            return NativeFDM(self.params, self.dt)
        if fdm == "rotorpy":
            from .rotorpy_fdm import RotorpyFDM  # imported only when asked for: an optional extra
            return RotorpyFDM(self.params, self.dt, self.settings.rotorpy, aero=self.drag)
        from .jsbsim_fdm import JSBSimFDM  # imported only when asked for: loads the engine
        return JSBSimFDM(self.params, self.dt, self.settings.jsbsim)

    def _compiled_step(self):
        """The C step on this simulator's objects; without gcc (or a failed build) the Python
        step, said once per process on stderr, since both give the same flight (sitl/native_step.py)."""
        from .native_step import CompileError, NativeStep
        try:
            return NativeStep(self.fdm, self.motors, self.rate_controller, self.aero, self._rc_every, self._use_aero)
        except (CompileError, OSError) as exc:
            global _FALLBACK_TOLD
            if not _FALLBACK_TOLD:
                print(f"sitl.simulator: {exc}; the native physics runs its Python step (the same flight, "
                      f"slower); [native] step = \"python\" in {SETTINGS_PATH.name} chooses it without this "
                      "message", file=sys.stderr, flush=True)
                _FALLBACK_TOLD = True
            self.native_step = "python"
            return None

    # -- commands ----------------------------------------------------------------------------
    def reset(self, x13=None) -> None:
        """x13 None: resting on the ground at the origin. In the air the rate command starts at
        hover thrust and zero rates, the rotors spinning at hover."""
        if x13 is not None:
            x13 = np.asarray(x13, dtype=float)
            if x13.shape != (13,) or not np.all(np.isfinite(x13)):
                raise ValueError(f"reset needs a finite 13-element state [p, q, v, w], got shape {x13.shape}")
        airborne = x13 is not None and not is_resting(x13)
        hover = self.params.hover_thrust if airborne else 0.0
        self.fdm.reset(x13, thrusts=[hover] * 4)
        self._k = 0
        seq = np.random.SeedSequence(self.seed)
        s_sensor, s_wind = seq.spawn(2)
        self.sensor = StateSensor(self.noise, seed=s_sensor)
        self.wind = (Wind(self.wind_config, self.dt, seed=int(s_wind.generate_state(1)[0]))
                     if self.wind_config is not None else None)
        self._wind_v = self.wind.velocity if self.wind else (0.0, 0.0, 0.0)
        self.motors.reset([hover] * 4)
        self._mode = "rates"
        self._thrust_cmd = 4 * hover
        self._rates_cmd = (0.0, 0.0, 0.0)
        self.crash: Impact | None = None
        self.touchdown: Impact | None = None
        self.fdm.contact = None

    def set_rate_command(self, thrust_collective_n: float, body_rates_flu) -> None:
        """Collective thrust (N) and body rates (FLU, rad/s) for the rate controller."""
        try:
            rates = tuple(map(float, body_rates_flu))     # each tick: no generator frames
            t = float(thrust_collective_n)
        except (TypeError, ValueError):
            rates, t = (), math.nan
        if len(rates) != 3 or not all(map(math.isfinite, (t, *rates))):
            raise ValueError(f"rate command needs a finite thrust and 3 finite rates, got "
                             f"{thrust_collective_n!r}, {body_rates_flu!r}")
        self._mode, self._thrust_cmd, self._rates_cmd = "rates", t, rates

    def set_rotor_command(self, thrusts) -> None:
        """Rotor thrusts (N) straight to the motors, bypassing the rate controller."""
        try:
            thrusts = [float(v) for v in thrusts]
        except (TypeError, ValueError):
            raise ValueError(f"rotor command needs 4 finite thrusts (N), got {thrusts!r}") from None
        if len(thrusts) != 4 or not all(math.isfinite(v) for v in thrusts):
            raise ValueError(f"rotor command needs 4 finite thrusts, got {thrusts!r}")
        self._mode = "rotors"
        self.motors.set_thrust_command(thrusts)

    # -- time --------------------------------------------------------------------------------
    def step(self) -> Measurement | None:
        """One physics step; returns the measurement if one fell due at the new time."""
        if self._compiled is not None:
            ms = self._advance_compiled(1)
            return ms[0] if ms else None
        fdm, motors = self.fdm, self.motors
        if self._mode == "rates" and self._k % self._rc_every == 0:
            motors.set_thrust_command(self.rate_controller.update(self._thrust_cmd, self._rates_cmd, fdm.rates()))
        wind = None
        if self._fdm_motors:
            if self.wind is not None:
                wind = self._wind_v = self.wind.step()
            fdm.step_rotors(motors.command, wind)
            return self._after_step()
        motors.step()
        if self.wind is not None:
            wind = self._wind_v = self.wind.step()
        airborne = not fdm.on_ground
        if self._use_aero:
            force, torque = self.aero.wrench(fdm.air_velocity_body(wind), fdm.rates(), motors.state)
            fdm.step(motors.thrusts(), force, torque)
        else:
            fdm.step(motors.thrusts())
        if self._watch_contacts and airborne and fdm.on_ground:
            # an FDM with its own compliant ground model (JSBSim's gear): the step onto the ground,
            # judged right after it (the gear has barely slowed the vehicle yet)
            p = fdm.state
            fdm.contact = (math.sqrt(p[7] ** 2 + p[8] ** 2 + p[9] ** 2), p[9], contact_tilt(p[3:7]))
        return self._after_step()

    def _after_step(self) -> Measurement | None:
        self._k += 1
        if self.fdm.contact is not None:
            self._judge_contact()
        if self._k % self._sensor_every == 0:
            return self.sensor.measure(self._k * self.dt, self.fdm.state)
        return None

    def _judge_contact(self) -> None:
        speed, v_z, tilt = self.fdm.contact
        self.fdm.contact = None
        impact = Impact(self._k * self.dt, speed, v_z, tilt, speed > CRASH_SPEED or tilt > CRASH_TILT)
        if impact.crash:
            if self.crash is None:
                self.crash = impact
        else:
            self.touchdown = impact

    def advance(self, duration: float) -> list[Measurement]:
        """Run round(duration / dt) physics steps; the measurements that fell due, in order."""
        if not (math.isfinite(duration) and duration >= 0):
            raise ValueError(f"advance needs a finite duration >= 0 s, got {duration!r}")
        if self._compiled is not None:
            return self._advance_compiled(int(round(duration * self.physics_rate)))
        out = []
        for _ in range(int(round(duration * self.physics_rate))):
            m = self.step()
            if m is not None:
                out.append(m)
        return out

    def _advance_compiled(self, n: int) -> list[Measurement]:
        """n steps of the C step (sitl/native_step.py), in runs that end at each measurement or
        contact, which are taken as in step(). The wind is drawn up front: its random stream is
        its own, so the draws are the same whenever they are made."""
        winds = [self.wind.step() for _ in range(n)] if self.wind is not None else None
        out, done, every = [], 0, self._sensor_every
        while done < n:
            todo = min(n - done, every - self._k % every)
            try:
                got = self._compiled.run(self._k, todo, self._mode == "rates", self._thrust_cmd, self._rates_cmd,
                                         winds[done:done + todo] if winds else None)
            except ValueError:
                self._k += self._compiled.failed_after
                raise
            done += got
            self._k += got
            if winds:
                self._wind_v = winds[done - 1]
            if self.fdm.contact is not None:
                self._judge_contact()
            if self._k % every == 0:
                out.append(self.sensor.measure(self._k * self.dt, self.fdm.state))
        return out

    # -- readouts ----------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self._k * self.dt

    @property
    def x(self) -> np.ndarray:
        return np.array(self.fdm.state, dtype=float)

    @property
    def on_ground(self) -> bool:
        return bool(self.fdm.on_ground)

    @property
    def truth(self) -> TrueState:
        rotors = self.fdm if self._fdm_motors else self.motors
        return TrueState(t=self.t, x=self.x, rotor_speed=np.array(rotors.rotor_speeds()),
                         rotor_thrust=np.array(rotors.thrusts()), on_ground=self.on_ground,
                         wind=np.array(self._wind_v, dtype=float), crash=self.crash)

    @property
    def command(self) -> tuple[str, float, tuple[float, float, float]]:
        """(mode 'rates'|'rotors', collective thrust N, body rates rad/s) last commanded."""
        return self._mode, self._thrust_cmd, self._rates_cmd
