"""`quadgp bench physics`: how fast the truth simulator steps, native against JSBSim and rotorpy.

One step = rate controller (when due, default 500 Hz) + motors + drag + backend integration +
sensor (when due), i.e. exactly what Simulator.step does at the physics rate, run as the SITL runs
it: ``Simulator.advance`` one sensor period (10 steps at the defaults) at a time. The native backend
is measured twice: its compiled step (sitl/native_step.c, the default) and its Python step. The
vehicle flies in the air (hover with alternating small body-rate commands) so the ground shortcut
is never taken. The backend's step alone is timed too, to separate the engine from the shared
Python (for rotorpy, which includes its motors and aerodynamics, that is its motors + wrench +
rigid body; for the compiled step there is no separate engine: null).
Both clocks are reported: CPU time of this process (what one core can do; robust on a
shared machine) and wall time (what you see now, with whatever else is running).
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict, dataclass

from sitl.simulator import FDM_DEFAULT_PARAMS, FDMS
from tools.report import machine

DESCRIPTION = (
    "Benchmarks. `physics`: steps per second of the SITL physics + rate controller at the physics "
    "rate (1 kHz default), native, JSBSim and rotorpy backends, in one run; real-time factor = steps/s "
    "divided by the physics rate. `gp`: the GP evaluators (numpy single point, batched 10,000 "
    "points, CasADi) of --model, their times and agreement. `mpc`: per-step time of the controllers. "
    "`flight`: one lockstep SITL + offboard process flight of the lemniscate (as `quadgp fly`), its "
    "real-time factor and where its wall time goes (docs/performance.md). A table by default, JSON with --json."
)
# gp: tools/bench_gp.py (GP evaluator speed and agreement); mpc: tools/bench_mpc.py;
# flight: tools/bench_flight.py (one lockstep process flight and where its wall time goes)
TARGETS = ("physics", "gp", "mpc", "flight")


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", choices=TARGETS, help="what to measure")
    p.add_argument("--params", default=None,
                   help="vehicle parameter set (name or TOML path); default: each backend's own "
                        f"({', '.join(f'{k}: {v}' for k, v in FDM_DEFAULT_PARAMS.items())})")
    p.add_argument("--fdm", nargs="+", choices=FDMS, default=list(FDMS),
                   help="backends to measure (rotorpy needs pip install -e '.[rotorpy]')")
    p.add_argument("--steps", type=int, default=20000, help="physics steps per repeat")
    p.add_argument("--repeats", type=int, default=3, help="repeats per backend; the best is reported")
    p.add_argument("--no-drag", action="store_true", help="measure without the drag model")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    from tools import bench_mpc   # light module: heavy imports happen in its run()
    bench_mpc.configure(p)
    g = p.add_argument_group("bench flight")
    g.add_argument("--max-speed", type=float, default=8.0, help="flight: peak speed of the lemniscate, m/s")
    g.add_argument("--out", default=None, help="flight: keep the flights' folders here (default: a temporary folder)")
    p.add_argument("--model", default=None,
                   help="gp: GP model file (default: the shipped one; 'synthetic': train one on synthetic data)")


@dataclass
class PhysicsBench:
    fdm: str
    step: str                  # native: "compiled" or "python" (sitl/simulator.toml [native] step); others: "python"
    params: str
    physics_rate_hz: int
    rate_ctrl_rate_hz: int
    drag: bool
    steps: int
    repeats: int
    steps_per_s_cpu: float     # best repeat, process CPU time
    steps_per_s_wall: float    # best repeat, wall clock
    realtime_factor_cpu: float
    realtime_factor_wall: float
    backend_only_steps_per_s_cpu: float | None   # the rigid body + ground alone (fdm.step), best repeat


def bench_physics(params: str | None, fdm: str, steps: int, repeats: int, drag: bool, progress: bool,
                  native_step: str | None = None) -> PhysicsBench:
    from tqdm import tqdm

    from models.dynamics import hover_state
    from sitl.simulator import Simulator, default_params

    sim = Simulator(params or default_params(fdm), fdm=fdm, noise="paper", drag=drag, seed=0, native_step=native_step)
    hover = sim.params.mass * sim.params.gravity
    tick = sim.physics_rate // sim.sensor_rate     # steps per Simulator.advance, as the SITL's tick
    chunk = 25 * tick                              # steps between command changes (0.25 s)
    steps = max(tick, steps // tick * tick)
    best_cpu = best_wall = 0.0
    bar = tqdm(total=repeats * steps, desc=f"bench {fdm}", unit="step", disable=not progress, leave=False)
    for _ in range(repeats):
        sim.reset(hover_state([0.0, 0.0, 50.0]))
        wall0, cpu0 = time.perf_counter(), time.process_time()
        done, sign = 0, 1.0
        while done < steps:
            n = min(chunk, steps - done)
            sim.set_rate_command(hover, (0.3 * sign, -0.3 * sign, 0.2 * sign))
            for _ in range(n // tick):
                sim.advance(tick * sim.dt)
            done += n
            sign = -sign
        wall, cpu = time.perf_counter() - wall0, time.process_time() - cpu0
        bar.update(steps)
        if sim.on_ground:
            raise RuntimeError("benchmark flight reached the ground: the measurement would be wrong")
        best_wall = max(best_wall, steps / wall)
        best_cpu = max(best_cpu, steps / cpu) if cpu > 0 else best_cpu
    bar.close()
    backend_only = _backend_only(sim, steps, repeats) if sim.native_step != "compiled" else None
    rate = sim.physics_rate
    return PhysicsBench(fdm=fdm, step=sim.native_step or "python", params=sim.params.name, physics_rate_hz=rate,
                        rate_ctrl_rate_hz=sim.rate_ctrl_rate, drag=drag, steps=steps,
                        repeats=repeats, steps_per_s_cpu=round(best_cpu, 1), steps_per_s_wall=round(best_wall, 1),
                        realtime_factor_cpu=round(best_cpu / rate, 1), realtime_factor_wall=round(best_wall / rate, 1),
                        backend_only_steps_per_s_cpu=None if backend_only is None else round(backend_only, 1))


def _backend_only(sim, steps: int, repeats: int) -> float:
    """Steps/s of the backend's step alone (hover thrusts, no drag): the engine without the shared
    Python of motors, drag, rate controller and sensors. A backend that includes its motors and
    aerodynamics (rotorpy) is stepped with hover rotor speed commands: its motors, wrench and rigid body."""
    from models.dynamics import hover_state
    u = [sim.params.hover_thrust] * 4
    zero = (0.0, 0.0, 0.0)
    best = 0.0
    fdm = sim.fdm
    if "motors" in getattr(fdm, "includes", ()):
        w = [float(c) for c in sim.params.speed_from_thrust(u)]
        def step(_u, _f, _t):
            fdm.step_rotors(w)
    else:
        step = fdm.step
    for _ in range(repeats):
        fdm.reset(hover_state([0.0, 0.0, 50.0]), thrusts=u)
        cpu0 = time.process_time()
        for _ in range(steps):
            step(u, zero, zero)
        cpu = time.process_time() - cpu0
        best = max(best, steps / cpu) if cpu > 0 else best
    sim.reset()
    return best


def run(args: argparse.Namespace) -> int:
    if args.target == "mpc":
        from tools.bench_mpc import run as run_mpc
        return run_mpc(args)
    if args.target == "flight":
        from tools.bench_flight import run as run_flight
        return run_flight(args)
    if args.target == "gp":
        from tools.bench_gp import run_gp_bench
        return run_gp_bench(args.model, repeats=args.repeats, as_json=args.json)
    if args.steps < 100 or args.repeats < 1:
        print("error: --steps must be >= 100 and --repeats >= 1", file=sys.stderr)
        return 2
    runs = [(fdm, step) for fdm in args.fdm for step in (("compiled", "python") if fdm == "native" else (None,))]
    try:
        results = [bench_physics(args.params, fdm, args.steps, args.repeats, not args.no_drag, not args.json, step)
                   for fdm, step in runs]
    except (ValueError, RuntimeError) as exc:
        others = [f for f in args.fdm if f != "rotorpy"]
        hint = (f" (or measure the others only: --fdm {' '.join(others)})"
                if "rotorpy" in args.fdm and "[rotorpy]" in str(exc) and others else "")
        print(f"error: {exc}{hint}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"target": "physics", "results": [asdict(r) for r in results],
                          "machine": machine()}, indent=2))
        return 0
    print(f"physics + rate controller, {results[0].params}, {results[0].physics_rate_hz} Hz physics, "
          f"{results[0].rate_ctrl_rate_hz} Hz rate loop, drag {'on' if results[0].drag else 'off'}, "
          f"best of {args.repeats} x {args.steps} steps")
    print(f"{'backend':<8} {'step':<9} {'steps/s (cpu)':>14} {'x real time':>12} {'steps/s (wall)':>15} {'x real time':>12}"
          f" {'engine alone/s':>15}")
    for r in results:
        alone = "-" if r.backend_only_steps_per_s_cpu is None else f"{r.backend_only_steps_per_s_cpu:,.0f}"
        print(f"{r.fdm:<8} {r.step:<9} {r.steps_per_s_cpu:>14,.0f} {r.realtime_factor_cpu:>12.1f} "
              f"{r.steps_per_s_wall:>15,.0f} {r.realtime_factor_wall:>12.1f} {alone:>15}")
    print("engine alone: the backend's step only (rigid body + ground; rotorpy: its motors + wrench + rigid "
          "body), without quadgp's shared motors, drag, rate controller and sensors; the compiled step has "
          "no separate engine (-). Steps run as the SITL runs them: one sensor period per Simulator.advance")
    m = machine()
    print(f"machine: {m['cpus']} cpus, load average {m['load_average_1min']} (wall numbers share the machine)")
    return 0
