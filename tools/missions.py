"""`quadgp mission lemniscate --max-speed V -o FILE`: the paper's lemniscate as a mission file.

Mission authoring: :func:`lemniscate_mission` makes the items (the curve from models.lemniscate,
each point through the mission-frame boundary, models.mission.enu_item), the command writes them.
Writes a standard mission (QGC WPL 110 `.waypoints`/`.txt`, or QGC `.plan` JSON) that any ground
station can upload: a take-off to the curve's start, then dense waypoints on
x = r cos th - r, y = r sin th cos th, z = altitude, each preceded by a DO_CHANGE_SPEED with the
parametric reference's speed over that leg (the ramp from hover to the peak and back).
`offboard.reference.mission.from_mission` rebuilds the reference from it (within 5 cm of the curve and
3 % of the peak speed; checked by tests/test_trajectory.py and printed here).
"""
from __future__ import annotations

import argparse
import math
import sys

import numpy as np

from models.lemniscate import LemniscateSpec, lemniscate_points, ramped_phase
from models.px4 import Cmd
from models.mission import Frame, Home, MissionItem, enu_item
from models.params import VehicleParams

DESCRIPTION = __doc__.splitlines()[0].split(": ", 1)[1]


def lemniscate_mission(params: VehicleParams, max_speed: float = 11.24, home: Home | None = None,
                       frame: str = "local", points_per_lap: int = 128, takeoff: bool = True,
                       **lemniscate_kw) -> list[MissionItem]:
    """The paper's lemniscate as standard mission items: dense waypoints on the curve, with a
    DO_CHANGE_SPEED before each carrying the average speed of the parametric reference over
    that leg (so the speed profile, ramp included, travels with the file).

    frame "local" (MAV_FRAME_LOCAL_NED, metres as floats, the default) keeps the points exact;
    "global" (GLOBAL_RELATIVE_ALT_INT around ``home``) quantises them to 1e-7 deg (~1 cm), which
    from_mission's least-squares path absorbs at the price of noisier body rates.
    """
    if frame not in ("local", "global"):
        raise ValueError(f"frame must be 'local' or 'global', got {frame!r}")
    home = home or Home(47.397742, 8.545594, 488.0)
    spec = LemniscateSpec(max_speed=max_speed, **lemniscate_kw)
    th_end = spec.theta_end()
    n = max(int(math.ceil(th_end / (2 * math.pi) * points_per_lap)), 2)
    theta = np.linspace(0.0, th_end, n + 1)
    pts = lemniscate_points(spec, theta)
    # time at which the parametric curve passes each theta: invert theta(t) on a dense grid
    tg = np.linspace(0.0, spec.duration - 2 * spec.pad, 200001)
    th_t = ramped_phase(tg, spec.omega, spec.t_ramp, spec.t_hold)[0]
    t_at = np.interp(theta, th_t, tg)
    dense = lemniscate_points(spec, np.linspace(0.0, th_end, 200 * n + 1))
    seg_len = np.linalg.norm(np.diff(dense, axis=0), axis=1).reshape(n, 200).sum(axis=1)
    leg_speed = seg_len / np.diff(t_at)

    item_frame = Frame.LOCAL_NED if frame == "local" else Frame.GLOBAL_RELATIVE_ALT_INT

    def wp(seq, cmd, p):
        # every waypoint carries the held yaw, so any yaw mode keeps it
        return enu_item(seq, cmd, p, frame=item_frame, home=home, yaw=spec.yaw)

    items: list[MissionItem] = [wp(0, Cmd.NAV_TAKEOFF if takeoff else Cmd.NAV_WAYPOINT, pts[0])]
    last = None
    for i in range(1, n + 1):
        v = float(round(leg_speed[i - 1], 3))
        if v != last:
            items.append(MissionItem(len(items), int(Frame.MISSION), int(Cmd.DO_CHANGE_SPEED), param1=1.0,
                                     param2=v, param3=-1.0, param4=0.0))
            last = v
        items.append(wp(len(items), Cmd.NAV_WAYPOINT, pts[i]))
    return items


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("--max-speed", type=float, default=11.24, help="peak speed at the crossing, m/s (paper: 11.24)")
    p.add_argument("-o", "--output", required=True, help="mission file to write: .waypoints, .txt or .plan")
    p.add_argument("--params", default="hummingbird", help="vehicle parameter set (name or TOML path)")
    p.add_argument("--radius", type=float, default=5.0, help="r, m")
    p.add_argument("--altitude", type=float, default=2.5, help="z, m above home")
    p.add_argument("--accel", type=float, default=2.5, help="tangential acceleration scale of the ramps, m/s^2")
    p.add_argument("--laps-at-peak", type=float, default=1.0, help="laps flown at the peak rate (>= 0.5)")
    p.add_argument("--frame", choices=("local", "global"), default="local",
                   help="local NED metres (exact) or global lat/lon relative altitude around --home")
    p.add_argument("--home", type=float, nargs=3, default=(47.397742, 8.545594, 488.0), metavar=("LAT", "LON", "ALT"),
                   help="home for the global frame and the .plan file")
    p.add_argument("--points-per-lap", type=int, default=128, help="waypoints per lap of the curve")
    p.add_argument("--no-takeoff", action="store_true", help="start with a waypoint instead of NAV_TAKEOFF")
    p.add_argument("--no-check", action="store_true", help="skip rebuilding the reference to report the round trip")


def run(args: argparse.Namespace) -> int:
    import logging

    from models.lemniscate import lemniscate_path
    from models.mission import MissionFileError, read_mission, write_mission
    from models.params import ParamsError, load_params
    from offboard.reference.mission import from_mission

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        params = load_params(args.params)
        home = Home(*args.home)
        items = lemniscate_mission(params, args.max_speed, home, frame=args.frame,
                                   points_per_lap=args.points_per_lap, takeoff=not args.no_takeoff,
                                   radius=args.radius, altitude=args.altitude, accel=args.accel,
                                   laps_at_peak=args.laps_at_peak)
        write_mission(args.output, items, home)
    except (ParamsError, MissionFileError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {len(items)} items to {args.output}")
    if args.no_check:
        return 0
    ref = from_mission(read_mission(args.output), params, home)
    run_seg = [s for s in ref.segments if s.kind == "run"][-1]
    sel = (ref.t >= run_seg.t0) & (ref.t <= run_seg.t1)
    curve = lemniscate_path(np.linspace(0.0, 60.0, 300001), args.radius, args.altitude)[0]
    from scipy.spatial import cKDTree
    dist, _ = cKDTree(curve).query(ref.x_ref[sel, 0:3])
    peak = float(ref.speed.max())
    print(f"round trip: reference from the file stays within {dist.max() * 100:.2f} cm of the curve; "
          f"peak speed {peak:.3f} m/s ({(peak / args.max_speed - 1) * 100:+.2f} % of {args.max_speed:g}); "
          f"duration {ref.duration:.2f} s")
    return 0
