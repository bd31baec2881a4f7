"""`quadgp plot gp MODEL DATASET -o FILE.png`: the paper's Fig. 4 for one model and its data."""
from __future__ import annotations

import argparse
import sys


def configure(p: argparse.ArgumentParser) -> None:
    p.add_argument("model", metavar="MODEL", help="GP model file (`quadgp train`)")
    p.add_argument("dataset", metavar="DATASET", nargs="*",
                   help="dataset file(s) to show as data (none: the model's own dense-GP training points, "
                        "the bin medians, which every model file carries)")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="figure file (.png, .pdf, .svg)")
    p.add_argument("--labels", choices=("estimate", "truth"), default="estimate",
                   help="which labels to scatter: from the offboard estimate or the SITL's truth")
    p.add_argument("--max-points", type=int, default=20000, help="subsample the scatter to this many")
    p.add_argument("--title", default=None)


def run(args: argparse.Namespace) -> int:
    import matplotlib.pyplot as plt
    import numpy as np

    from models.dataset import DatasetError, concatenate, load_dataset
    from models.gp import AXES, GPModelError, load_model

    try:
        model = load_model(args.model)
        ds = concatenate([load_dataset(p) for p in args.dataset]) if args.dataset else None
    except (GPModelError, DatasetError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if ds is not None:
        src = ds.truth if args.labels == "truth" else ds.est
        if src is None:
            print("error: the dataset has no ground truth; use --labels estimate", file=sys.stderr)
            return 2
        rng = np.random.default_rng(0)  # the scatter subsample only
        idx = np.arange(len(ds))
        if len(idx) > args.max_points:
            idx = np.sort(rng.choice(idx, args.max_points, replace=False))
    fig, axs = plt.subplots(1, 3, figsize=(15, 4.2))
    for i, ax in enumerate(axs):
        if ds is not None:
            # a scaled model's g(v) is the residual at hover rotor speed: its labels / s(T)
            v = src.v_body[idx, i]
            a = src.label[idx, i] / np.broadcast_to(model.scale(ds.u[idx].sum(axis=1)), v.shape)
            what = f"data ({args.labels}, n={len(ds)})" + (" / s(T)" if model.scaled else "")
        else:
            n = int(model.dense_count[i])
            v, a = model.dense_x[i, :n], model.dense_y[i, :n]
            what = "bin medians (the model's dense-GP points)"
        span = max(float(np.ptp(v)), 1e-3)
        g = np.linspace(v.min() - 0.1 * span, v.max() + 0.1 * span, 400)
        G = np.zeros((len(g), 3))
        G[:, i] = g
        mean = model.predict_batch(G)[:, i]
        sd = np.sqrt(model.variance_batch(G)[:, i])
        ax.scatter(v, a, s=2 if ds is not None else 5, alpha=0.25 if ds is not None else 0.6, color="0.55",
                   rasterized=True, label=what)
        ax.plot(g, model.dense_mean(i, g), color="tab:blue", lw=1.2, ls="--",
                label=f"dense GP ({model.dense_count[i]} pts)")
        ax.plot(g, mean, color="tab:orange", lw=1.8, label=f"sparse GP ({model.count[i]} inducing)")
        ax.fill_between(g, mean - 2 * sd, mean + 2 * sd, color="tab:orange", alpha=0.25, label="sparse GP $\\pm 2\\sigma$")
        Z = model.Z[i, : model.count[i]]
        ax.plot(Z, model.predict_batch(_axis_points(Z, i))[:, i], "o", ms=4, mfc="none", color="k",
                label="inducing points")
        lo, hi = np.percentile(a, [0.5, 99.5])
        pad = 0.2 * (hi - lo + 1e-9)
        ax.set_ylim(min(lo, mean.min()) - pad, max(hi, mean.max()) + pad)
        ax.set_xlabel(f"body velocity $v_{AXES[i]}$ [m/s]")
        ax.set_ylabel(f"acceleration error $a_{{e,{AXES[i]}}}$" + (" / s(T)" if model.scaled else "")
                      + " [m/s$^2$]")
        ax.grid(alpha=0.3)
    axs[0].legend(fontsize=7, loc="best")
    meta = model.info
    fig.suptitle(args.title or f"GP residual model: params={meta.params}, noise={meta.noise}, "
                               f"{meta.n_samples} training samples")
    fig.tight_layout()
    fig.savefig(args.output, dpi=130)
    print(f"wrote {args.output}")
    return 0


def _axis_points(values, axis: int):
    import numpy as np

    P = np.zeros((len(values), 3))
    P[:, axis] = values
    return P
