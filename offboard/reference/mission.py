"""Mission items -> a smooth, time-parametrised reference (:func:`from_mission`).

1. DO_JUMP loops are unrolled (:func:`unroll`, bounded), then the items become *runs*: stretches
   of waypoints flown without stopping, the vehicle at rest at both ends (start, TAKEOFF, LAND,
   LOITER_TIME, LOITER_TO_ALT, RTL legs, a waypoint with a hold time, the end), and *holds*
   (hovering for a time: hold times, DELAY / CONDITION_DELAY, CONDITION_YAW turning at its
   rate). LOITER_TURNS is a circle of waypoints inside a run; a LOITER_UNLIM ends the reference
   there; payload items are skipped (the vehicle reports them). DO_CHANGE_SPEED sets the speed of
   the legs after it (types 0/1), or the vertical speed (2/3). docs/missions.md has the table.
2. Each run's path is a quintic spline (C4: continuous up to snap) through its waypoints
   (interpolating, end tangents along the first and last legs and zero curvature at the ends;
   least squares on 0.5 m knots when they are dense), parametrised by arc length (re-fitted on
   its own arc length, so |P'| = 1 to ~1e-4 on smooth paths).
3. Speed along the path: the commanded leg speeds (a sampled run, dense waypoints on a curve,
   is taken as samples of a smooth speed profile: PCHIP through the leg midpoints), capped by
   the curvature (lateral acceleration) and by forward/backward acceleration passes (a friction
   circle: tangential and normal acceleration share what ``thrust_fraction`` of the thrust
   allows; a sparse run also speeds up and slows down at no more than ``max_accel``), from rest
   to rest.
4. That profile, v(t), is smoothed in time with a C-infinity bump kernel (zero-padded: the
   vehicle is at rest before and after), so s(t) and its derivatives up to the 4th are smooth;
   the average never exceeds the largest commanded speed in the window.
5. p(t) = P(s(t)) by the chain rule (``offboard.reference.flatness.compose``), then differential
   flatness.
6. Sparse runs are checked against the vehicle (rotor thrusts in [0, T_max] with a margin, body
   rates) and slowed down locally where they fail, then rebuilt, until they pass
   (``from_mission``); a sampled curve keeps its commanded speeds (warned if infeasible).

Positions and headings come through the mission-frame boundary (``models.mission``:
``item_position_enu``, ``item_yaw``), so everything here is ENU.

Yaw, as the items say: a waypoint's param4 (heading, NED degrees) is the yaw to have on arriving
there; a NaN param4 means "the yaw mode" (PX4): ``yaw_mode="hold"`` keeps the current heading,
``"travel"`` faces the direction of travel (held when slower than 0.3 m/s). After a
DO_SET_ROI_LOCATION runs and holds face the ROI instead (until ROI NONE). Smoothed with a
wider kernel so the yaw rate stays small.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PchipInterpolator, make_interp_spline

from models import frames
from models.mission import NAV_CMDS, PASSED_ON_CMDS, Home, MissionItem, item_position_enu, item_yaw, roi_kind
from models.px4 import Cmd
from models.params import VehicleParams

from .flatness import FlatTrajectory, compose, flat_to_state
from .trajectory import Reference, Segment, TrajectoryError, reference_from_flat

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class MissionRefOptions:
    cruise_speed: float = 5.0        # m/s until the first DO_CHANGE_SPEED
    vertical_speed: float = 1.5      # m/s for TAKEOFF and LAND
    thrust_fraction: float = 0.9     # share of the max collective thrust the reference may use
    max_accel: float = 4.0           # m/s^2 cap on speeding up and slowing down along a sparse run
    smoothing: float = 0.15          # s, half-width of the speed smoothing kernel
    yaw_mode: str = "hold"           # "hold" | "travel"
    yaw_smoothing: float = 1.0       # s, half-width of the yaw smoothing kernel
    dt: float = 0.01                 # s, reference grid
    ds: float = 0.01                 # m, speed-profile grid along the path
    path_resolution: float = 0.5     # m, knot spacing of the least-squares path through dense waypoints
    max_body_rate: float = 10.0      # rad/s the reference may ask of the rate controller
    thrust_margin: float = 0.02      # share of T_max kept free at both ends of the rotor range
    stretch_step: float = 0.9        # speed factor per round where a sparse run is infeasible
    stretch_window: float = 1.0      # m of path either side of an infeasible sample slowed down
    stretch_iterations: int = 40     # rounds at most (then what is left is clipped and warned)
    rtl_altitude: float = 30.0       # m above home an RTL returns at (the SITL's RTL_RETURN_ALT)
    max_duration: float = 3600.0     # s: a mission that would take longer (holds + legs at their speeds) is refused


@dataclass
class _Run:
    points: list[np.ndarray]
    speeds: list[float]              # one per leg
    yaw_at: list[float]              # target yaw from each waypoint on (NaN: unchanged)
    roi: np.ndarray | None = None    # DO_SET_ROI point the run faces (overrides yaw_at)


def accel_limit(params: VehicleParams, opt: MissionRefOptions) -> float:
    c = opt.thrust_fraction * params.max_collective_thrust / params.mass
    if c <= params.gravity:
        raise TrajectoryError(f"thrust_fraction {opt.thrust_fraction} leaves no thrust beyond hover")
    return math.sqrt(c * c - params.gravity**2)


MAX_UNROLLED_ITEMS = 10_000     # DO_JUMP loops unrolled for a reference: at most this many items
TURN_STEPS = 16                 # LOITER_TURNS: waypoints per turn of the circle


def unroll(items: list[MissionItem], max_items: int = MAX_UNROLLED_ITEMS) -> list[MissionItem]:
    """The items in the order the vehicle flies them, DO_JUMP loops unrolled as PX4 counts them
    (each DO_JUMP jumps to item param1 while its own count is below its repeat count param2), up
    to a NAV_LOITER_UNLIM (the vehicle stays there: nothing after it is flown). More than
    ``max_items`` items, a jump for ever (negative repeats) or a jump out of the mission is an
    error: a reference needs an end."""
    out: list[MissionItem] = []
    counts: dict[int, int] = {}
    i, n = 0, len(items)
    while i < n:
        it = items[i]
        if it.command == Cmd.DO_JUMP:
            target, repeats = int(it.param1), int(it.param2)
            if not 0 <= target < n:
                raise TrajectoryError(f"item {it.seq}: DO_JUMP target {target} is not an item of the mission (0..{n - 1})")
            if repeats < 0:
                raise TrajectoryError(f"item {it.seq}: DO_JUMP repeats for ever: a reference needs an end "
                                      "(give a repeat count, or fly it in the vehicle's MISSION mode)")
            if counts.get(i, 0) < repeats:
                counts[i] = counts.get(i, 0) + 1
                i = target
            else:
                i += 1
            if sum(counts.values()) > max_items:
                raise TrajectoryError(f"the DO_JUMP loops jump more than {max_items} times: lower the repeat counts")
            continue
        out.append(it)
        if len(out) > max_items:
            raise TrajectoryError(f"the DO_JUMP loops unroll to more than {max_items} items: lower the repeat counts")
        if it.command == Cmd.NAV_LOITER_UNLIM:
            break
        i += 1
    return out


def _turn_delta(item: MissionItem, heading_deg: float) -> float:
    """CONDITION_YAW: the signed turn (deg, clockwise positive) from heading_deg."""
    angle, direction = float(item.param1), float(item.param3)
    if float(item.param4) == 1:
        return angle * (-1.0 if direction < 0 else 1.0)
    delta = (angle - heading_deg) % 360.0
    if direction < 0 or (direction == 0 and delta > 180.0):
        delta -= 360.0
    return 0.0 if delta == -360.0 else delta


def _parse(items: list[MissionItem], home: Home, start: np.ndarray | None, opt: MissionRefOptions,
           yaw0: float = 0.0, rtl_land: bool = True):
    """Items -> list of ('run', _Run), ('hold', seconds, position, yaw) and ('turn', seconds,
    position, yaw_from, yaw_to); yaw NaN = unchanged."""
    speed, vspeed = opt.cruise_speed, opt.vertical_speed
    pos = None if start is None else np.asarray(start, float)
    plan: list[tuple] = []
    run: _Run | None = None
    roi: np.ndarray | None = None
    start_yaw = [math.nan]
    heading = [yaw0]                 # the last yaw asked for (CONDITION_YAW turns from it)

    def close_run():
        nonlocal run
        if run is not None and len(run.points) > 1:
            plan.append(("run", run))
        run = None

    def go(p, v, yaw=math.nan):
        nonlocal run, pos
        if not math.isnan(yaw):
            heading[0] = yaw
        if pos is None:
            pos = p
            start_yaw[0] = yaw
            return
        if run is None:
            run = _Run([pos], [], [math.nan], roi)
        if np.linalg.norm(p - run.points[-1]) < 1e-3:   # duplicate point: nothing to fly
            if not math.isnan(yaw):
                run.yaw_at[-1] = yaw
            return
        run.points.append(p)
        run.speeds.append(v)
        run.yaw_at.append(yaw)
        pos = p

    def hold(seconds):
        if seconds > 0 and pos is not None:
            close_run()
            yaw = _facing(roi, pos)
            if not math.isnan(yaw):
                heading[0] = yaw
            plan.append(("hold", seconds, pos.copy(), yaw))

    for it in unroll(list(items)):
        c = it.command
        kind = roi_kind(it)
        if kind is not None:
            close_run()
            roi = item_position_enu(it, home) if kind == "location" else None
            continue
        if c in PASSED_ON_CMDS:          # payload and markers: the vehicle reports them, nothing to fly
            continue
        if c == Cmd.DO_CHANGE_SPEED:
            kind_, v = int(it.param1), float(it.param2)
            if v > 0 or v == -2:
                if kind_ in (0, 1):
                    speed = v if v > 0 else opt.cruise_speed
                elif kind_ in (2, 3):
                    vspeed = v if v > 0 else opt.vertical_speed
            continue
        if c in (Cmd.NAV_DELAY, Cmd.CONDITION_DELAY):
            hold(max(float(it.param1), 0.0))
            continue
        if c == Cmd.CONDITION_YAW:
            if pos is None:
                continue
            close_run()
            h0 = heading[0]
            delta = _turn_delta(it, frames.yaw_to_heading_deg(h0))
            rate = float(it.param2) if float(it.param2) > 0 else 45.0
            h1 = h0 - math.radians(delta)
            plan.append(("turn", max(abs(delta) / rate, opt.dt), pos.copy(), h0, h1))
            heading[0] = h1
            continue
        if c == Cmd.NAV_RETURN_TO_LAUNCH:
            if pos is None:
                continue
            alt = max(float(pos[2]), opt.rtl_altitude)
            close_run()
            go(np.array([pos[0], pos[1], alt]), vspeed)
            close_run()
            go(np.array([0.0, 0.0, alt]), speed)
            close_run()
            if rtl_land:
                go(np.zeros(3), vspeed)
                close_run()
            break
        if c not in NAV_CMDS:
            raise TrajectoryError(f"item {it.seq}: command {c} is not supported in a reference")
        p = item_position_enu(it, home)
        yaw = item_yaw(it) if c in (Cmd.NAV_WAYPOINT, Cmd.NAV_TAKEOFF, Cmd.NAV_LAND, Cmd.NAV_LOITER_UNLIM) else math.nan
        if c == Cmd.NAV_TAKEOFF:
            base = np.zeros(3) if pos is None else pos
            target = np.array([base[0], base[1], p[2]]) if np.isnan(p[0]) else p
            if pos is None:
                pos = np.array([target[0], target[1], 0.0])
            close_run()
            go(np.array([pos[0], pos[1], target[2]]), vspeed)
            close_run()
            go(target, speed)
            close_run()
        elif c == Cmd.NAV_LAND:
            if not np.isnan(p[0]) and pos is not None:
                go(np.array([p[0], p[1], pos[2]]), speed)
            close_run()
            if pos is not None:
                go(np.array([pos[0], pos[1], 0.0]), vspeed)
            close_run()
        elif c == Cmd.NAV_LOITER_TO_ALT:
            if pos is not None:
                go(np.array([p[0], p[1], pos[2]]), speed)
                close_run()
                go(p, vspeed)
                close_run()
            else:
                go(p, speed)
        elif c == Cmd.NAV_LOITER_TURNS and pos is not None and abs(float(it.param3)) >= 0.1 and it.param1 > 0:
            r, turns = abs(float(it.param3)), float(it.param1)
            d = pos[:2] - p[:2]
            th0 = math.atan2(d[1], d[0]) if math.hypot(*d) > 0.1 else math.pi / 2
            sign = -1.0 if float(it.param3) > 0 else 1.0       # > 0: clockwise seen from above
            if TURN_STEPS * turns > MAX_UNROLLED_ITEMS:
                raise TrajectoryError(f"item {it.seq}: LOITER_TURNS {turns:g} turns is more than a reference "
                                      f"holds ({MAX_UNROLLED_ITEMS // TURN_STEPS} at most)")
            n = max(int(math.ceil(TURN_STEPS * turns)), 3)
            for k in range(n + 1):
                th = th0 + sign * 2 * math.pi * turns * k / n
                go(np.array([p[0] + r * math.cos(th), p[1] + r * math.sin(th), p[2]]), speed)
        else:
            go(p, speed, yaw)
            if c == Cmd.NAV_LOITER_UNLIM:
                break
            hold(float(it.param1) if c == Cmd.NAV_LOITER_TIME or (c == Cmd.NAV_WAYPOINT and it.param1 > 0) else 0.0)
    close_run()
    if pos is None:
        raise TrajectoryError("the mission has no positional item (NAV_WAYPOINT, NAV_TAKEOFF, ...)")
    _check_duration(plan, opt)
    return plan, start_yaw[0]


def _check_duration(plan: list[tuple], opt: MissionRefOptions) -> None:
    """Refuse a plan longer than ``max_duration`` (each leg at its commanded speed, every hold),
    before building it: a reference is held in memory on a 10 ms grid."""
    total = 0.0
    for entry in plan:
        if entry[0] == "run":
            run = entry[1]
            legs = np.linalg.norm(np.diff(np.array(run.points), axis=0), axis=1)
            total += float(np.sum(legs / np.maximum(np.asarray(run.speeds, float), 1e-3)))
        else:
            total += float(entry[1])
    if total > opt.max_duration:
        raise TrajectoryError(f"the mission would take about {total:.0f} s, more than a reference holds "
                              f"(max_duration {opt.max_duration:g} s): shorten the holds, loops or legs")


def _facing(roi: np.ndarray | None, p: np.ndarray) -> float:
    """The yaw towards the ROI from p (NaN: no ROI, or right above it)."""
    if roi is None or math.hypot(roi[0] - p[0], roi[1] - p[1]) < 1.0:
        return math.nan
    return math.atan2(roi[1] - p[1], roi[0] - p[0])


def _path_spline(points: np.ndarray, resolution: float):
    """Quintic spline (C4) along the points, by arc length; returns (spline, knots s_i, dense).

    Sparse waypoints (further apart than ``resolution``) are interpolated. Dense ones (a sampled
    curve, e.g. the lemniscate file) are fitted, ends weighted to be met: the rotor thrusts of a
    fast curve live in its snap, and an interpolating quintic through the points' quantisation
    (on the wire: 0.1 mm local, ~1 cm global) has wild third and fourth derivatives. The fit
    (`_smoothing_fit`) has knots every two waypoints and a penalty on the snap, weighted so that
    it misses the points by their own noise level and no more.
    """
    chord = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    n_knots = int(math.ceil(chord[-1] / resolution))
    dense = len(points) >= 2 * n_knots + 6        # at least two waypoints per `resolution`
    fit = _smoothing_fit(points, max(n_knots, 1)) if dense else _interpolating_fit(points)
    u = chord
    for _ in range(3):                       # chord length -> arc length of the fitted curve
        sp = fit(u)
        fine = np.concatenate([np.linspace(u[i], u[i + 1], 9)[:-1] for i in range(len(u) - 1)] + [u[-1:]])
        d1 = np.linalg.norm(sp.derivative(1)(fine), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(0.5 * (d1[1:] + d1[:-1]) * np.diff(fine))])
        u_new = np.interp(u, fine, arc)
        if np.allclose(u_new, u, rtol=0, atol=1e-6):
            break
        u = u_new
    return fit(u), u, dense


def _interpolating_fit(points: np.ndarray):
    t0 = (points[1] - points[0]) / np.linalg.norm(points[1] - points[0])
    t1 = (points[-1] - points[-2]) / np.linalg.norm(points[-1] - points[-2])
    bc = ([(1, t0), (2, np.zeros(3))], [(1, t1), (2, np.zeros(3))])
    return lambda u: make_interp_spline(u, points, k=5, bc_type=bc)


def _smoothing_fit(points: np.ndarray, n_spans: int):
    """u -> the quintic B-spline c minimising sum_i w_i |c(u_i) - p_i|^2 + lam int |snap|^2 du.

    lam by the discrepancy principle: the noise level sigma is estimated from the residual of
    the unpenalised fit on the same knots (r0^2 = sigma^2 (1 - n_coef / n)), then lam is raised
    until the fit misses the points by sigma RMS. Exact points give sigma ~ 0, the plain least
    squares; quantised ones are smoothed by as much as their quantisation, no more.
    """
    from scipy.interpolate import BSpline
    from scipy.linalg import solveh_banded
    k = 5
    state: dict = {}

    def fit(u):
        inner = np.linspace(u[0], u[-1], n_spans + 1)[1:-1]
        t = np.concatenate([[u[0]] * (k + 1), inner, [u[-1]] * (k + 1)])
        n_coef = len(t) - k - 1
        B = BSpline.design_matrix(u, t, k).toarray()
        w = np.ones(len(u))
        w[[0, -1]] = 1e3
        G = B.T @ (w[:, None] * B)
        rhs = B.T @ (w[:, None] * points)
        # the integral of the squared snap: 3-point Gauss on every knot span
        edges = np.unique(t)
        gx, gw = np.polynomial.legendre.leggauss(3)
        mid, half = 0.5 * (edges[1:] + edges[:-1]), 0.5 * np.diff(edges)
        xq = (mid[:, None] + half[:, None] * gx[None]).ravel()
        wq = (half[:, None] * gw[None]).ravel()
        D4 = BSpline(t, np.eye(n_coef), k).derivative(4)(xq)
        Pm = D4.T @ (wq[:, None] * D4)
        Pm *= np.trace(G) / max(np.trace(Pm), 1e-300)       # lam on a scale of 1

        def solve(lam):
            A = G + lam * Pm
            ab = np.zeros((k + 1, n_coef))                   # upper banded form
            for d in range(k + 1):
                ab[k - d, d:] = np.diagonal(A, d)
            c = solveh_banded(ab, rhs)
            r = B @ c - points
            return c, float(np.sqrt(np.mean(np.sum(r[1:-1] ** 2, axis=1))))

        if "lam" not in state:                               # chosen on the first (chord) fit, then kept
            _, r0 = solve(0.0)
            sigma = r0 / math.sqrt(max(1.0 - n_coef / len(u), 1e-3))
            lo, hi = -14.0, 2.0                              # log10 lam
            if solve(10 ** lo)[1] >= sigma:
                state["lam"] = 0.0
            else:
                for _ in range(40):
                    m = 0.5 * (lo + hi)
                    lo, hi = (m, hi) if solve(10 ** m)[1] < sigma else (lo, m)
                state["lam"] = 10 ** lo
            state["sigma"] = sigma
        c, _ = solve(state["lam"])
        return BSpline(t, c, k)
    return fit


def _speed_profile(sp, knots, speeds, a_max, a_tan, ds, sampled):
    """Parameter rate ds/dt on a grid of the path parameter (~arc length), rest to rest.

    The commanded speeds: a *sampled* run (dense waypoints on a curve, each leg's speed a sample
    of a smooth profile, as the lemniscate file) is interpolated smoothly (PCHIP of v^2 through
    the leg midpoints: C1, no overshoot beyond neighbouring commands) from rest to rest; a sparse run
    takes each leg's speed, ramping between leg midpoints no faster than the straight line
    joining them. Then the curvature cap (lateral acceleration <= a_max) and the forward and
    backward passes: tangential acceleration <= a_tan and, with the lateral one, <= a_max.
    """
    L = knots[-1]
    n = max(int(math.ceil(L / ds)), 2)
    s = np.linspace(0.0, L, n + 1)
    speeds = np.asarray(speeds, float)
    mids = 0.5 * (knots[1:] + knots[:-1])
    if sampled:
        # interpolate v^2, not v: v^2 linear in s near rest is a constant acceleration (v
        # linear in s would never leave rest: t = integral ds / v diverges)
        v2 = PchipInterpolator(mids, speeds**2)(s) if len(mids) > 1 else np.full_like(s, speeds[0] ** 2)
        # from rest to the first leg's midpoint (and from the last one to rest) at constant
        # acceleration: v^2 linear in s (a PCHIP end slope of zero would make v ~ s there)
        head, tail = s < mids[0], s > mids[-1]
        v2[head] = speeds[0] ** 2 * s[head] / mids[0]
        v2[tail] = speeds[-1] ** 2 * (L - s[tail]) / (L - mids[-1])
        v = np.sqrt(np.maximum(v2, 0.0))
    else:
        leg = np.clip(np.searchsorted(knots, s, side="right") - 1, 0, len(speeds) - 1)
        v = np.minimum(speeds[leg], np.interp(s, mids, speeds))
    d1, d2 = sp.derivative(1)(s), sp.derivative(2)(s)
    g = np.linalg.norm(d1, axis=1)          # |P'|: ~1, not exactly (few waypoints, sharp corners)
    kappa = np.linalg.norm(np.cross(d1, d2), axis=1) / g**3
    v = np.minimum(v, np.sqrt(a_max / np.maximum(kappa, 1e-9)))
    v[0] = v[-1] = 0.0
    h = np.diff(s)
    for rng, step in ((range(1, n + 1), -1), (range(n - 1, -1, -1), 1)):
        for i in rng:
            j = i + step                      # the neighbour already fixed
            a_t = min(a_tan, math.sqrt(max(a_max**2 - (v[j] ** 2 * kappa[j]) ** 2, 0.0)))
            v[i] = min(v[i], math.sqrt(v[j] ** 2 + 2 * a_t * h[min(i, j)] * g[i]))
    return s, v / g                         # the parameter's rate ds/dt, for the true speed v


def _bump_kernels(half_width: float, dt: float) -> np.ndarray:
    """The normalised bump k(t) = exp(-1/(1-(t/h)^2)) and its derivatives 1..3, sampled at dt."""
    m = max(int(round(half_width / dt)), 2)
    t = np.arange(-m, m + 1) * dt
    x = t / (m * dt)
    k = np.zeros_like(x)
    inside = np.abs(x) < 1
    k[inside] = np.exp(-1.0 / (1.0 - x[inside] ** 2))
    k /= k.sum() * dt
    ks = [k]
    for _ in range(3):
        ks.append(np.gradient(ks[-1], dt))
    return np.array(ks)


def _time_parametrise(s, v, dt, smoothing):
    """s(t) and its derivatives 1..4 on a uniform grid, from the speed profile v(s), smoothed."""
    avg = 0.5 * (v[1:] + v[:-1])
    dts = np.where(avg > 0, np.diff(s) / np.maximum(avg, 1e-12), 0.0)  # exact for constant acceleration
    t_s = np.concatenate([[0.0], np.cumsum(dts)])
    fine = dt / 10.0
    K = _bump_kernels(smoothing, fine)
    pad = (K.shape[1] - 1) // 2
    tg = np.arange(-2 * pad, int(math.ceil(t_s[-1] / fine)) + 2 * pad + 1) * fine
    v_t = np.interp(tg, t_s, v, left=0.0, right=0.0)
    s_t = np.interp(tg, t_s, s, left=0.0, right=s[-1])
    out = [np.convolve(s_t, K[0], mode="same") * fine, np.convolve(v_t, K[0], mode="same") * fine]
    for k in (1, 2, 3):
        out.append(np.convolve(v_t, K[k], mode="same") * fine)
    out = np.array(out)
    keep = slice(pad, len(tg) - pad)            # from where the smoothed motion begins to where it ends
    out, tg = out[:, keep], tg[keep]
    step = int(round(dt / fine))
    out = out[:, ::step]
    out[0] = np.clip(out[0], 0.0, s[-1])
    out[1] = np.maximum(out[1], 0.0)
    return out


def _smooth(signal: np.ndarray, dt: float, half_width: float) -> np.ndarray:
    """signal and its derivatives 1, 2 smoothed by the bump kernel (edges held)."""
    K = _bump_kernels(half_width, dt)
    pad = (K.shape[1] - 1) // 2
    ext = np.concatenate([np.full(pad, signal[0]), signal, np.full(pad, signal[-1])])
    out = [np.convolve(ext, K[k], mode="same")[pad:-pad] * dt for k in range(3)]
    return np.array(out)


@dataclass
class _Piece:
    """One stretch of the reference: a run's flat outputs on the grid, or a hold."""
    p_derivs: np.ndarray             # (5, n, 3)
    yaws: np.ndarray                 # (n,) target yaw, NaN = keep
    s: np.ndarray | None = None      # (n,) path parameter at each sample (runs)
    s_grid: np.ndarray | None = None # speed-profile grid (runs)
    v: np.ndarray | None = None      # the profile's parameter rate on s_grid (before stretching)
    stretch: np.ndarray | None = None  # multiplier on v where the vehicle's limits need it
    sparse: bool = True              # a run through sparse waypoints (stretched if infeasible)
    label: str = ""
    spline: object = None            # the run's path P(s) (scipy BSpline)
    knots: np.ndarray | None = None  # s at the waypoints
    run: _Run | None = None


