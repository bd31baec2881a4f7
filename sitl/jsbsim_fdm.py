"""The JSBSim flight-dynamics backend: the same vehicle in an independent 6-DoF engine.

An aircraft XML is generated from the parameter set (mass, inertia, four ground contacts below
the rotor hubs); the rotor thrusts act as four external forces at the hub positions, the rotor
reaction (yaw) torques and the drag of sitl.aero as external forces and moments at the centre of
mass. Motors, drag and rate controller stay in Python and are shared with the native backend, so
a comparison of the two exercises the rigid body, the integrators and the ground.

Gravity: JSBSim's default Earth is WGS84 with J2 and rotation (g depends on latitude, plus
centrifugal and Coriolis terms), which would make the two backends disagree by centimetres. So
the vehicle flies over a generated non-rotating spherical planet whose GM gives exactly the
parameter set's g at the ground: the same g as the native backend.

JSBSim works in NED/FRD, feet and pounds. The conversions to quadgp's ENU/FLU x13 happen here,
using models.frames; positions are relative to the start point on the planet (local tangent
plane: errors below a millimetre within ~100 m of it). The ground is the terrain at
``terrain_elevation`` and p_z = 0 where the vehicle rests on its contacts (as in the native
backend), so both report the same heights.
"""
from __future__ import annotations

import math
import tempfile
from pathlib import Path

import numpy as np

from models import frames
from models import quaternion as quat
from models.params import VehicleParams

from .physics import is_resting, rotate_world_to_body

FT = 0.3048             # m per ft
LBF = 4.4482216152605   # N per lbf
PLANET_RADIUS = 6371000.0   # m


def _require_jsbsim():
    try:
        import jsbsim
    except ImportError as exc:  # pragma: no cover - jsbsim is a declared dependency
        raise RuntimeError("the JSBSim backend needs the jsbsim package: pip install jsbsim") from exc
    return jsbsim


def _settings(d: dict) -> dict:
    defaults = {"leg_length": 0.08, "spring": 3000.0, "damping": 50.0, "static_friction": 0.8,
                "dynamic_friction": 0.5, "latitude": 47.0, "longitude": 8.0, "terrain_elevation": 0.0}
    unknown = set(d) - set(defaults)
    if unknown:
        raise ValueError(f"[jsbsim] settings: unknown keys {sorted(unknown)}; known: {sorted(defaults)}")
    out = {**defaults, **{k: float(v) for k, v in d.items()}}
    if out["leg_length"] <= 0 or out["spring"] <= 0 or out["damping"] < 0:
        raise ValueError("[jsbsim] leg_length and spring must be > 0, damping >= 0")
    return out


