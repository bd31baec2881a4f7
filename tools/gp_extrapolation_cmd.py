"""`quadgp gp-extrapolation`: does the GP hold beyond its data? Held-out R^2 past the training speeds.

1. `quadgp collect` training flights up to --v-train m/s (the lemniscate at v_train and 0.6
   v_train, random point-to-point legs up to v_train), the nominal MPC on the chosen truth
   (--fdm native|rotorpy, with that truth's parameter set);
2. `quadgp collect` test flights from other seeds at 1.5 v_train (so the band below is filled);
3. `quadgp train` on the training flights, twice: the drag-shaped prior mean (the shipped
   model's) and, as the baseline, the version-1 constant mean;
4. per body axis the test samples whose velocity lies BEYOND that axis' training range by at
   most --beyond (0.2: v in (hi, hi + 0.2 |hi|] or [lo - 0.2 |lo|, lo)), scored by R^2 =
   1 - Var(label - prediction) / Var(label), with the estimate labels the GP is trained on (what
   a real vehicle has) and with the SITL's truth labels at the true velocity.
The GP is given only (body velocity, label) pairs from the training flights; it is not given the
truth's drag law, its coefficients, nor any sample from the test band.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DESCRIPTION = __doc__.split("\n\n")[0].split(": ", 1)[1]


def configure(p: argparse.ArgumentParser) -> None:
    from sitl.simulator import FDMS

    p.add_argument("--fdm", choices=FDMS, default="native", help="the truth the flights are flown on")
    p.add_argument("--params", default=None, help="vehicle parameter set (default: the --fdm's own)")
    p.add_argument("--v-train", type=float, default=8.0, help="top speed of the training flights, m/s")
    p.add_argument("--beyond", type=float, default=0.2,
                   help="width of the scored band past each axis' training range, relative to the range's edge")
    p.add_argument("--samples", type=int, default=8000, help="training samples")
    p.add_argument("--test-samples", type=int, default=6000, help="test samples (before the band is cut)")
    p.add_argument("--noise", choices=("paper", "off"), default="paper", help="SITL measurement noise")
    p.add_argument("--backend", choices=("processes", "harness"), default="processes",
                   help="collect through the SITL + offboard processes, or the in-process harness")
    p.add_argument("--seed", type=int, default=0, help="first seed of the training flights")
    p.add_argument("--test-seed", type=int, default=2000, help="first seed of the test flights")
    p.add_argument("--workdir", default=None, help="where the data and models go (default runs/gp-extrapolation-FDM)")
    p.add_argument("--reuse", action="store_true", help="reuse data sets already in --workdir (same options!)")
    p.add_argument("--json", action="store_true", help="print the result as JSON only")


def run(args: argparse.Namespace) -> int:
    import contextlib
    import io

    from sitl.simulator import default_params
    from tools.cli import main

    if not (args.v_train > 0 and 0 < args.beyond <= 1):
        print("error: --v-train must be > 0 and --beyond in (0, 1]", file=sys.stderr)
        return 2
    params = args.params or default_params(args.fdm)
    work = Path(args.workdir or f"runs/gp-extrapolation-{args.fdm}")
    work.mkdir(parents=True, exist_ok=True)
    v, vt = args.v_train, 1.5 * args.v_train
    common = ["--fdm", args.fdm, "--params", params, "--noise", args.noise, "--backend", args.backend]
    train, test = work / "train.npz", work / "test.npz"
    steps = []
    if not (args.reuse and train.is_file()):
        steps.append(["collect", "-o", str(train), "--plan", f"lemniscate:{v:g},random,lemniscate:{0.6 * v:g},random",
                      "--random-speed", f"{v:g}", "--samples", str(args.samples), "--seed", str(args.seed), *common])
    if not (args.reuse and test.is_file()):
        steps.append(["collect", "-o", str(test), "--plan", f"lemniscate:{vt:g},random", "--random-speed", f"{vt:g}",
                      "--samples", str(args.test_samples), "--seed", str(args.test_seed), *common])
    models = {m: work / f"model_{m}.npz" for m in ("drag", "constant")}
    for mean, path in models.items():
        steps.append(["train", str(train), "-o", str(path), "--mean", mean, "--seed", "0",
                      "--notes", f"gp-extrapolation --fdm {args.fdm} --v-train {v:g} (training flights only)"])
    for argv in steps:
        if not args.json:
            print("$ quadgp " + " ".join(argv), flush=True)
        out = io.StringIO()
        with contextlib.redirect_stdout(out) if args.json else contextlib.nullcontext():
            rc = main(argv)
        if rc != 0:
            print(f"error: `quadgp {argv[0]}` failed (exit {rc})", file=sys.stderr)
            return rc
    result = evaluate(models, train, test, args.beyond) | {
        "fdm": args.fdm, "params": params, "noise": args.noise, "backend": args.backend,
        "v_train": v, "v_test_flights": vt, "workdir": str(work)}
    print(json.dumps(result, indent=2) if args.json else text(result))
    return 0


def band_mask(v, lo: float, hi: float, beyond: float):
    """Samples past [lo, hi] by at most `beyond` of the edge's magnitude, on either side."""
    return ((v > hi) & (v <= hi + beyond * abs(hi))) | ((v < lo) & (v >= lo - beyond * abs(lo)))


