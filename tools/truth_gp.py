"""A GP collected and trained on the flights' own truth, in the run (`quadgp table --gp-train`,
the rotorpy section of `quadgp results`).

gp-full and gp-ref need a model of the vehicle they fly: the shipped model was trained on
quadgp's own truth with the `hummingbird` set, and the offboard process refuses it for another
parameter set (offboard.settings.load_residual). Rather than a second recipe, this runs the
same commands a user would: `quadgp collect` (the nominal MPC on that truth, that parameter set,
that noise, the table's backend) and `quadgp train`. The GP is given only (body velocity, label)
pairs from those nominal flights: not the truth's aerodynamics, its coefficients, nor any flight
of the table.
"""
from __future__ import annotations

import contextlib
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

GP_CONTROLLERS = ("gp-full", "gp-ref")
TRAINING_BACKENDS = ("processes", "harness")     # the backends `quadgp collect` flies


class TruthGPError(RuntimeError):
    """The GP could not be collected or trained; the message names the failed command."""


@dataclass(frozen=True)
class TruthGP:
    model: Path          # the model file the GP flights use
    dataset: Path        # its training data (Fig. 4 of that truth)
    commands: tuple[str, ...]  # what was run, as `quadgp ...` lines (empty when reused)

    def how(self) -> str:
        if not self.commands:
            return f"reused from `{self.model.parent}` (`--reuse-gp`): model `{self.model.name}`, data `{self.dataset.name}`"
        return "collected and trained in this run: " + "; ".join(f"`{c}`" for c in self.commands)


def model_params(path: str | Path | None) -> str:
    """The parameter set a GP model file was trained for (None: the shipped model)."""
    from models import gp  # noqa: PLC0415
    return gp.load_model(Path(path) if path else gp.default_model_path()).info.params


def params_name(params: str) -> str:
    """The name a parameter set carries (what a model's metadata and the offboard check compare)."""
    from models.params import load_params  # noqa: PLC0415
    return load_params(params).name


def needs_own_gp(controllers: Sequence[str], model: str | None, params: str) -> bool:
    """True when GP controllers are to fly, no model is given and the shipped one is another vehicle's."""
    if model is not None or not set(controllers) & set(GP_CONTROLLERS):
        return False
    from models.gp import GPModelError, default_model_path  # noqa: PLC0415
    if not default_model_path().is_file():
        return True          # nothing shipped: the GP flights need a model of this vehicle anyway
    try:
        return model_params(None) != params_name(params)
    except GPModelError as exc:
        raise TruthGPError(f"the shipped GP model cannot be read ({exc}): pass --model FILE") from exc


def collect_argv(out: Path, fdm: str, params: str, noise: str, backend: str, samples: int, plan: str | None,
                 seed: int) -> list[str]:
    argv = ["collect", "-o", str(out), "--samples", str(samples), "--seed", str(seed), "--noise", noise,
            "--params", params, "--fdm", fdm, "--backend", backend]
    return argv + (["--plan", plan] if plan else [])


def train_on_truth(workdir: Path, fdm: str, params: str, noise: str, backend: str, samples: int,
                   plan: str | None = None, seed: int = 0, reuse: bool = False,
                   progress: bool = True) -> TruthGP:
    """Collect a data set on the truth ``fdm`` with the parameter set ``params`` and train a GP on
    it, into ``workdir`` (train.npz, model.npz); ``reuse`` keeps files already there. The
    commands' output goes to stderr."""
    from tools.cli import main  # noqa: PLC0415

    if backend not in TRAINING_BACKENDS:
        raise TruthGPError(f"a GP is collected through the {' or '.join(TRAINING_BACKENDS)} backend, not {backend!r}")
    workdir.mkdir(parents=True, exist_ok=True)
    data, model = workdir / "train.npz", workdir / "model.npz"
    if reuse and data.is_file() and model.is_file():
        return TruthGP(model, data, ())
    steps = [collect_argv(data, fdm, params, noise, backend, samples, plan, seed),
             ["train", str(data), "-o", str(model), "--seed", "0",
              "--notes", f"trained in the run on the {fdm} truth ({params}, noise {noise}, backend {backend})"]]
    done = []
    for argv in steps:
        argv = argv if progress else [*argv, "--no-progress"]
        line = "quadgp " + " ".join(argv)
        print("$ " + line, file=sys.stderr, flush=True)
        with contextlib.redirect_stdout(sys.stderr):    # stdout is the caller's report (--json)
            rc = main(argv)
        if rc != 0:
            raise TruthGPError(f"`{line}` failed (exit {rc}): see its output above")
        done.append(line.split(" --notes ")[0])
    return TruthGP(model, data, tuple(done))