def aircraft_xml(params: VehicleParams, name: str, s: dict) -> str:
    """JSBSim aircraft definition of the vehicle. Locations in the structural frame (x aft, y
    right, z up, metres) with the centre of mass at the origin; directions in BODY (FRD)."""
    Ixx, Iyy, Izz = params.inertia
    forces = []
    for i, (x, y, z) in enumerate(params.rotor_positions):
        forces.append(_force(f"r{i}", (-x, -y, z), (0, 0, -1)))      # thrust: body up = FRD -z
    forces += [_force(n, (0, 0, 0), d) for n, d in (("fx", (1, 0, 0)), ("fy", (0, 1, 0)), ("fz", (0, 0, 1)))]
    moments = [f"""    <moment name="{n}" frame="BODY">
      <direction> <x>{d[0]}</x> <y>{d[1]}</y> <z>{d[2]}</z> </direction>
    </moment>""" for n, d in (("mx", (1, 0, 0)), ("my", (0, 1, 0)), ("mz", (0, 0, 1)))]
    contacts = []
    for i, (x, y, _) in enumerate(params.rotor_positions):
        contacts.append(f"""    <contact type="STRUCTURE" name="leg{i}">
      <location unit="M"> <x>{-x}</x> <y>{-y}</y> <z>{-s['leg_length']}</z> </location>
      <static_friction> {s['static_friction']} </static_friction>
      <dynamic_friction> {s['dynamic_friction']} </dynamic_friction>
      <spring_coeff unit="N/M"> {s['spring']} </spring_coeff>
      <damping_coeff unit="N/M/SEC"> {s['damping']} </damping_coeff>
    </contact>""")
    nl = "\n"
    return f"""<?xml version="1.0"?>
<fdm_config name="{name}" version="2.0" release="ALPHA">
  <fileheader> <author>quadgp (generated)</author> <description>{params.name}</description> </fileheader>
  <metrics>
    <wingarea unit="M2"> 0.01 </wingarea> <wingspan unit="M"> 0.1 </wingspan>
    <chord unit="M"> 0.1 </chord>
    <htailarea unit="M2"> 0 </htailarea> <htailarm unit="M"> 0 </htailarm>
    <vtailarea unit="M2"> 0 </vtailarea> <vtailarm unit="M"> 0 </vtailarm>
    <location name="AERORP" unit="M"> <x>0</x> <y>0</y> <z>0</z> </location>
    <location name="EYEPOINT" unit="M"> <x>0</x> <y>0</y> <z>0</z> </location>
    <location name="VRP" unit="M"> <x>0</x> <y>0</y> <z>0</z> </location>
  </metrics>
  <mass_balance>
    <ixx unit="KG*M2"> {Ixx} </ixx> <iyy unit="KG*M2"> {Iyy} </iyy> <izz unit="KG*M2"> {Izz} </izz>
    <ixy unit="KG*M2"> 0 </ixy> <ixz unit="KG*M2"> 0 </ixz> <iyz unit="KG*M2"> 0 </iyz>
    <emptywt unit="KG"> {params.mass} </emptywt>
    <location name="CG" unit="M"> <x>0</x> <y>0</y> <z>0</z> </location>
  </mass_balance>
  <ground_reactions>
{nl.join(contacts)}
  </ground_reactions>
  <propulsion/>
  <external_reactions>
{nl.join(forces)}
{nl.join(moments)}
  </external_reactions>
  <aerodynamics>
    <!-- no aerodynamics (drag comes from sitl.aero); naming the body axes keeps JSBSim from
         announcing its default axis systems on every load -->
    <axis name="X"/> <axis name="Y"/> <axis name="Z"/>
    <axis name="ROLL"/> <axis name="PITCH"/> <axis name="YAW"/>
  </aerodynamics>
</fdm_config>
"""


def _force(name, loc, d) -> str:
    return f"""    <force name="{name}" frame="BODY">
      <location unit="M"> <x>{loc[0]}</x> <y>{loc[1]}</y> <z>{loc[2]}</z> </location>
      <direction> <x>{d[0]}</x> <y>{d[1]}</y> <z>{d[2]}</z> </direction>
    </force>"""


def planet_xml(gravity: float, radius: float, elevation: float) -> str:
    gm = gravity * (radius + elevation) ** 2   # exactly g at the ground
    return f"""<?xml version="1.0"?>
<planet name="quadgp-sphere">
  <semimajor_axis unit="M"> {radius} </semimajor_axis>
  <semiminor_axis unit="M"> {radius} </semiminor_axis>
  <rotation_rate unit="RAD/SEC"> 0.0 </rotation_rate>
  <GM unit="FT3/SEC2"> {gm / FT ** 3!r} </GM>
  <J2> 0.0 </J2>
</planet>
"""


