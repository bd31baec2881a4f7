"""`quadgp sweep`: the paper's Fig. 5, tracking error against the peak speed reached.

Flies the lemniscate at several peak speeds per controller (with the paper's noise by default),
in parallel on a local process pool or on a Ray cluster (`--executor ray`), and plots the
errors against the peak speed the vehicle actually reached.
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from tools import experiments as ex
from tools.report import json_default
from tools.table_cmd import add_flight_options, build_specs, execute, parse_list, settings_note, settle_model, truth_note

DESCRIPTION = ("Reproduce Fig. 5 of Choo & Kayacan: fly the lemniscate at several peak speeds with "
               "each controller over several seeds, in parallel (local process pool or Ray), print "
               "the errors and plot them against the peak speed reached.")

COLORS = {"nominal": "tab:gray", "gp-full": "black", "gp-ref": "tab:orange"}


@dataclass
class SweepReport:
    speeds: list[float]
    noise: str
    backend: str
    results: list[ex.FlightResult]
    groups: dict[tuple[str, float, str], ex.Group] = field(init=False)

    def __post_init__(self) -> None:
        self.groups = ex.aggregate(self.results)

    @property
    def controllers(self) -> list[str]:
        return [c for c in ex.CONTROLLERS if any(r.spec.controller == c for r in self.results)]

    def series(self, controller: str, metric: str) -> tuple[np.ndarray, ...]:
        """(peak speed mean, peak speed sd, metric mean, metric sd) per reference speed."""
        gs = [self.groups[(controller, float(v), self.noise)] for v in self.speeds
              if (controller, float(v), self.noise) in self.groups]
        gs = [g for g in gs if g.stats[metric].n > 0]
        return tuple(np.array([getattr(g.stats[m], a) for g in gs])
                     for m, a in (("peak_speed", "mean"), ("peak_speed", "std"), (metric, "mean"), (metric, "std")))

    def markdown(self) -> str:
        n = len({r.spec.seed for r in self.results})
        where = f"backend `{self.backend}`{truth_note(self.results)}{settings_note(self.results)}"
        lines = [f"Tracking error against speed (noise {self.noise}, {n} seed(s), mean ± sd; {where}).",
                 "", "| reference peak [m/s] | controller | peak reached [m/s] | RMS [mm] | mean Eucl. [mm] | failed |",
                 "|---|---|---|---|---|---|"]
        for v in self.speeds:
            for c in self.controllers:
                g = self.groups.get((c, float(v), self.noise))
                if g is not None:
                    lines.append(f"| {v:g} | {c} | {g.stats['peak_speed'].fmt(digits=2)} | {g.stats['rms_error'].fmt(1e3)} "
                                 f"| {g.stats['mean_error'].fmt(1e3)} | {g.n_failed} |")
        if self.backend == "synthetic":
            lines.insert(0, "**SYNTHETIC BACKEND: these numbers are random, not flight results.**\n")
        return "\n".join(lines)

    def plot(self, path: Path) -> Path:
        import matplotlib  # noqa: PLC0415
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # noqa: PLC0415
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharex=True)
        for ax, metric, title in ((axes[0], "rms_error", "RMS position error (true RMS)"),
                                  (axes[1], "mean_error", "mean Euclidean error (data_driven_mpc \"RMSE\")")):
            for c in self.controllers:
                vx, vsd, y, ysd = self.series(c, metric)
                ax.errorbar(vx, y * 1e3, xerr=vsd, yerr=ysd * 1e3, marker="o", capsize=3,
                            color=COLORS.get(c), label=f"{c} ({ex.PAPER_NAMES[c]})")
            ax.set_xlabel("peak speed reached [m/s]")
            ax.set_ylabel("error [mm]")
            ax.set_title(title, fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        n = len({r.spec.seed for r in self.results})
        tag = " — SYNTHETIC, NOT FLIGHTS" if self.backend == "synthetic" else ""
        fig.suptitle(f"Tracking error vs speed, lemniscate, noise {self.noise}, {n} seed(s){tag}", fontsize=11)
        fig.tight_layout()
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=120)
        plt.close(fig)
        return path

    def to_dict(self) -> dict[str, Any]:
        return {"speeds": self.speeds, "noise": self.noise, "backend": self.backend,
                "groups": [g.to_dict() for _, g in sorted(self.groups.items())],
                "flights": [r.to_dict() for r in self.results]}


def run_sweep(args: argparse.Namespace) -> SweepReport:
    speeds = [float(s) for s in parse_list(args.speeds)]
    if not speeds or min(speeds) <= 0:
        raise ex.ExperimentError(f"--speeds needs positive speeds in m/s, got {args.speeds!r}")
    if args.noise not in ex.NOISE_LEVELS:
        raise ex.ExperimentError(f"--noise must be one of {ex.NOISE_LEVELS}")
    gp_how = settle_model(args)   # refuse another vehicle's model, or train one on this truth (--gp-train)
    if gp_how.startswith("collected"):
        print(f"quadgp sweep: GP of gp-full and gp-ref {gp_how}", file=sys.stderr)
    specs = build_specs(args, speeds, [args.noise])
    return SweepReport(speeds=speeds, noise=args.noise, backend=args.backend,
                       results=execute(args, specs, "sweep"))


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--speeds", default="2,4,6,8,10,12",
                        help="comma-separated peak reference speeds, m/s")
    parser.add_argument("--noise", default="paper", choices=list(ex.NOISE_LEVELS), help="noise level")
    parser.add_argument("--plot", default="sweep.png", help="PNG to write ('' for none)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of Markdown")
    add_flight_options(parser, workers_default=2)
    parser.set_defaults(seeds=1)


def run(args: argparse.Namespace) -> int:
    try:
        report = run_sweep(args)
    except ex.ExperimentError as exc:
        print(f"quadgp sweep: {exc}", file=sys.stderr)
        return 2
    if args.plot:
        report.plot(Path(args.plot))
    if args.json:
        print(json.dumps(report.to_dict(), indent=1, default=json_default))
    else:
        print(report.markdown())
        if args.plot:
            print(f"\nplot: {args.plot}")
    return 0 if all(r.ok for r in report.results) else 1
