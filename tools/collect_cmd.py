"""`quadgp collect -o DATASET`: fly the nominal MPC through the SITL and offboard processes and
write the GP training data (eq. 8 labels from the offboard estimate, the SITL's truth beside them).

Each flight is two real processes, as on a vehicle and its companion computer: `python -m sitl
--lockstep --truth-log ...` and `python -m offboard --controller nominal --mission ... --arm
--log ...`, on free UDP ports (tools.processes, one folder per flight). Lockstep makes a flight
a function of its seed, so `--workers` (default 2) flights at once give the serial data set. For
quick development `--backend harness` flies the same simulator, Kalman filter and MPC in this
process (tools.harness: no MAVLink, no take-off; the MPC's own node-0 rotor thrusts for the
labels). Flights are flown from a plan (default: the lemniscate ramped up to 12 m/s at the crossing, the top of the paper's Fig. 5 sweep, i.e. about
8.5 m/s along each body axis, then 8 and 5 m/s, alternating with random point-to-point flights
with legs up to 12 m/s, as uzh-rpg/data_driven_mpc collects: a leg along a body axis reaches the
speeds the diagonal lemniscate does not) until the data set holds `--samples` samples.
"""
from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from sitl.simulator import FDM_DEFAULT_PARAMS, FDMS, default_params
from tools.processes import FlightPaths, PairSetup, ProcessPair

DESCRIPTION = __doc__.split("\n\n")[0].split(": ", 1)[1].replace("\n", " ")
DEFAULT_PLAN = "lemniscate:12,random,lemniscate:8,random,lemniscate:5,random"


@dataclass(frozen=True)
class FlightPlanItem:
    kind: str            # "lemniscate" | "random"
    speed: float         # lemniscate: peak speed; random: the largest leg speed


def parse_plan(text: str, random_speed: float) -> list[FlightPlanItem]:
    items = []
    for word in (w.strip() for w in text.split(",") if w.strip()):
        kind, _, value = word.partition(":")
        if kind not in ("lemniscate", "random"):
            raise ValueError(f"plan item {word!r}: use lemniscate[:PEAK_SPEED] or random[:MAX_SPEED]")
        try:
            speed = float(value) if value else (11.24 if kind == "lemniscate" else random_speed)
        except ValueError:
            raise ValueError(f"plan item {word!r}: the speed after ':' must be a number") from None
        if not (math.isfinite(speed) and speed > 0):
            raise ValueError(f"plan item {word!r}: the speed must be positive")
        items.append(FlightPlanItem(kind, speed))
    if not items:
        raise ValueError("empty flight plan")
    return items


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("-o", "--output", required=True, metavar="DATASET", help="dataset file to write (.npz)")
    p.add_argument("--samples", type=int, default=10_000, help="fly until the data set holds this many samples")
    p.add_argument("--max-flights", type=int, default=40, help="stop after this many flights in any case")
    p.add_argument("--plan", default=DEFAULT_PLAN,
                   help="comma-separated flights, cycled: lemniscate[:PEAK_SPEED] (m/s at the crossing) "
                        "or random[:MAX_SPEED] (random point-to-point waypoints)")
    p.add_argument("--laps-at-peak", type=float, default=2.0, help="lemniscate laps at the peak rate")
    p.add_argument("--random-waypoints", type=int, default=10, help="waypoints per random flight")
    p.add_argument("--random-speed", type=float, default=12.0, help="largest leg speed of random flights, m/s")
    p.add_argument("--noise", choices=("paper", "off"), default="paper", help="SITL measurement noise")
    p.add_argument("--params", default=None,
                   help="vehicle parameter set (name or TOML path) of the SITL and the nominal MPC; default: "
                        f"the --fdm's own ({', '.join(f'{k}: {v}' for k, v in FDM_DEFAULT_PARAMS.items())})")
    p.add_argument("--fdm", choices=FDMS, default="native",
                   help="the truth's flight dynamics, in both backends (rotorpy needs pip install -e '.[rotorpy]')")
    p.add_argument("--seed", type=int, default=0, help="seed of the first flight (flight i uses seed + i)")
    p.add_argument("--keep-logs", metavar="DIR", default=None,
                   help="keep each flight's folder (mission, flight log, truth log, process logs) here "
                        "(default: a temp dir)")
    p.add_argument("--timeout", type=float, default=600.0, help="wall seconds allowed per flight")
    p.add_argument("--workers", type=int, default=2,
                   help="flights at once (processes backend; each lockstep flight is a function of its seed, so "
                        "the data set is the same for any value: a flight flown past --samples is dropped)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (logs and scripts)")
    p.add_argument("--backend", choices=("processes", "harness"), default="processes",
                   help="the real SITL + offboard processes, or the in-process harness (development)")


