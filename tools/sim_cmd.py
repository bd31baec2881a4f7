"""`quadgp sim`: a short scripted flight of the truth simulator, with a summary.

Take-off from the ground, hover, a position step, a yaw step, landing: the physics (native or
JSBSim), the motors, the drag and the body-rate controller, flown by a small position/attitude
loop written here (a stand-in for the vehicle's own controller and for the MPC, which command
the same collective thrust + body rates).
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import asdict, dataclass

import numpy as np

from sitl.simulator import FDM_DEFAULT_PARAMS, FDMS

DESCRIPTION = (
    "Fly the SITL physics with its rate controller through take-off, hover, a position step, a "
    "yaw step and landing (noise-free unless --noise paper), and print a summary: hover error, "
    "step rise time and overshoot, final position error, max tilt, landing. A quick health check "
    "of the simulator core."
)


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--params", default=None,
                   help="vehicle parameter set (name or TOML path); default: the backend's own "
                        f"({', '.join(f'{k}: {v}' for k, v in FDM_DEFAULT_PARAMS.items())})")
    p.add_argument("--fdm", choices=FDMS, default="native",
                   help="physics backend (rotorpy needs pip install -e '.[rotorpy]')")
    p.add_argument("--noise", choices=("off", "paper"), default="off", help="measurement noise preset")
    p.add_argument("--no-drag", action="store_true", help="switch rotor and body drag off")
    p.add_argument("--altitude", type=float, default=1.0, help="hover altitude, m")
    p.add_argument("--step", type=float, default=1.0, help="position step along x, m")
    p.add_argument("--yaw-step", type=float, default=45.0, help="yaw step, deg")
    p.add_argument("--wind", type=float, nargs=3, default=[0.0, 0.0, 0.0], metavar=("E", "N", "U"),
                   help="mean wind, m/s, world ENU")
    p.add_argument("--gust", type=float, default=0.0, help="gust standard deviation per axis, m/s")
    p.add_argument("--gust-time", type=float, default=1.0, help="gust correlation time, s")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")


@dataclass(frozen=True)
class Phase:
    takeoff: float = 1.0
    climb_time: float = 2.5
    step: float = 5.0
    yaw: float = 8.5
    land: float = 11.0
    end: float = 14.5


@dataclass
class SimSummary:
    params: str
    fdm: str
    noise: str
    drag: bool
    wind: list                     # mean m/s ENU
    gust_sigma_m_s: float
    sim_time_s: float
    wall_time_s: float
    realtime_factor: float
    hover_error_m: float          # mean |p - p_ref| over the 0.5 s before the step
    step_m: float
    step_rise_time_s: float       # 10 % -> 90 % of the x step
    step_overshoot_pct: float
    final_position_error_m: float  # |p - p_ref| just before landing
    yaw_error_deg: float           # just before landing
    max_tilt_deg: float
    max_speed_m_s: float
    touchdown_speed_m_s: float     # fastest descent in the 0.2 s before first contact (NaN: none)
    landed: bool
    final_position: list


class HoverStepPilot:
    """Position PD -> desired thrust vector -> attitude P -> body rates (FLU) + collective thrust."""

    KP = np.array([4.0, 4.0, 8.0])      # 1/s^2
    KD = np.array([3.2, 3.2, 5.0])      # 1/s
    K_ATT = np.array([8.0, 8.0, 3.0])   # 1/s, attitude error -> rate
    MAX_TILT = math.radians(35.0)

    def __init__(self, params):
        self.m, self.g = params.mass, params.gravity
        self.t_max = 0.9 * params.max_collective_thrust

    def command(self, x: np.ndarray, p_ref, v_ref, a_ref, yaw_ref: float) -> tuple[float, np.ndarray]:
        from models import quaternion as quat
        p, q, v = x[0:3], x[3:7], x[7:10]
        a = self.KP * (np.asarray(p_ref) - p) + self.KD * (np.asarray(v_ref) - v) + np.asarray(a_ref)
        a[2] += self.g
        a[2] = max(a[2], 0.2 * self.g)
        horiz = np.hypot(a[0], a[1])
        if horiz > a[2] * math.tan(self.MAX_TILT):    # limit the tilt, keep the vertical part
            a[:2] *= a[2] * math.tan(self.MAX_TILT) / horiz
        z_b = a / np.linalg.norm(a)
        x_c = np.array([math.cos(yaw_ref), math.sin(yaw_ref), 0.0])
        y_b = np.cross(z_b, x_c)
        y_b /= np.linalg.norm(y_b)
        R_des = np.column_stack([np.cross(y_b, z_b), y_b, z_b])
        q_e = quat.q_mul(quat.q_conj(q), quat.from_rot_matrix(R_des))
        if q_e[0] < 0:
            q_e = -q_e
        rates = 2.0 * self.K_ATT * q_e[1:]
        thrust = self.m * float(a @ quat.rot_matrix(q)[:, 2])
        return min(max(thrust, 0.0), self.t_max), rates


def _reference(t: float, alt: float, step: float, yaw_deg: float, ph: Phase):
    """(p_ref, v_ref, a_ref, yaw_ref, idle) at time t: take-off blend, hover, x step, yaw step,
    landing ramp. The blends carry their velocity and acceleration as feed-forward."""
    descent = 0.4     # m/s
    v, a = np.zeros(3), np.zeros(3)
    if t < ph.takeoff:
        return np.zeros(3), v, a, 0.0, True
    # take-off: a cosine blend from the ground to alt (continuous velocity, no jolt at the top)
    s = min((t - ph.takeoff) / ph.climb_time, 1.0)
    z = 0.5 * alt * (1 - math.cos(math.pi * s))
    w = math.pi / ph.climb_time
    v[2] = 0.5 * alt * w * math.sin(math.pi * s)
    a[2] = 0.5 * alt * w * w * math.cos(math.pi * s) if s < 1.0 else 0.0
    if t >= ph.land:
        z = alt - (t - ph.land) * descent
        v[2], a[2] = -descent, 0.0
        if z < -0.3:                  # below the ground: it must touch down
            z, v[2] = -0.3, 0.0
    x = step if t >= ph.step else 0.0
    yaw = math.radians(yaw_deg) if t >= ph.yaw else 0.0
    return np.array([x, 0.0, z]), v, a, yaw, False


def fly(args: argparse.Namespace, progress: bool = True) -> SimSummary:
    from tqdm import tqdm

    from models import quaternion as quat
    from sitl.simulator import Simulator, default_params

    from sitl.wind import WindConfig
    wind = None
    if any(args.wind) or args.gust:
        wind = WindConfig(mean=tuple(args.wind), gust_sigma=(args.gust,) * 3, gust_time_constant=args.gust_time)
    sim = Simulator(args.params or default_params(args.fdm), fdm=args.fdm, noise=args.noise, drag=not args.no_drag,
                    wind=wind, seed=args.seed)
    pilot, ph = HoverStepPilot(sim.params), Phase()
    period = 1.0 / sim.sensor_rate
    n = int(round(ph.end / period))
    log_t, log_x = [], []
    meas_x = sim.x
    touchdown_speed, touched = math.nan, False
    wall0 = time.perf_counter()
    for _ in tqdm(range(n), desc=f"sim ({args.fdm})", unit="tick", disable=not progress, leave=False):
        p_ref, v_ref, a_ref, yaw_ref, idle = _reference(sim.t, args.altitude, args.step, args.yaw_step, ph)
        if idle or touched:
            sim.set_rate_command(0.0, (0.0, 0.0, 0.0))   # on the ground: motors to idle
        else:
            sim.set_rate_command(*pilot.command(meas_x, p_ref, v_ref, a_ref, yaw_ref))
        ms = sim.advance(period)
        if ms:
            meas_x = ms[-1].x
        log_t.append(sim.t)
        log_x.append(sim.x)
        if sim.t > ph.land and not touched and (sim.on_ground or sim.x[2] <= 0.0):
            # the contact itself zeroes the vertical speed: take the fastest descent just before
            recent = [x[9] for x in log_x[-int(0.2 / period):]]
            touched, touchdown_speed = True, max(0.0, -min(recent))
    wall = time.perf_counter() - wall0
    t, X = np.array(log_t), np.array(log_x)
    return _summarise(args, sim, t, X, wall, ph, touchdown_speed, touched, quat)


def _summarise(args, sim, t, X, wall, ph, touchdown_speed, landed, quat) -> SimSummary:
    refs = np.array([_reference(ti, args.altitude, args.step, args.yaw_step, ph)[0] for ti in t])
    err = np.linalg.norm(X[:, :3] - refs, axis=1)
    before_step = (t > ph.step - 0.5) & (t < ph.step - 1e-9)
    x_step = X[(t > ph.step) & (t <= ph.yaw), 0]
    t_step = t[(t > ph.step) & (t <= ph.yaw)]
    rise, overshoot = _step_metrics(t_step - ph.step, x_step, args.step)
    i_land = int(np.searchsorted(t, ph.land)) - 1
    tilt = np.degrees(np.arccos(np.clip(1 - 2 * (X[:, 4] ** 2 + X[:, 5] ** 2), -1, 1)))
    yaw = quat.to_euler(X[i_land, 3:7])[2]
    yaw_err = math.degrees(math.remainder(yaw - math.radians(args.yaw_step), 2 * math.pi))
    return SimSummary(
        params=sim.params.name, fdm=args.fdm, noise=args.noise, drag=not args.no_drag,
        wind=list(args.wind), gust_sigma_m_s=args.gust,
        sim_time_s=round(float(t[-1]), 6), wall_time_s=round(wall, 3),
        realtime_factor=round(float(t[-1]) / wall, 1) if wall > 0 else math.inf,
        hover_error_m=float(err[before_step].mean()), step_m=args.step,
        step_rise_time_s=rise, step_overshoot_pct=overshoot,
        final_position_error_m=float(err[i_land]), yaw_error_deg=yaw_err,
        max_tilt_deg=float(tilt.max()), max_speed_m_s=float(np.linalg.norm(X[:, 7:10], axis=1).max()),
        touchdown_speed_m_s=float(touchdown_speed), landed=bool(landed and sim.on_ground),
        final_position=[round(float(c), 4) for c in X[-1, :3]],
    )


def _step_metrics(t: np.ndarray, y: np.ndarray, step: float) -> tuple[float, float]:
    if step == 0 or len(y) == 0:
        return math.nan, math.nan
    r = y / step
    i10, i90 = np.argmax(r >= 0.1), np.argmax(r >= 0.9)
    if r.max() < 0.9:
        return math.nan, max(0.0, 100 * (r.max() - 1))
    return float(t[i90] - t[i10]), float(max(0.0, 100 * (r.max() - 1)))


def _print_table(s: SimSummary) -> None:
    rows = [
        ("vehicle / backend", f"{s.params} / {s.fdm} (noise {s.noise}, drag {'on' if s.drag else 'off'}, "
                              f"wind {s.wind} m/s, gusts {s.gust_sigma_m_s:g} m/s)"),
        ("simulated / wall time", f"{s.sim_time_s:.2f} s / {s.wall_time_s:.2f} s ({s.realtime_factor:.1f}x real time)"),
        ("hover error", f"{1000 * s.hover_error_m:.1f} mm"),
        (f"x step {s.step_m:g} m", f"rise {s.step_rise_time_s:.2f} s, overshoot {s.step_overshoot_pct:.1f} %"),
        ("final position error", f"{1000 * s.final_position_error_m:.1f} mm (before landing)"),
        ("yaw error", f"{s.yaw_error_deg:.2f} deg"),
        ("max tilt / max speed", f"{s.max_tilt_deg:.1f} deg / {s.max_speed_m_s:.2f} m/s"),
        ("landed", f"{'yes' if s.landed else 'NO'} (touchdown {s.touchdown_speed_m_s:.2f} m/s), "
                   f"at {s.final_position}"),
    ]
    w = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{w}}  {v}")


def run(args: argparse.Namespace) -> int:
    for name in ("altitude", "step", "yaw_step", "gust", "gust_time"):
        if not math.isfinite(getattr(args, name)):
            print(f"error: --{name.replace('_', '-')} must be finite", file=sys.stderr)
            return 2
    if not 0.2 <= args.altitude <= 20.0:
        print("error: --altitude must be within 0.2 .. 20 m (the scripted flight lasts 14.5 s)", file=sys.stderr)
        return 2
    if not all(math.isfinite(w) for w in args.wind):
        print("error: --wind must be finite", file=sys.stderr)
        return 2
    if abs(args.step) > 5.0:
        print("error: --step must be within +-5 m", file=sys.stderr)
        return 2
    try:
        summary = fly(args, progress=not args.json)
    except (ValueError, RuntimeError) as exc:   # bad parameter file, settings, JSBSim failure
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(asdict(summary), indent=2))
    else:
        _print_table(summary)
    return 0 if summary.landed else 1