def _run_piece(run: _Run, opt: MissionRefOptions, a_max: float) -> _Piece:
    pts = np.array(run.points)
    sp, knots, sampled = _path_spline(pts, opt.path_resolution)
    # a sampled curve's own speed changes are the command; a sparse run's are capped
    a_tan = a_max if sampled else min(a_max, opt.max_accel)
    s, v = _speed_profile(sp, knots, run.speeds, a_max, a_tan, opt.ds, sampled)
    piece = _Piece(np.zeros((5, 0, 3)), np.zeros(0), s_grid=s, v=v, stretch=np.ones_like(v),
                   sparse=not sampled, label=f"{len(pts)} waypoints", spline=sp, knots=knots, run=run)
    _time_piece(piece, opt)
    return piece


def _time_piece(piece: _Piece, opt: MissionRefOptions) -> None:
    """Time-parametrise the run at its (stretched) speed profile; flat outputs and yaw targets."""
    sp, knots, run = piece.spline, piece.knots, piece.run
    sd = _time_parametrise(piece.s_grid, piece.v * piece.stretch, opt.dt, opt.smoothing)
    path = np.array([sp.derivative(k)(sd[0]) if k else sp(sd[0]) for k in range(5)])
    pd = compose(path, sd)
    # a waypoint's heading is the yaw to have on arriving there: it is the target of the leg
    # that leads to it (the smoothing then turns the vehicle around the leg's middle)
    yaws = np.full(sd.shape[1], math.nan)
    if opt.yaw_mode == "travel":
        # NaN headings (PX4: "use the yaw mode") face the direction of travel; a waypoint's
        # own heading holds over the leg that leads to it
        vel = pd[1]
        moving = np.linalg.norm(vel[:, :2], axis=1) > 0.3
        yaws[moving] = np.arctan2(vel[moving, 1], vel[moving, 0])
        for i in range(1, len(knots)):
            if not math.isnan(run.yaw_at[i]):
                yaws[(sd[0] > knots[i - 1]) & (sd[0] <= knots[i])] = run.yaw_at[i]
    else:
        # hold: NaN keeps the current heading; a heading is held from its leg on
        if not math.isnan(run.yaw_at[0]):
            yaws[:] = run.yaw_at[0]
        for i in range(1, len(knots)):
            if not math.isnan(run.yaw_at[i]):
                yaws[sd[0] > 0.5 * (knots[i - 1] + knots[i])] = run.yaw_at[i]
    if run.roi is not None:          # an ROI: face it all along the run (kept right above it)
        d = run.roi[None, :2] - pd[0][:, :2]
        far = np.hypot(d[:, 0], d[:, 1]) > 1.0
        yaws[:] = math.nan
        yaws[far] = np.arctan2(d[far, 1], d[far, 0])
    piece.p_derivs, piece.yaws, piece.s = pd, yaws, sd[0]