# --------------------------------------------------------------------------------------------
# missions
# --------------------------------------------------------------------------------------------
def random_mission(params, n_waypoints: int, max_speed: float, seed: int):
    """TAKEOFF, then random waypoints 3..10 m apart inside a 16 m x 16 m x (1.5..5 m) box, each
    leg with its own random speed (DO_CHANGE_SPEED), every third waypoint a stop (hold 0.5 s) so
    the data hold accelerations from rest as well as turns at speed."""
    import numpy as np

    from models.px4 import Cmd
    from models.mission import Frame, MissionItem, enu_item, local_item

    rng = np.random.default_rng(seed)
    p = np.array([0.0, 0.0, 2.5])
    items = [local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -p[2])]
    for i in range(n_waypoints):
        for _ in range(100):
            step = rng.normal(size=3)
            step[2] *= 0.4
            step *= rng.uniform(3.0, 10.0) / np.linalg.norm(step)
            q = p + step
            if np.all(np.abs(q[:2]) <= 8.0) and 1.5 <= q[2] <= 5.0:
                break
        else:
            q = np.array([0.0, 0.0, 2.5])
        speed = float(rng.uniform(1.5, max_speed))
        items.append(MissionItem(len(items), int(Frame.MISSION), int(Cmd.DO_CHANGE_SPEED), param1=1.0,
                                 param2=speed, param3=-1.0, param4=0.0))
        hold = 0.5 if i % 3 == 2 else 0.0
        items.append(enu_item(len(items), Cmd.NAV_WAYPOINT, q, params=(hold, 0.0, 0.0)))
        p = q
    return items


def write_flight_mission(item: FlightPlanItem, args, seed: int, path: Path) -> None:
    from models.mission import write_mission
    from models.params import load_params
    from tools.missions import lemniscate_mission

    params = load_params(args.params)
    if item.kind == "lemniscate":
        # the default waypoint density: from_mission flies a densely sampled curve at the speeds it
        # carries, but treats a coarser one as sparse waypoints and slows it to its own limits
        items = lemniscate_mission(params, item.speed, laps_at_peak=args.laps_at_peak)
    else:
        items = random_mission(params, args.random_waypoints, item.speed, seed)
    write_mission(path, items)


# --------------------------------------------------------------------------------------------
# one flight through the two processes
# --------------------------------------------------------------------------------------------
def fly_once(item: FlightPlanItem, args, seed: int, out: Path) -> FlightPaths:
    """Fly one plan item with the nominal controller, its files in the folder out; RuntimeError
    (tools.processes.ProcessError included) with the processes' words."""
    pair = ProcessPair(PairSetup(out=out, controller="nominal", params=args.params, fdm=args.fdm, noise=args.noise,
                                 seed=seed))
    write_flight_mission(item, args, seed, pair.paths.mission)
    with pair:
        pair.start()
        code = pair.wait(args.timeout)
    if code != 0:
        tail = pair.paths.offboard_log.read_text(errors="replace").strip().splitlines()[-5:]
        raise RuntimeError(f"offboard process exited {code}: " + " | ".join(tail))
    if not pair.paths.truth.is_file():
        raise RuntimeError(f"the SITL wrote no truth log; see {pair.paths.sitl_log}")
    return pair.paths


# --------------------------------------------------------------------------------------------
# one flight in this process (tools.harness), for development
# --------------------------------------------------------------------------------------------
def fly_harness(item: FlightPlanItem, args, seed: int, flight: int, nominal):
    """The same simulator, Kalman filter and MPC without the links; starts hovering at the
    reference's start (no take-off). Samples as from the processes, labels from the filter."""
    from models.dataset import samples_from_log
    from models.mission import Home
    from offboard.estimator import build_estimator
    from offboard.mpc import MPC
    from offboard.reference.mission import from_mission
    from offboard.reference.trajectory import lemniscate
    from sitl.simulator import Simulator
    from tools import harness

    params = nominal.params
    if item.kind == "lemniscate":
        ref = lemniscate(params, item.speed, laps_at_peak=args.laps_at_peak)
    else:
        items = [it for it in random_mission(params, args.random_waypoints, item.speed, seed) if it.seq > 0]
        ref = from_mission(items, params, Home(0.0, 0.0, 0.0), start=[0.0, 0.0, 2.5])

    sim = Simulator(params, fdm=args.fdm, noise=args.noise, seed=seed)
    res = harness.fly(MPC(nominal, controller="nominal"), ref, sim, estimator=build_estimator(params))
    return samples_from_log(nominal, res.t, res.x_est, res.rotors, x_true=res.x_true, valid=res.ok, flight=flight)


