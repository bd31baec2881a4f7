"""`quadgp train DATASET... -o MODEL`: the three axis GPs (dense -> sparse) from collected data."""
from __future__ import annotations

import argparse
import sys

DESCRIPTION = (
    "Train the GP residual model (paper Sec. IV-B): per body axis a dense exact GP with an RBF "
    "kernel and a drag-shaped prior mean c0 + c1 v + c2 v|v| (c1, c2 <= 0: drag opposes the velocity) on the medians of --n-dense velocity bins (hyperparameters by maximum marginal "
    "likelihood, torch float64), then a sparse GP with --n-inducing inducing points at the means "
    "of as many bins, its targets predicted by the dense GP. Writes a plain-npz model file."
)


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("datasets", nargs="+", metavar="DATASET", help="dataset file(s) from `quadgp collect`")
    p.add_argument("-o", "--output", required=True, metavar="MODEL", help="model file to write (.npz)")
    p.add_argument("--n-dense", type=int, default=400, help="velocity bins (medians) for the dense GP")
    p.add_argument("--n-inducing", type=int, default=20, help="inducing points of the sparse GP")
    p.add_argument("--restarts", type=int, default=4, help="marginal-likelihood starts per axis")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mean", choices=("drag", "constant"), default="drag",
                   help="the GP's prior mean: drag = c0 + c1 v + c2 v|v| (fitted with the "
                        "hyperparameters; extrapolates like drag), constant = c0 (the version-1 "
                        "model, for ablations: it flattens outside the data)")
    p.add_argument("--unsigned-drag", action="store_true",
                   help="fit the drag terms c1, c2 of the mean without their sign constraint (c1, c2 <= 0); "
                        "for ablations: the first version-2 models were fitted so")
    p.add_argument("--output-scaling", choices=("rotor_speed", "none"), default="rotor_speed",
                   help="rotor_speed: the GP learns g(v) on label / s(T), s = sqrt(T / m g) with T the "
                        "sample's commanded collective thrust, and the residual is s(T) g(v) (rotor drag "
                        "scales with rotor speed); none: the paper's residual g(v)")
    p.add_argument("--labels", choices=("estimate", "truth"), default="estimate",
                   help="train on labels from the offboard estimate (as on a real drone) or, for "
                        "analysis only, from the SITL's ground truth")
    p.add_argument("--holdout", type=int, nargs="*", default=[], metavar="FLIGHT",
                   help="flight indices to leave out of training and score on")
    p.add_argument("--eval", nargs="*", default=[], metavar="DATASET",
                   help="held-out dataset file(s) to score the model on (explained label variance)")
    p.add_argument("--notes", default="", help="free text stored in the model's metadata")
    p.add_argument("--no-progress", action="store_true", help="no progress bar (logs and scripts)")


def run(args: argparse.Namespace) -> int:
    import numpy as np
    import torch

    from models.dataset import DatasetError, concatenate, file_sha256, load_dataset
    from models.gp import FitSettings, TrainInfo, describe, save_model, train_gp_residual
    from models.params import load_params

    torch.set_num_threads(1)  # shared machine; the problem is tiny anyway
    try:
        parts = [load_dataset(p) for p in args.datasets]
    except DatasetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    ds = concatenate(parts)
    held = np.isin(ds.flight, args.holdout) if args.holdout else np.zeros(len(ds), bool)
    train = ds.select(~held)
    src = _source(train, args.labels)
    meta = ds.metadata
    info = TrainInfo(
        params=str(meta.get("params", "unknown")),
        noise=str(meta.get("noise", "unknown")),
        dataset_sha256=",".join(file_sha256(p) for p in args.datasets),
        dataset_path=",".join(str(p) for p in args.datasets),
        notes=(args.notes + f" labels={args.labels} holdout={args.holdout} mean={args.mean}"
               + f" output-scaling={args.output_scaling}"
               + (" unsigned-drag" if args.unsigned_drag else "")).strip(),
    )
    settings = FitSettings(n_dense=args.n_dense, n_inducing=args.n_inducing, restarts=args.restarts, seed=args.seed,
                           mean=args.mean, signed_drag=not args.unsigned_drag, output_scaling=args.output_scaling)
    scale = None
    if args.output_scaling == "rotor_speed":   # s(T) needs the vehicle's hover and maximum thrust
        try:
            vp = load_params(info.params)
        except (OSError, ValueError, KeyError) as exc:
            print(f"error: --output-scaling rotor_speed needs the data's parameter set {info.params!r} "
                  f"({exc}); or train with --output-scaling none", file=sys.stderr)
            return 2
        scale = (vp.mass * vp.gravity, vp.max_collective_thrust)
    print(f"training on {len(train)} samples ({args.labels} labels) from {len(args.datasets)} file(s)")
    model = train_gp_residual(src.v_body, src.label, settings, info, progress=not args.no_progress,
                              thrust=train.u.sum(axis=1), thrust_scale=scale)
    print(describe(model))
    print(_table(model.info.summary))
    scored = []
    if held.any():
        scored.append(("held-out flights " + ",".join(map(str, args.holdout)), ds.select(held)))
    for path in args.eval:
        try:
            scored.append((path, load_dataset(path)))
        except DatasetError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    for name, d in scored:
        print(f"explained label variance on {name} ({len(d)} samples):")
        print(score_text(model, d))
        model.info.evaluation[name] = {k: [round(float(r), 4) for r in v] for k, v in score(model, d).items()}
    save_model(model, args.output)  # after scoring: the held-out numbers go into the metadata
    print(f"wrote {args.output}")
    return 0


def _source(ds, which: str):
    if which == "truth":
        if ds.truth is None:
            raise SystemExit("error: the dataset has no ground truth (collected on a real vehicle?)")
        return ds.truth
    return ds.est


def score(model, ds) -> dict[str, "np.ndarray"]:
    """R^2 of the sparse GP per axis against the estimate labels and (if known) the truth labels."""
    from models.gp import explained_variance

    T = ds.u.sum(axis=1)   # the commanded collective thrust of each sample (a scaled model's s(T))
    out = {"estimate": explained_variance(model.predict_batch(ds.est.v_body, T), ds.est.label)}
    if ds.truth is not None:
        out["truth"] = explained_variance(model.predict_batch(ds.truth.v_body, T), ds.truth.label)
    return out


def score_text(model, ds) -> str:
    lines = []
    for which, r2 in score(model, ds).items():
        lines.append(f"  {which:8s} labels: R2 x={r2[0]:.3f}  y={r2[1]:.3f}  z={r2[2]:.3f}")
    return "\n".join(lines)


def _table(summary: list[dict]) -> str:
    head = "  axis  n_dense  n_ind  R2(dense)  R2(sparse)  max|sparse-dense|  v range (m/s)"
    rows = [head]
    for s in summary:
        rows.append(f"  {s['axis']:4s}  {s['n_dense']:7d}  {s['n_inducing']:5d}  {s['r2_dense_train']:9.3f}  "
                    f"{s['r2_sparse_train']:10.3f}  {s['max_sparse_dense_gap']:17.4f}  "
                    f"[{s['v_range'][0]:+.2f}, {s['v_range'][1]:+.2f}]")
    return "\n".join(rows)
