"""`quadgp bench mpc`: per-step controller time of nominal, gp-full and gp-ref on one lemniscate.

The three controllers fly the same lemniscate reference in the in-process closed loop
(tools.harness: SITL physics + MPC), each on its own simulator, one control step of each in
turn, so that the shared machine's load varies alike for the three. The per-step time is the whole
``MPC.step``: reference sampling, corrections, QP data (compiled or VM), the HPIPM solve and
unpacking; median, p95 and max over the flight. The gp-ref precompute (one batched prediction
along the whole reference, before flight) is timed separately. The paper's figures (Table I,
ACADOS on their machine) are printed beside ours; they are not the same machine or the same
solver build, so compare ratios rather than milliseconds. ``--step both`` flies each controller
with the compiled step and with the Python step, the six in turn: the A/B of docs/performance.md
("The MPC step") in one sitting.
"""
from __future__ import annotations

import argparse
import json
import math
import time
from dataclasses import asdict, dataclass, replace

PAPER_MS = {"nominal": 1.489, "gp-full": 4.527, "gp-ref": 3.452}
CONTROLLERS = ("nominal", "gp-full", "gp-ref")


def configure(p: argparse.ArgumentParser) -> None:
    """Options of the `mpc` target (added to `quadgp bench`)."""
    g = p.add_argument_group("bench mpc")
    g.add_argument("--speed", type=float, default=11.24, help="lemniscate peak speed, m/s (paper: 11.24)")
    g.add_argument("--duration", type=float, default=30.0,
                   help="length of the lemniscate reference, s (laps at peak chosen to fill it)")
    g.add_argument("--residual", default="auto",
                   help="residual model for gp-full/gp-ref: 'auto' (the trained GP if models/data has one, "
                        "else 'synthetic-gp'), 'synthetic-gp' (a 20-point sparse GP fitted here to the drag "
                        "law), 'analytic' (the drag law itself), or a GP model file")
    g.add_argument("--noise", default="paper", help="sensor noise preset of the simulator ('paper' or 'off')")
    g.add_argument("--seed", type=int, default=0, help="simulator seed")
    g.add_argument("--settings", default=None, help="MPC settings TOML (default offboard/settings/default.toml)")
    g.add_argument("--step", choices=("settings", "compiled", "python", "both"), default="settings",
                   help="the MPC step route: the settings' (default), 'compiled' (offboard.mpc_step), 'python' "
                        "(the numpy step), or 'both': each controller with each route, all six in turn (A/B)")
    g.add_argument("--sequential", action="store_true",
                   help="fly the controllers one after the other (warm caches: lower absolute times, but a "
                        "load burst on the shared machine then hits one controller only) instead of in turn")


@dataclass
class ControllerTiming:
    controller: str
    route: str                 # "gcc" or "vm" (QP data)
    qp_route: str              # "hpipm-direct" or "casadi-conic" (the QP solver)
    step_route: str            # "compiled" (offboard.mpc_step) or "python" (the numpy step)
    steps: int
    median_ms: float
    p95_ms: float
    max_ms: float
    mean_ms: float
    failures: int
    rms_error_m: float
    mean_error_m: float
    build_s: float             # construction incl. compilation (0-ish on a cache hit)
    paper_ms: float
    qp_fast_path_share: float  # QPs solved by the fast path (active set, KKT checked: exact, no IPM)
    ipm_solves: int            # QPs that needed HPIPM's interior point
    ipm_iterations_mean: float # its iterations per such QP