# --------------------------------------------------------------------------------------------
def run(args: argparse.Namespace) -> int:
    import numpy as np
    from tqdm import tqdm

    from models.dataset import concatenate, save_dataset
    from models.dynamics import NominalModel
    from models.params import ParamsError, load_params
    from offboard.flightlog import FlightLogError, load_flight_log
    from sitl.truth_log import load_truth_log
    from tools.gp_data import dataset_from_logs

    args.params = args.params or default_params(args.fdm)
    try:
        plan = parse_plan(args.plan, args.random_speed)
        nominal = NominalModel(load_params(args.params))
    except (ValueError, ParamsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    tmp = None
    if args.keep_logs:
        logdir = Path(args.keep_logs)
        logdir.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="quadgp-collect-")
        logdir = Path(tmp.name)
    if args.workers < 1:
        print("error: --workers must be >= 1", file=sys.stderr)
        return 2

    def fly(i: int):
        item, seed = plan[i % len(plan)], args.seed + i
        if args.backend == "harness":
            return fly_harness(item, args, seed, i, nominal)
        paths = fly_once(item, args, seed, logdir / f"flight{i:03d}_{item.kind}")
        return dataset_from_logs(nominal, load_flight_log(paths.log), load_truth_log(paths.truth), flight=i)

    parts, flown, n = [], [], 0
    bar = tqdm(total=args.samples, desc="samples", unit="sample", disable=getattr(args, "no_progress", False))
    started = time.time()
    workers = 1 if args.backend == "harness" else args.workers    # the harness flies in this process
    pool = ThreadPoolExecutor(max_workers=workers)                # threads: each flight waits on its processes
    running = {i: pool.submit(fly, i) for i in range(min(workers, args.max_flights))}
    try:
        for i in range(args.max_flights):
            if n >= args.samples:
                break
            item, seed = plan[i % len(plan)], args.seed + i
            bar.set_postfix_str(f"flight {i}: {item.kind} {item.speed:g} m/s")
            try:
                ds = running.pop(i).result()
            except (RuntimeError, FlightLogError, ValueError, OSError) as exc:
                print(f"\nerror: flight {i} ({item.kind} {item.speed:g} m/s, seed {seed}) failed: {exc}",
                      file=sys.stderr)
                return 1
            if i + workers < args.max_flights and n + len(ds) < args.samples:
                running[i + workers] = pool.submit(fly, i + workers)
            parts.append(ds)
            flown.append({"flight": i, "kind": item.kind, "speed": item.speed, "seed": seed, "samples": len(ds),
                          "v_body_max": np.abs(ds.v_body).max(axis=0).round(2).tolist()})
            n += len(ds)
            bar.update(len(ds))
    finally:
        bar.close()
        pool.shutdown(wait=True, cancel_futures=True)   # waits for a flight still in the air (dropped)
        if tmp is not None:
            tmp.cleanup()
    if n < args.samples:
        print(f"warning: only {n} samples after {len(parts)} flights (--max-flights {args.max_flights})",
              file=sys.stderr)
    source = ("sitl + offboard processes, lockstep" if args.backend == "processes"
              else "in-process harness (development)")
    meta = {"params": args.params, "fdm": args.fdm, "noise": args.noise, "source": f"quadgp collect ({source}, nominal MPC)",
            "backend": args.backend, "plan": args.plan, "seed": args.seed, "flights": flown,
            "laps_at_peak": args.laps_at_peak, "random_waypoints": args.random_waypoints,
            "wall_time_s": round(time.time() - started, 1)}
    ds = concatenate(parts, meta)
    save_dataset(ds, args.output)
    vmax = np.abs(ds.v_body).max(axis=0)
    print(f"wrote {args.output}: {len(ds)} samples from {len(parts)} flights "
          f"(|v_body| up to {vmax[0]:.1f}, {vmax[1]:.1f}, {vmax[2]:.1f} m/s; label std "
          f"{', '.join(f'{s:.2f}' for s in ds.label.std(axis=0))} m/s^2; "
          f"estimate-vs-truth label std {', '.join(f'{s:.2f}' for s in (ds.label - ds.truth.label).std(axis=0))})")
    return 0