class JSBSimFDM:
    """JSBSim rigid body + ground with the NativeFDM interface (state x13, on_ground, step)."""

    name = "jsbsim"

    def __init__(self, params: VehicleParams, dt: float, settings: dict | None = None):
        if dt <= 0.0:
            raise ValueError(f"physics step dt must be positive, got {dt}")
        jsbsim = _require_jsbsim()
        self.params, self.dt = params, dt
        self.s = s = _settings(dict(settings or {}))
        self._lat0, self._lon0 = math.radians(s["latitude"]), math.radians(s["longitude"])
        self._elev = s["terrain_elevation"]
        # height of the centre of mass above the terrain when resting: legs minus spring sag
        self.rest_height = s["leg_length"] - params.mass * params.gravity / (4 * s["spring"])
        self._tmp = tempfile.TemporaryDirectory(prefix="quadgp-jsbsim-")
        root = Path(self._tmp.name)
        name = "quadgp_vehicle"
        (root / "aircraft" / name).mkdir(parents=True)
        (root / "aircraft" / name / f"{name}.xml").write_text(aircraft_xml(params, name, s))
        (root / "planet.xml").write_text(planet_xml(params.gravity, PLANET_RADIUS, self._elev))
        for sub in ("engine", "systems"):
            (root / sub).mkdir()
        jsbsim.FGJSBBase().debug_lvl = 0   # before the exec exists: keeps the console quiet
        fdm = jsbsim.FGFDMExec(str(root), None)
        fdm.set_debug_level(0)
        if not fdm.load_planet(str(root / "planet.xml"), False):
            raise RuntimeError("JSBSim refused the generated planet file")
        if not fdm.load_model(name):
            raise RuntimeError(f"JSBSim could not load the generated aircraft in {root}")
        fdm["simulation/gravity-model"] = 0   # spherical GM/r^2 (J2 is zero anyway)
        fdm.set_dt(dt)
        self.fdm = fdm
        self._spin_km = [sp * params.moment_constant for sp in params.spin]
        # property nodes, looked up once: a node access is ~10x cheaper than fdm["path"]
        pm = fdm.get_property_manager()
        def node(path):
            n = pm.get_node(path)
            if n is None:
                raise RuntimeError(f"JSBSim property {path} missing from the generated model")
            return n
        self._thrust_nodes = [node(f"external_reactions/r{i}/magnitude") for i in range(4)]
        self._wrench_nodes = [node(f"external_reactions/{n}/magnitude") for n in ("fx", "fy", "fz")] + \
            [node(f"external_reactions/{n}/magnitude-lbsft") for n in ("mx", "my", "mz")]
        self._rate_nodes = [node(f"velocities/{n}-rad_sec") for n in "pqr"]
        self._uvw_nodes = [node(f"velocities/{n}-fps") for n in "uvw"]
        self._wow_nodes = [node(f"contact/unit[{i}]/WOW") for i in range(4)]
        self.on_ground = True
        self._x: list[float] | None = None
        self.reset(None)

    # -- state -----------------------------------------------------------------------------
    def reset(self, x13=None, thrusts=(0.0, 0.0, 0.0, 0.0)) -> None:
        """As NativeFDM.reset. ``thrusts``: the rotor thrusts acting at the start. JSBSim's
        multi-step integrators take their derivative history from the initial conditions, so
        starting in hover with zero force there would kick the vehicle down by g dt / 2."""
        if x13 is None:
            x = [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0] + [0.0] * 6
        else:
            x = [float(c) for c in x13]
            if len(x) != 13 or not all(math.isfinite(c) for c in x):
                raise ValueError("reset needs a finite 13-element state [p, q, v, w]")
            if math.sqrt(sum(c * c for c in x[3:7])) < 1e-9:
                raise ValueError("reset: the quaternion q = x[3:7] is zero")
        resting = is_resting(x)
        if resting:
            x[2] = 0.0
            x[7:13] = [0.0] * 6
        f = self.fdm
        lat, lon = self._geodetic(x[0], x[1])
        q_ned = frames.q_enu_flu_to_ned_frd(quat.normalize(np.array(x[3:7])))
        phi, theta, psi = quat.to_euler(q_ned)
        if resting:
            phi = theta = 0.0
        v_ned = frames.enu_to_ned(x[7:10])
        w_frd = frames.flu_to_frd(x[10:13])
        ic = {
            "ic/lat-geod-rad": lat, "ic/long-gc-rad": lon,
            "ic/terrain-elevation-ft": self._elev / FT,
            "ic/h-agl-ft": (x[2] + self.rest_height) / FT,
            "ic/phi-rad": phi, "ic/theta-rad": theta, "ic/psi-true-rad": psi % (2 * math.pi),
            "ic/vn-fps": v_ned[0] / FT, "ic/ve-fps": v_ned[1] / FT, "ic/vd-fps": v_ned[2] / FT,
            "ic/p-rad_sec": w_frd[0], "ic/q-rad_sec": w_frd[1], "ic/r-rad_sec": w_frd[2],
        }
        for k, v in ic.items():
            f[k] = float(v)
        self._set_inputs(tuple(thrusts), (0.0,) * 3, (0.0,) * 3)
        if not f.run_ic():
            raise RuntimeError("JSBSim rejected the initial conditions")
        self._x = None
        self.on_ground = resting

    def _geodetic(self, east: float, north: float) -> tuple[float, float]:
        r = PLANET_RADIUS + self._elev
        return self._lat0 + north / r, self._lon0 + east / (r * math.cos(self._lat0))

    @property
    def state(self) -> list[float]:
        """x13 in quadgp frames, computed on demand (the conversions cost more than a step)."""
        if self._x is None:
            self._x = self._read_state()
        return self._x

    def _read_state(self) -> list[float]:
        f = self.fdm
        r = PLANET_RADIUS + self._elev
        north = (f["position/lat-geod-rad"] - self._lat0) * r
        east = (f["position/long-gc-rad"] - self._lon0) * r * math.cos(self._lat0)
        up = f["position/h-agl-ft"] * FT - self.rest_height
        q_ned = quat.from_euler(f["attitude/phi-rad"], f["attitude/theta-rad"], f["attitude/psi-rad"])
        q = frames.q_ned_frd_to_enu_flu(q_ned)
        v = frames.ned_to_enu([f["velocities/v-north-fps"] * FT, f["velocities/v-east-fps"] * FT,
                               f["velocities/v-down-fps"] * FT])
        w = self.rates()
        return [east, north, up, *(float(c) for c in q), *(float(c) for c in v), *w]

    def rates(self) -> tuple[float, float, float]:
        """Body rates FLU, rad/s (cheap: no attitude conversion)."""
        p, q, r = (n.get_double_value() for n in self._rate_nodes)
        return (p, -q, -r)

    def air_velocity_body(self, wind_world=None) -> tuple[float, float, float]:
        """Velocity relative to the air, body FLU (JSBSim's u, v, w: the planet does not rotate,
        so they are relative to the ground)."""
        u, v, w = (n.get_double_value() * FT for n in self._uvw_nodes)
        v, w = -v, -w
        if wind_world is None:
            return (u, v, w)
        x = self.state
        wb = rotate_world_to_body((x[3], x[4], x[5], x[6]), wind_world)
        return (u - wb[0], v - wb[1], w - wb[2])

    # -- dynamics --------------------------------------------------------------------------
    def _set_inputs(self, thrusts, force_b, torque_b) -> None:
        for n, t in zip(self._thrust_nodes, thrusts):
            n.set_double_value(t / LBF)
        yaw = sum(k * t for k, t in zip(self._spin_km, thrusts)) + torque_b[2]
        fx, fy, fz, mx, my, mz = self._wrench_nodes
        # FLU -> FRD: y and z flip sign
        fx.set_double_value(force_b[0] / LBF)
        fy.set_double_value(-force_b[1] / LBF)
        fz.set_double_value(-force_b[2] / LBF)
        mx.set_double_value(torque_b[0] / (LBF * FT))
        my.set_double_value(-torque_b[1] / (LBF * FT))
        mz.set_double_value(-yaw / (LBF * FT))

    def step(self, thrusts, force_b=(0.0, 0.0, 0.0), torque_b=(0.0, 0.0, 0.0)) -> None:
        self._set_inputs(thrusts, force_b, torque_b)
        if not self.fdm.run():
            raise RuntimeError("JSBSim stopped (run() returned False)")
        self._x = None
        self.on_ground = any(n.get_double_value() > 0.5 for n in self._wow_nodes)

    def close(self) -> None:
        self._tmp.cleanup()

    def __del__(self):  # the temporary aircraft directory
        tmp = getattr(self, "_tmp", None)
        if tmp is not None:
            try:
                tmp.cleanup()
            except OSError:
                pass