def _assemble(pieces: list[_Piece], opt: MissionRefOptions, yaw0: float):
    """(t, p_derivs, yaw_derivs, segments, start index of each piece)."""
    segments, starts, t0, k = [], [], 0.0, 0
    for pc in pieces:
        n = pc.p_derivs.shape[1]
        starts.append(k)
        if pc.s is None:
            segments.append(Segment("hold", t0, t0 + n * opt.dt))
        else:
            segments.append(Segment("run", t0, t0 + (n - 1) * opt.dt, pc.label))
        t0 += n * opt.dt
        k += n
    p_all = np.concatenate([pc.p_derivs for pc in pieces], axis=1)
    yaw_raw = np.concatenate([pc.yaws for pc in pieces])
    yaw_raw[0] = yaw0 if math.isnan(yaw_raw[0]) else yaw_raw[0]
    for i in range(1, len(yaw_raw)):                     # NaN: keep the previous yaw
        if math.isnan(yaw_raw[i]):
            yaw_raw[i] = yaw_raw[i - 1]
    yaw = _smooth(np.unwrap(yaw_raw), opt.dt, opt.yaw_smoothing)
    t = np.arange(p_all.shape[1]) * opt.dt
    return t, p_all, yaw, segments, starts


def _limit_violations(params: VehicleParams, flat: FlatTrajectory, opt: MissionRefOptions) -> np.ndarray:
    """Samples whose rotor thrusts leave [m, T_max - m] (m = thrust_margin T_max) or whose body
    rates exceed max_body_rate."""
    st = flat_to_state(params, flat)
    m = opt.thrust_margin * params.max_thrust
    bad = (st.u.min(axis=1) < m) | (st.u.max(axis=1) > params.max_thrust - m)
    return bad | (np.abs(st.x[:, 10:13]).max(axis=1) > opt.max_body_rate)


