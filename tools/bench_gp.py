"""`quadgp bench gp [--model MODEL]`: speed and agreement of the three GP evaluators of one model.

Budgets (issue 6): single point (node 0, all three axes) <= 20 us, batched 10,000 points
<= 50 ms, the three evaluators agree to 1e-9. Times are measured here, never asserted in tests.
"""
from __future__ import annotations

import sys
import time

BUDGET_SINGLE_US, BUDGET_BATCH_MS, BUDGET_AGREE = 20.0, 50.0, 1e-9
N_BATCH = 10_000


def load(model: str | None):
    """The model to bench: a file, the shipped default (None), or 'synthetic' (trained here)."""
    from models.gp import FitSettings, default_model_path, load_model, train_gp_residual

    if model == "synthetic":
        import numpy as np
        import torch

        torch.set_num_threads(1)
        rng = np.random.default_rng(0)
        v = rng.uniform(-10, 10, (4000, 3))
        a = -0.3 * v + 0.02 * v * np.abs(v) + 0.2 * rng.standard_normal(v.shape)
        return train_gp_residual(v, a, FitSettings(restarts=2, output_scaling="none")), "synthetic"
    path = default_model_path() if model is None else model
    return load_model(path), str(path)


def measure(model, n: int, repeat: int, seed: int = 0) -> dict:
    import casadi as ca
    import numpy as np

    rng = np.random.default_rng(seed)
    lo = np.array([model.Z[i, : model.count[i]].min() for i in range(3)])
    hi = np.array([model.Z[i, : model.count[i]].max() for i in range(3)])
    span = hi - lo
    V = lo - 0.2 * span + rng.random((n, 3)) * 1.4 * span  # the data range and some way beyond
    # collective thrusts from below zero to beyond the maximum (a scaled model's s(T) and its clip)
    top = float(model.thrust_scale[1]) if getattr(model, "scaled", False) else 20.0
    T = (rng.random(n) * 1.3 - 0.1) * top
    v0, t0_ = V[0].copy(), float(T[0])
    calls = 20_000
    single = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(calls):
            model.predict(v0, t0_)
        single.append((time.perf_counter() - t0) / calls)
    batch = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        model.predict_batch(V, T)
        batch.append(time.perf_counter() - t0)
    sym, tsym = ca.SX.sym("v", 3), ca.SX.sym("T")
    f = ca.Function("gp", [sym, tsym], [model.casadi(sym, tsym)])
    t0 = time.perf_counter()
    for _ in range(2000):
        f(v0, t0_)
    cas_call = (time.perf_counter() - t0) / 2000
    ref = model.predict_batch(V, T)
    one = np.array([model.predict(v, t) for v, t in zip(V, T)])
    cas = np.array(f.map(n)(V.T, T[None, :])).T
    return {
        "single_us": 1e6 * min(single),
        "batch_ms": 1e3 * min(batch),
        "casadi_call_us": 1e6 * cas_call,
        "agree_single_batch": float(np.abs(one - ref).max()),
        "agree_casadi_batch": float(np.abs(cas - ref).max()),
        "n": n,
    }


def run_gp_bench(model_name: str | None, repeats: int = 3, points: int = N_BATCH, as_json: bool = False) -> int:
    """Print the measurements; exit code 1 if the evaluators disagree (times are only reported)."""
    from models.gp import GPModelError

    try:
        model, name = load(model_name)
    except GPModelError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    r = measure(model, points, max(repeats, 1))
    agree = max(r["agree_single_batch"], r["agree_casadi_batch"])
    if as_json:
        import json

        print(json.dumps({"target": "gp", "model": name, **r, "budgets": {
            "single_us": BUDGET_SINGLE_US, "batch_ms": BUDGET_BATCH_MS, "agree": BUDGET_AGREE}}, indent=2))
        return 0 if agree <= BUDGET_AGREE else 1
    ok = lambda good: "ok" if good else "OVER BUDGET"
    print(f"GP evaluators of {name} (inducing points per axis: {model.count.tolist()})")
    print(f"  numpy single point, 3 axes : {r['single_us']:8.2f} us   (budget {BUDGET_SINGLE_US:g} us)  "
          f"{ok(r['single_us'] <= BUDGET_SINGLE_US)}")
    print(f"  numpy batched, {r['n']} pts  : {r['batch_ms']:8.2f} ms   (budget {BUDGET_BATCH_MS:g} ms)  "
          f"{ok(r['batch_ms'] <= BUDGET_BATCH_MS)}")
    print(f"  CasADi Function call       : {r['casadi_call_us']:8.2f} us   (for reference; in the MPC it is "
          f"part of the solver's expression graph)")
    print(f"  max |single - batch|       : {r['agree_single_batch']:.2e}")
    print(f"  max |casadi - batch|       : {r['agree_casadi_batch']:.2e}   (budget {BUDGET_AGREE:g})  "
          f"{'ok' if agree <= BUDGET_AGREE else 'DISAGREE'}")
    return 0 if agree <= BUDGET_AGREE else 1