def evaluate(model_paths: dict, train_path, test_path, beyond: float) -> dict:
    import numpy as np

    from models.dataset import load_dataset
    from models.gp import AXES, explained_variance, load_model

    test = load_dataset(test_path)
    models = {k: load_model(p) for k, p in model_paths.items()}
    ref = models["drag"]
    out = {"beyond": beyond, "train_samples": ref.info.n_samples, "axes": {}}
    for i, ax in enumerate(AXES):
        lo, hi = ref.info.summary[i]["v_range"]   # the training range of this axis (estimate velocities)
        row = {"train_range": [round(lo, 3), round(hi, 3)]}
        for which, src in (("estimate", test.est), ("truth", test.truth)):
            if src is None:
                continue
            sel = band_mask(src.v_body[:, i], lo, hi, beyond)
            row[f"n_{which}"] = int(sel.sum())
            if sel.sum() < 10:
                continue
            y = src.label[sel, i]
            for name, m in models.items():
                pred = m.predict_batch(src.v_body[sel], test.u[sel].sum(axis=1))[:, i]
                key = f"{which}" if name == "drag" else f"{which}_{name}_mean"
                row[f"r2_{key}"] = round(float(explained_variance(pred[:, None], y[:, None])[0]), 4)
                row[f"rmse_{key}"] = round(float(np.sqrt(np.mean((pred - y) ** 2))), 4)
            row[f"label_std_{which}"] = round(float(np.std(y)), 4)
        out["axes"][ax] = row
    r2 = [out["axes"][a].get("r2_estimate", float("nan")) for a in ("x", "y")]
    out["meets_r2_0.5_xy"] = bool(all(r >= 0.5 for r in r2))
    return out


def text(r: dict) -> str:
    lines = [f"GP beyond its data: {r['fdm']} truth ({r['params']}, noise {r['noise']}, {r['backend']}), "
             f"trained on flights up to {r['v_train']:g} m/s ({r['train_samples']} samples), scored on test "
             f"flights ({r['v_test_flights']:g} m/s) in the band {100 * r['beyond']:.0f} % beyond each axis' range",
             "  axis  train range (m/s)   n    R2 est  R2 truth  | constant mean: R2 est  R2 truth"]
    for ax, a in r["axes"].items():
        f = lambda k: f"{a[k]:7.3f}" if k in a else "    n/a"   # noqa: E731
        lines.append(f"  {ax:4s}  [{a['train_range'][0]:+6.2f}, {a['train_range'][1]:+6.2f}]  "
                     f"{a.get('n_estimate', 0):5d}  {f('r2_estimate')}  {f('r2_truth')}   |  "
                     f"{f('r2_estimate_constant_mean')}  {f('r2_truth_constant_mean')}")
    lines.append(f"  R2 >= 0.5 on x and y (estimate labels): {'yes' if r['meets_r2_0.5_xy'] else 'NO'}")
    return "\n".join(lines)