def _stretch(pieces: list[_Piece], starts: list[int], bad: np.ndarray, opt: MissionRefOptions) -> bool:
    """Slow the sparse runs down around their infeasible samples; False if none can be slowed.

    Scaling the speed by k scales the acceleration by ~k^2, the jerk (body rates) by ~k^3 and
    the snap (angular acceleration, so the rotor-thrust differences) by ~k^4, so a few 10 %
    steps bring a short overshoot back into range; the window spreads the slowdown over a
    stretch of path so the profile stays smooth.
    """
    changed = False
    for pc, k0 in zip(pieces, starts):
        if pc.s is None or not pc.sparse:
            continue
        idx = np.flatnonzero(bad[k0:k0 + pc.s.size])
        if idx.size == 0:
            continue
        # a raised-cosine dip around each infeasible stretch of path (a step in the multiplier
        # would itself be a jerk and snap spike); overlapping dips take the deepest
        dist = np.full(pc.s_grid.size, np.inf)
        for s_bad in np.unique(np.round(pc.s[idx], 2)):
            np.minimum(dist, np.abs(pc.s_grid - s_bad), out=dist)
        taper = 0.5 * (1.0 + np.cos(np.pi * np.minimum(dist / opt.stretch_window, 1.0)))
        pc.stretch *= 1.0 - (1.0 - opt.stretch_step) * taper
        _time_piece(pc, opt)
        changed = True
    return changed


