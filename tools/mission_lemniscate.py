"""`quadgp mission lemniscate --max-speed V -o FILE`: the paper's lemniscate as a mission file.

Writes a standard mission (QGC WPL 110 `.waypoints`/`.txt`, or QGC `.plan` JSON) that any ground
station can upload: a take-off to the curve's start, then dense waypoints on
x = r cos th - r, y = r sin th cos th, z = altitude, each preceded by a DO_CHANGE_SPEED with the
parametric reference's speed over that leg (the ramp from hover to the peak and back).
`offboard.trajectory.from_mission` rebuilds the reference from it (within 5 cm of the curve and
3 % of the peak speed; checked by tests/test_trajectory.py and printed here).
"""
from __future__ import annotations

import argparse
import sys

DESCRIPTION = __doc__.splitlines()[0].split(": ", 1)[1]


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

    import numpy as np

    from models.mission import Home, MissionFileError, read_mission, write_mission
    from models.params import ParamsError, load_params
    from offboard.mission_ref import lemniscate_mission
    from offboard.trajectory import TrajectoryError, from_mission, lemniscate_path

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        params = load_params(args.params)
        home = Home(*args.home)
        items = lemniscate_mission(params, args.max_speed, home, frame=args.frame,
                                   points_per_lap=args.points_per_lap, takeoff=not args.no_takeoff,
                                   radius=args.radius, altitude=args.altitude, accel=args.accel,
                                   laps_at_peak=args.laps_at_peak)
        write_mission(args.output, items, home)
    except (ParamsError, TrajectoryError, MissionFileError, ValueError) as exc:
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