def make_residual(name: str, params, seed: int = 0):
    """(residual model, description)."""
    from models.residual import AnalyticDragResidual
    from offboard.settings import ANALYTIC_MODEL
    if name == ANALYTIC_MODEL:
        return AnalyticDragResidual(params), "analytic drag law (models.residual.AnalyticDragResidual)"
    from models import gp
    if name == "auto":
        path = gp.default_model_path()
        if path.exists():
            return gp.load_model(path), f"trained GP {path}"
        name = "synthetic-gp"
    if name == "synthetic-gp":
        import numpy as np
        import torch
        torch.set_num_threads(1)
        rng = np.random.default_rng(seed)
        law = AnalyticDragResidual(params)
        v = rng.uniform(-12.0, 12.0, (2000, 3))
        a = law.predict_batch(v) + 0.05 * rng.standard_normal(v.shape)
        return (gp.train_gp_residual(v, a, gp.FitSettings(restarts=1, output_scaling="none")),
                "sparse GP (20 inducing points per axis) fitted here to the drag law, seed %d" % seed)
    return gp.load_model(name), f"GP model file {name}"


def bench_mpc(speed: float, duration: float, residual_name: str, noise: str, seed: int,
              settings_path: str | None, progress: bool = True, sequential: bool = False,
              step: str = "settings") -> dict:
    import numpy as np

    from models.dynamics import NominalModel
    from models.params import load_params
    from offboard.mpc import MPC, MPCSettings
    from models.lemniscate import LemniscateSpec
    from offboard.reference.trajectory import lemniscate
    from sitl.simulator import Simulator
    from tools.harness import fly, fly_together

    params = load_params("hummingbird")
    model = NominalModel(params)
    settings = MPCSettings.load(settings_path)
    routes = {"settings": (settings.step,), "both": ("compiled", "python")}.get(step, (step,))
    spec = LemniscateSpec(max_speed=speed)
    laps = max(0.5, (duration - 2 * spec.pad - 2 * spec.t_ramp) * spec.omega / (2 * math.pi))
    ref = lemniscate(params, speed, laps_at_peak=laps)
    residual, res_desc = make_residual(residual_name, params, seed)
    out: list[ControllerTiming] = []
    mpcs, builds = [], []
    for route in routes:
        for c in CONTROLLERS:
            if progress:
                print(f"  building {c} ({route} step) ...", flush=True)
            t0 = time.perf_counter()
            mpcs.append(MPC(model, replace(settings, step=route), c, None if c == "nominal" else residual))
            builds.append(time.perf_counter() - t0)
    if progress:
        print(f"  flying the {len(mpcs)} {'one after the other' if sequential else 'in turn'}, "
              f"{ref.duration:.1f} s each ...", flush=True)
    sims = [Simulator(params, noise=noise, seed=seed) for _ in mpcs]
    if sequential:
        results = [fly(m, ref, s) for m, s in zip(mpcs, sims)]
    else:                                     # in turn, so that the machine's load varies alike
        results = fly_together(mpcs, ref, sims)
    qp_counts = [replace(m.qp_fast) for m in mpcs]     # before prepare() below resets them
    gp_ref = mpcs[CONTROLLERS.index("gp-ref")]
    times = []
    for _ in range(5):                        # the precompute on its own, best of 5
        gp_ref.prepare(ref)
        times.append(gp_ref.precompute_time)
    precompute_ms = 1e3 * min(times)
    for mpc, r, build, qc in zip(mpcs, results, builds, qp_counts):
        st, c = 1e3 * r.solve_time, mpc.controller
        out.append(ControllerTiming(c, mpc.route, mpc.qp_route, mpc.step_route, int(st.size), float(np.median(st)), float(np.percentile(st, 95)),
                                    float(st.max()), float(st.mean()), r.failures, r.rms_error, r.mean_error,
                                    build, PAPER_MS[c], qc.share, qc.solves - qc.fast,
                                    qc.ipm_iterations / max(1, qc.solves - qc.fast)))
    by = {t.controller: t for t in out[:len(CONTROLLERS)]}    # the first route's
    by_route = {}
    for i, route in enumerate(routes):
        group = {t.controller: t.median_ms for t in out[i * len(CONTROLLERS):(i + 1) * len(CONTROLLERS)]}
        by_route[route] = {"gp-ref/nominal": group["gp-ref"] / group["nominal"],
                           "gp-full/nominal": group["gp-full"] / group["nominal"]}
    return {
        "target": "mpc",
        "reference": {"name": ref.name, "duration_s": ref.duration, "samples": int(ref.t.size),
                      "peak_speed": float(ref.speed.max())},
        "residual": res_desc,
        "noise": noise,
        "schedule": "sequential" if sequential else "interleaved",
        "settings": {"nodes": settings.nodes, "horizon": settings.horizon, "rate": settings.rate,
                     "hpipm": dict(settings.hpipm), "compile": settings.compile, "qp_solver": settings.qp_solver,
                     "qp_fast_path": settings.qp_fast_path,
                     "step": list(routes)},
        "controllers": [asdict(t) for t in out],
        "gp_ref_precompute_ms": precompute_ms,
        "ratios": {"gp-ref/nominal": by["gp-ref"].median_ms / by["nominal"].median_ms,
                   "gp-full/nominal": by["gp-full"].median_ms / by["nominal"].median_ms,
                   "paper gp-ref/nominal": PAPER_MS["gp-ref"] / PAPER_MS["nominal"],
                   "paper gp-full/nominal": PAPER_MS["gp-full"] / PAPER_MS["nominal"]},
        "ratios_by_step_route": by_route,
    }