def from_mission(items: list[MissionItem], params: VehicleParams, home: Home | None = None,
                 start=None, options: MissionRefOptions | None = None, yaw0: float = 0.0,
                 strict: bool = False, rtl_land: bool = True) -> Reference:
    """A reference through the mission items from ``start`` (ENU m; default: the first item).

    Runs through sparse waypoints honour the vehicle: where the flatness-derived rotor thrusts
    leave [0, T_max] (with ``thrust_margin``) or the body rates exceed ``max_body_rate``, the
    run is slowed down around those samples and rebuilt, until none is left (at most
    ``stretch_iterations`` rounds). A sampled curve (dense waypoints carrying their own speed
    profile, as the lemniscate file) keeps its commanded speeds: what it needs beyond the
    vehicle is clipped with a warning, as for the parametric lemniscate.
    """
    opt = options or MissionRefOptions()
    if opt.yaw_mode not in ("hold", "travel"):
        raise TrajectoryError(f"yaw_mode must be 'hold' or 'travel', got {opt.yaw_mode!r}")
    home = home or Home(0.0, 0.0, 0.0)
    plan, start_yaw = _parse(list(items), home, start, opt, yaw0, rtl_land)
    if not math.isnan(start_yaw):
        yaw0 = start_yaw
    if not plan:
        raise TrajectoryError("the mission asks for no motion: nothing to build a reference from")
    a_max = accel_limit(params, opt)
    pieces: list[_Piece] = []
    for entry in plan:
        if entry[0] in ("hold", "turn"):
            dur, p = entry[1], entry[2]
            n = max(int(round(dur / opt.dt)), 1)
            pd = np.zeros((5, n, 3))
            pd[0] = p
            if entry[0] == "hold":
                yaws = np.full(n, entry[3])
            else:                        # CONDITION_YAW: turn at the item's rate, hovering
                yaws = entry[3] + (entry[4] - entry[3]) * np.arange(1, n + 1) / n
            pieces.append(_Piece(pd, yaws))
        else:
            pieces.append(_run_piece(entry[1], opt, a_max))
    for _ in range(opt.stretch_iterations):
        t, p_all, yaw, segments, starts = _assemble(pieces, opt, yaw0)
        bad = _limit_violations(params, FlatTrajectory(t, p_all, yaw), opt)
        if not bad.any() or not _stretch(pieces, starts, bad, opt):
            break
    t, p_all, yaw, segments, starts = _assemble(pieces, opt, yaw0)
    ref = reference_from_flat(params, FlatTrajectory(t, p_all, yaw), "mission", segments, strict=strict)
    w_max = float(np.abs(ref.x_ref[:, 10:13]).max())
    if w_max > opt.max_body_rate:
        msg = (f"the mission's reference needs body rates up to {w_max:.1f} rad/s, above max_body_rate "
               f"{opt.max_body_rate:g}: lower the speeds or round the corners with more waypoints")
        if strict:
            raise TrajectoryError(msg)
        log.warning(msg)
    return ref


