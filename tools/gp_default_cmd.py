"""`quadgp gp-default`: regenerate the shipped GP model, models/data/hummingbird_gp.npz.

One command for the whole recipe, so the shipped file can always be rebuilt and checked:
1. `quadgp collect` (the nominal MPC through the SITL + offboard processes, the paper's noise):
   a training set of --samples samples (seeds from --seed) and a held-out set from other seeds
   (the lemniscate at 8 m/s and a random point-to-point flight);
2. `quadgp train` on the training set, scored on the held-out set (the scores go into the
   model's metadata);
3. `quadgp plot gp` (the paper's Fig. 4) next to the data in --workdir.
The data sets stay in --workdir (runs/ is not committed); only the small model is shipped.
"""
from __future__ import annotations

import argparse
from pathlib import Path

DESCRIPTION = __doc__.split("\n\n")[0].split(": ", 1)[1]


def configure(p: argparse.ArgumentParser) -> None:
    from models.gp import default_model_path

    p.add_argument("-o", "--output", default=str(default_model_path()), help="model file to write")
    p.add_argument("--workdir", default="runs/gp-default", help="where the data sets and the figure go")
    p.add_argument("--samples", type=int, default=10_000, help="training samples (the paper: ~10,000)")
    p.add_argument("--noise", choices=("paper", "off"), default="paper", help="SITL measurement noise")
    p.add_argument("--params", default="hummingbird", help="vehicle parameter set")
    p.add_argument("--seed", type=int, default=0, help="first seed of the training flights")
    p.add_argument("--test-seed", type=int, default=1000, help="first seed of the held-out flights")
    p.add_argument("--no-progress", action="store_true", help="no progress bars in the steps (logs and scripts)")


def run(args: argparse.Namespace) -> int:
    from tools.cli import main

    work = Path(args.workdir)
    work.mkdir(parents=True, exist_ok=True)
    train, test = work / "train.npz", work / "heldout.npz"
    common = ["--noise", args.noise, "--params", args.params]
    steps = [
        ["collect", "-o", str(train), "--samples", str(args.samples), "--seed", str(args.seed), *common],
        ["collect", "-o", str(test), "--plan", "lemniscate:8,random", "--samples", "1000000", "--max-flights", "2",
         "--seed", str(args.test_seed), *common],
        ["train", str(train), "-o", args.output, "--eval", str(test), "--seed", "0",
         "--notes", f"shipped default: `quadgp gp-default --samples {args.samples} --noise {args.noise} "
                    f"--seed {args.seed} --test-seed {args.test_seed}`"],
        ["plot", "gp", args.output, str(train), "-o", str(work / "fig4.png")],
    ]
    quiet = ["--no-progress"] if args.no_progress else []
    for argv in steps:
        argv = argv + (quiet if argv[0] in ("collect", "train") else [])
        print("$ quadgp " + " ".join(argv), flush=True)     # the command as run, to repeat it by hand
        rc = main(argv)
        if rc != 0:
            print(f"error: `quadgp {argv[0]}` failed (exit {rc}); the shipped model was not changed"
                  if argv[0] != "plot" else f"error: the figure failed (exit {rc})")
            return rc
    return 0