def run(args: argparse.Namespace) -> int:
    import logging
    import sys

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from offboard.mpc import MPCError
    from offboard.reference.trajectory import TrajectoryError
    if args.speed <= 0 or args.duration <= 0:
        print("error: --speed and --duration must be positive", file=sys.stderr)
        return 2
    try:
        res = bench_mpc(args.speed, args.duration, args.residual, args.noise, args.seed, args.settings,
                        progress=not args.json, sequential=args.sequential, step=args.step)
    except (MPCError, TrajectoryError, ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    from tools.report import machine
    res["machine"] = machine()
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    r = res["reference"]
    print(f"MPC per-step time on {r['name']} ({r['duration_s']:.1f} s, peak {r['peak_speed']:.2f} m/s), "
          f"closed loop in the harness ({res['schedule']}), noise {res['noise']}; residual: {res['residual']}")
    print(f"{'controller':<9} {'route':<5} {'qp':<13} {'step':<9} {'median':>8} {'p95':>8} {'max':>8} {'paper':>8} {'x nominal':>10} "
          f"{'fails':>6} {'rms mm':>7} {'mean mm':>8} {'build s':>8} {'qp fast':>8} {'ipm it':>7}")
    noms = {t["step_route"]: t["median_ms"] for t in res["controllers"] if t["controller"] == "nominal"}
    for t in res["controllers"]:
        ratio = t["median_ms"] / noms[t["step_route"]]
        print(f"{t['controller']:<9} {t['route']:<5} {t['qp_route']:<13} {t['step_route']:<9} {t['median_ms']:>7.3f}ms {t['p95_ms']:>6.3f}ms {t['max_ms']:>6.2f}ms "
              f"{t['paper_ms']:>6.3f}ms {ratio:>6.2f} ({t['paper_ms'] / PAPER_MS['nominal']:.2f}) {t['failures']:>5} "
              f"{t['rms_error_m'] * 1e3:>7.1f} {t['mean_error_m'] * 1e3:>8.1f} {t['build_s']:>8.1f} "
              f"{t['qp_fast_path_share']:>8.1%} {t['ipm_iterations_mean']:>7.2f}")
    print(f"gp-ref precompute for the whole reference ({r['samples']} samples): {res['gp_ref_precompute_ms']:.2f} ms")
    if any(t["route"] == "vm" for t in res["controllers"]):
        print("note: route 'vm' = the QP data ran in CasADi's virtual machine (no working gcc), slower "
              "than the compiled route; install gcc to measure that")
    m = res["machine"]
    print(f"machine: {m['cpus']} cpus, load average {m['load_average_1min']} (timings share the machine: "
          f"re-run when idle; medians are the robust figure)")
    return 0