# What the offboard process flies ---------------------------------------------------------------
def flown_reference(items: list[MissionItem], params: VehicleParams, home: Home | None,
                    here: np.ndarray, options: MissionRefOptions | None = None) -> Reference:
    """The part of a mission the offboard process flies, as a reference.

    The process takes off with the vehicle's AUTO.TAKEOFF and lands with its LAND mode, so the
    reference is built from what lies between: a leading NAV_TAKEOFF gives the reference's start
    point (its missing coordinates: ``here``, ENU); items from the first NAV_LAND on are left to
    the vehicle's landing at the end; an RTL is flown up to where its landing starts (above home
    at the RTL altitude), where the vehicle's LAND takes over. DO_JUMP loops are unrolled first.
    """
    body = unroll(list(items))
    for k, it in enumerate(body):
        if it.command in (Cmd.NAV_LAND, Cmd.NAV_RETURN_TO_LAUNCH):
            body = body[:k + int(it.command == Cmd.NAV_RETURN_TO_LAUNCH)]
            break
    start = None
    if body and body[0].command == Cmd.NAV_TAKEOFF:
        pos = item_position_enu(body[0], home)
        start = np.where(np.isnan(pos), np.asarray(here, float), pos)     # lat = lon = 0: above where it is
        body = body[1:]
    return from_mission(body, params, home, start=start, options=options, rtl_land=False)
