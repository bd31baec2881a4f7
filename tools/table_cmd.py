"""`quadgp table`: the paper's Table I, measured, with the paper's values beside ours.

The lemniscate ramped to 11.24 m/s; controllers nominal, gp-full and gp-ref with the same GP
model; noise off and the paper's noise; several seeds. Prints Markdown (or JSON with --json).
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from sitl.simulator import default_params
from tools import experiments as ex
from tools.processes import add_truth_options
from tools.report import json_default

DESCRIPTION = ("Reproduce Table I of Choo & Kayacan: fly the lemniscate to --max-speed with the "
               "nominal, gp-full and gp-ref MPC, noise off and on, over several seeds, and print "
               "RMS and mean Euclidean tracking errors, reductions against nominal and optimisation "
               "times, ours beside the paper's.")

NOISE_TITLES = {"off": "0 (noise-free)", "paper": "0.007 (paper's noise)"}

# The training flights of a GP trained in the run on rotorpy's truth. Collect's default plan opens
# with the lemniscate at 12 m/s, which the nominal MPC does not fly there: on rotorpy's drag the
# filter restarts and the flight ends early (exit 5, "did not track"). This plan keeps the
# speeds the nominal MPC completes on that truth; the drag-shaped prior mean carries the GP
# beyond them (`quadgp gp-extrapolation --fdm rotorpy`).
ROTORPY_PLAN = "lemniscate:9,random,lemniscate:7,random,lemniscate:5,random"

# The claims checked under the table, per truth: (gp-ref's least RMS reduction against nominal in
# %, gp-ref's largest RMS gap to gp-full in mm, paper's noise). Native: issue #14's reduction (it
# raised the Table I issue's 50 %) with the Table I issue's gap; rotorpy: issue #14's.
CLAIMS = {"native": (65.0, 20.0), "rotorpy": (65.0, 10.0)}


def add_flight_options(parser: argparse.ArgumentParser, workers_default: int) -> None:
    """Options shared by `table` and `sweep` (and `results`)."""
    g = parser.add_argument_group("flights")
    g.add_argument("--backend", choices=list(ex.BACKENDS), default="processes",
                   help="processes: real SITL + offboard processes; harness: the same code in one "
                        "process (faster); synthetic: NO physics, for checking executors only")
    g.add_argument("--model", default=None,
                   help="GP model file used by gp-full and gp-ref (default: the bundled model)")
    g.add_argument("--model-noisy", default=None,
                   help="GP model for the noisy flights (default: --model)")
    add_truth_options(g, "the truth's")
    g.add_argument("--seeds", type=int, default=3, help="number of seeds (0..N-1)")
    g.add_argument("--seed-base", type=int, default=0, help="first seed")
    g.add_argument("--controllers", default=",".join(ex.CONTROLLERS),
                   help="comma-separated controllers")
    g.add_argument("--settings", type=Path, default=None, metavar="FILE",
                   help="offboard controller settings TOML for every flight, e.g. a copy of "
                        "offboard/settings/default.toml with another rate_lead (default: that file)")
    add_gp_options(parser)
    e = parser.add_argument_group("execution")
    e.add_argument("--executor", choices=list(ex.EXECUTORS), default="local",
                   help="local: a process pool on this machine; ray: a Ray cluster")
    e.add_argument("--workers", type=int, default=workers_default,
                   help="parallel flights (local pool size; CPUs of a local Ray instance)")
    e.add_argument("--ray-address", default=None,
                   help="address of a running Ray cluster (e.g. auto or ray://host:10001); "
                        "default: start a local instance")
    e.add_argument("--no-progress", action="store_true", help="no progress bar")
    e.add_argument("--save", type=Path, default=None,
                   help="also write every flight's result (with solve times) to this JSON file")


def add_gp_options(parser: argparse.ArgumentParser) -> None:
    """Where the GP of gp-full and gp-ref comes from when no --model is given (`table`, `sweep`)."""
    g = parser.add_argument_group("the GP of the flights (tools.truth_gp)")
    g.add_argument("--gp-train", choices=("auto", "always", "never"), default="auto",
                   help="auto: with no --model, collect and train a GP on the flights' truth in this run "
                        "when the shipped model is another parameter set's (e.g. --fdm rotorpy), else fly "
                        "the shipped one; always: train in this run; never: never (gp flights of another "
                        "vehicle are then refused)")
    g.add_argument("--gp-workdir", type=Path, default=None,
                   help="where the trained GP and its data go (default runs/table-gp-FDM-PARAMS)")
    g.add_argument("--gp-samples", type=int, default=10_000, help="training samples of the GP trained in the run")
    g.add_argument("--gp-plan", default=None,
                   help="`quadgp collect --plan` of the GP's data (default: collect's own plan, or "
                        "ROTORPY_PLAN on --fdm rotorpy)")
    g.add_argument("--reuse-gp", action="store_true", help="reuse the model and data already in --gp-workdir")


def parse_list(text: str, allowed: Sequence[str] | None = None) -> list[str]:
    items = [s.strip() for s in text.split(",") if s.strip()]
    if allowed is not None:
        bad = [s for s in items if s not in allowed]
        if bad:
            raise ex.ExperimentError(f"unknown {bad}; choose from {list(allowed)}")
    return items


def model_for(args: argparse.Namespace, noise: str) -> str | None:
    return (args.model_noisy or args.model) if noise == "paper" else args.model


def build_specs(args: argparse.Namespace, speeds: Sequence[float], noises: Sequence[str]) -> list[ex.FlightSpec]:
    controllers = parse_list(args.controllers, ex.CONTROLLERS)
    seeds = range(args.seed_base, args.seed_base + args.seeds)
    options = settings_options(getattr(args, "settings", None))
    specs: list[ex.FlightSpec] = []
    for i, noise in enumerate(noises):
        specs += ex.specs_grid(controllers, speeds, [noise], seeds, group_offset=i * len(speeds) * len(seeds),
                               model=model_for(args, noise),
                               params=args.params or default_params(args.fdm), fdm=args.fdm,
                               wind=getattr(args, "wind", None), gusts=getattr(args, "gusts", 0.0),
                               backend=args.backend, options=options)
    return specs


def settle_model(args: argparse.Namespace) -> str:
    """Settle the GP model of the flights before any flight; returns how it was made, for the report.

    A --model (or --model-noisy) trained for another parameter set than the flights' is refused
    here, with what to do, instead of failing every GP flight in the offboard process. With no
    --model, --gp-train decides between the shipped model and one trained on this truth in the run
    (args.model is then set to it)."""
    from offboard.settings import ANALYTIC_MODEL  # noqa: PLC0415
    from tools import truth_gp  # noqa: PLC0415
    params = args.params or default_params(args.fdm)
    controllers = parse_list(args.controllers, ex.CONTROLLERS)
    if args.backend == "synthetic" or not set(controllers) & set(truth_gp.GP_CONTROLLERS):
        return "no GP flights" if args.backend != "synthetic" else "none (synthetic backend)"
    try:
        name = truth_gp.params_name(params)
        for flag, model in (("--model", args.model), ("--model-noisy", args.model_noisy)):
            # "analytic" is the parameter set's own drag law, a stand-in of every vehicle: no file
            if model and model != ANALYTIC_MODEL and truth_gp.model_params(model) != name:
                raise ex.ExperimentError(
                    f"{flag} {model} was trained for the {truth_gp.model_params(model)!r} parameter set and these "
                    f"flights fly {name!r} (--fdm {args.fdm}): give a model of this vehicle, or leave --model out "
                    "to collect and train one in the run (--gp-train auto)")
        mode = getattr(args, "gp_train", "never")
        own = mode == "always" and not args.model or mode == "auto" and truth_gp.needs_own_gp(controllers, args.model, params)
        if not own:
            if not args.model and truth_gp.needs_own_gp(controllers, None, params):
                raise ex.ExperimentError(f"the shipped GP model is not for {name!r}: pass --model FILE of this "
                                         "vehicle, or --gp-train auto to train one on this truth in the run")
            return f"given: `--model {args.model}`" if args.model else "the shipped model (`quadgp gp-default`)"
        work = args.gp_workdir or Path("runs") / f"table-gp-{args.fdm}-{name}"
        plan = args.gp_plan or (ROTORPY_PLAN if args.fdm == "rotorpy" else None)
        gp = truth_gp.train_on_truth(Path(work), args.fdm, params, "paper", args.backend, args.gp_samples, plan,
                                     reuse=args.reuse_gp, progress=not getattr(args, "no_progress", False))
    except truth_gp.TruthGPError as exc:
        raise ex.ExperimentError(str(exc)) from exc
    except (OSError, ValueError) as exc:       # an unreadable model or parameter set
        raise ex.ExperimentError(f"the GP model: {exc}") from exc
    args.model, args.gp_dataset = str(gp.model), str(gp.dataset)
    return gp.how()


def truth_note(results: Sequence[ex.FlightResult]) -> str:
    """'; truth `rotorpy`, parameters `rotorpy_hummingbird`' for a report header when the flights
    flew another flight dynamics than the native one (or another parameter set), else ''."""
    fdms = sorted({r.spec.fdm for r in results})
    params = sorted({r.spec.params for r in results})
    winds = sorted({r.spec.label().split(" wind=")[1] for r in results if r.spec.windy})
    wind = f"; wind (E,N,U + gust sigma, m/s) {', '.join(f'`{w}`' for w in winds)}" if winds else ""
    if fdms == ["native"] and params == ["hummingbird"]:
        return wind
    return f"; truth {', '.join(f'`{f}`' for f in fdms)}, parameters {', '.join(f'`{p}`' for p in params)}{wind}"


def settings_note(results: Sequence[ex.FlightResult]) -> str:
    """'; settings `FILE`' for a report header when flights used --settings, else ''."""
    files = sorted({r.spec.option_dict.get("settings") for r in results} - {None})
    return "; settings " + ", ".join(f"`{f}`" for f in files) if files else ""


def settings_options(path: Path | None) -> tuple:
    """The FlightSpec options for a settings file, checked now (a bad file fails before any
    flight, with the settings loader's message), as an absolute path (processes run elsewhere)."""
    if path is None:
        return ()
    from offboard.mpc import MPCError, MPCSettings  # noqa: PLC0415
    try:
        MPCSettings.load(path)
    except MPCError as exc:
        raise ex.ExperimentError(f"--settings: {exc}") from exc
    return ex.make_options(settings=str(Path(path).resolve()))


def execute(args: argparse.Namespace, specs: Sequence[ex.FlightSpec], desc: str) -> list[ex.FlightResult]:
    results = ex.run_flights(specs, executor=args.executor, workers=args.workers,
                             address=args.ray_address, progress=not args.no_progress, desc=desc)
    if args.save:
        args.save.parent.mkdir(parents=True, exist_ok=True)
        args.save.write_text(json.dumps([r.to_dict(with_arrays=True) for r in results], indent=1))
    for r in results:
        if not r.ok:
            print(f"flight failed: {r.spec.label()}: {r.error.splitlines()[0]}", file=sys.stderr)
    return results


# --------------------------------------------------------------------------------------------
# The table
# --------------------------------------------------------------------------------------------
@dataclass
class Check:
    name: str
    passed: bool
    detail: str


@dataclass
class TableReport:
    max_speed: float
    backend: str
    results: list[ex.FlightResult]
    claims: tuple[float, float] = CLAIMS["native"]   # (least gp-ref reduction %, largest gp-ref - gp-full mm)
    gp_how: str = ""                                  # how the GP of the flights was made (the report says it)
    gp_dataset: str = ""                              # its training data, when trained in the run
    groups: dict[tuple[str, float, str], ex.Group] = field(init=False)

    def __post_init__(self) -> None:
        self.groups = ex.aggregate(self.results)

    # -- numbers ----------------------------------------------------------------------------
    def group(self, controller: str, noise: str) -> ex.Group | None:
        return self.groups.get((controller, float(self.max_speed), noise))

    def error_mm(self, controller: str, noise: str, metric: str = "rms_error") -> float:
        g = self.group(controller, noise)
        return g.stats[metric].mean * 1e3 if g else float("nan")

    def reduction(self, controller: str, noise: str, metric: str = "rms_error") -> float:
        """Reduction in % of the seed-mean error against nominal's seed-mean error."""
        base = self.error_mm("nominal", noise, metric)
        return 100.0 * (1.0 - self.error_mm(controller, noise, metric) / base)

    def paired(self, controller: str, noise: str, metric: str = "rms_error") -> ex.Stat:
        return ex.paired_reduction(self.results, controller, noise, self.max_speed, metric)

    def timing(self, controller: str) -> dict[str, float]:
        """Optimisation-time statistics over every step of every flight of this controller."""
        times = [t for r in self.results if r.ok and r.spec.controller == controller for t in r.solve_times]
        return ex.solve_time_stats(times)

    def step_time(self, controller: str) -> str:
        """Median of the flights' whole control-step times (estimate + corrections + solve + send),
        where the backend measures it (processes)."""
        v = [r.extra["step_time_median_ms"] for r in self.results
             if r.ok and r.spec.controller == controller and "step_time_median_ms" in r.extra]
        return f"{np.median(v):.3f}" if v else "–"

    @property
    def controllers(self) -> list[str]:
        return [c for c in ex.CONTROLLERS if any(r.spec.controller == c for r in self.results)]

    @property
    def noises(self) -> list[str]:
        return [n for n in ex.NOISE_LEVELS if any(r.spec.noise == n for r in self.results)]

    @property
    def seeds(self) -> list[int]:
        return sorted({r.spec.seed for r in self.results})

    # -- the issue's claims -----------------------------------------------------------------
    def checks(self) -> list[Check]:
        out: list[Check] = []
        have = set(self.controllers)
        least, gap = self.claims
        for noise in self.noises:
            if {"nominal", "gp-ref"} <= have:
                red = self.reduction("gp-ref", noise)
                out.append(Check(f"noise {noise}: gp-ref reduces nominal's RMS error by >= {least:g}%",
                                 bool(red >= least), f"{red:.1f}% (paired per seed: {self.paired('gp-ref', noise).fmt()}%)"))
        if {"gp-ref", "gp-full"} <= have and "paper" in self.noises:
            diff = self.error_mm("gp-ref", "paper") - self.error_mm("gp-full", "paper")
            out.append(Check(f"paper's noise: gp-ref within {gap:g} mm of gp-full (RMS)", bool(abs(diff) <= gap),
                             f"gp-ref - gp-full = {diff:+.1f} mm"))
        t = {c: self.timing(c)["median"] for c in have}
        if {"nominal", "gp-ref"} <= have:
            ratio = t["gp-ref"] / t["nominal"]
            out.append(Check("gp-ref median optimisation time <= 1.10 x nominal's", bool(ratio <= 1.10),
                             f"{t['gp-ref'] * 1e3:.3f} / {t['nominal'] * 1e3:.3f} ms = {ratio:.3f} x"))
        if {"gp-ref", "gp-full"} <= have:
            ratio = t["gp-full"] / t["gp-ref"]
            out.append(Check("gp-full median optimisation time > gp-ref's", bool(ratio > 1.0),
                             f"{t['gp-full'] * 1e3:.3f} / {t['gp-ref'] * 1e3:.3f} ms = {ratio:.3f} x "
                             f"(paper: {ex.PAPER_OPT_TIME_MS['gp-full'] / ex.PAPER_OPT_TIME_MS['gp-ref']:.2f} x of means)"))
        return out

    # -- output -----------------------------------------------------------------------------
    def markdown(self) -> str:
        banner = ["**SYNTHETIC BACKEND: these numbers are random, not flight results.**", ""] \
            if self.backend == "synthetic" else []
        return "\n".join(banner + self._error_table() + [""] + self._timing_table() + [""] + self._check_lines()
                         + [""] + self._notes())

    def _error_table(self) -> list[str]:
        n = len(self.seeds)
        spread = f"mean ± sd over {n} seeds" if n > 1 else "1 seed"
        if n > 1 and any(not r.spec.seeded for r in self.results):
            spread += "; noise-free rows: one flight each, the seed enters nothing there (FlightSpec.seeded)"
        lines = [
            f"Tracking error on the lemniscate to {self.max_speed:g} m/s ({spread}; backend `{self.backend}`"
            f"{truth_note(self.results)}{settings_note(self.results)}).",
            "",
            "| noise σ | controller | RMS [mm] (ours) | mean Eucl. [mm] (ours) | paper \"RMSE\" [mm] "
            "| %↓ RMS (ours) | %↓ mean Eucl. (ours) | %↓ (paper) | RMS xy [mm] | peak speed [m/s] | failed solves | failed flights |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for noise in self.noises:
            for c in self.controllers:
                g = self.group(c, noise)
                if g is None:
                    continue
                red = red_m = paper_red = "–"
                if c != "nominal" and "nominal" in self.controllers:
                    red = f"{self.reduction(c, noise):.0f} ({self.paired(c, noise).fmt(digits=0)})"
                    red_m = f"{self.reduction(c, noise, 'mean_error'):.0f}"
                    paper_red = f"{ex.PAPER_REDUCTION_PCT[noise][c]:.0f}"
                lines.append(
                    f"| {NOISE_TITLES[noise]} | {c} ({ex.PAPER_NAMES[c]}) | {g.stats['rms_error'].fmt(1e3)} "
                    f"| {g.stats['mean_error'].fmt(1e3)} | {ex.PAPER_RMSE_MM[noise][c]:.1f} | {red} | {red_m} "
                    f"| {paper_red} | {g.stats['rms_error_xy'].fmt(1e3)} | {g.stats['peak_speed'].fmt(digits=2)} "
                    f"| {g.stats['solver_failures'].fmt(digits=0)} | {g.n_failed} |")
        return lines

    def _timing_table(self) -> list[str]:
        lines = [
            "Optimisation time per MPC step, over every step of every flight above (one run):",
            "",
            "| controller | median [ms] | mean [ms] | p95 [ms] | max [ms] | median / nominal | paper mean [ms] "
            "| paper / nominal | control step median [ms] |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        base = self.timing("nominal")["median"] if "nominal" in self.controllers else float("nan")
        for c in self.controllers:
            t = self.timing(c)
            lines.append(
                f"| {c} ({ex.PAPER_NAMES[c]}) | {t['median'] * 1e3:.3f} | {t['mean'] * 1e3:.3f} | {t['p95'] * 1e3:.3f} "
                f"| {t['max'] * 1e3:.3f} | {t['median'] / base:.3f} | {ex.PAPER_OPT_TIME_MS[c]:.3f} "
                f"| {ex.PAPER_OPT_TIME_MS[c] / ex.PAPER_OPT_TIME_MS['nominal']:.2f} | {self.step_time(c)} |")
        return lines

    def _check_lines(self) -> list[str]:
        lines = ["Claims of the issue, checked on these numbers:", ""]
        for chk in self.checks():
            lines.append(f"- [{'x' if chk.passed else ' '}] {chk.name}: {'PASS' if chk.passed else 'FAIL'}, {chk.detail}")
        return lines

    def _notes(self) -> list[str]:
        notes = [
            "Notes: RMS = sqrt(mean |p_ref - p|^2) over the whole flight (true root mean square); "
            "mean Eucl. = mean |p_ref - p|, what uzh-rpg/data_driven_mpc prints as \"RMSE\". The paper's "
            "numbers are most likely the mean Euclidean error: its nominal optimisation time (1.489 ms) "
            "matches data_driven_mpc's README (1.488 ms), which suggests its evaluation code was reused. "
            "%↓ in brackets: the reduction paired per seed, mean ± sd. Optimisation times are wall-clock on "
            "this machine, with the flights run one after another unless --workers > 1.",
        ]
        if self.gp_how:
            notes.append(f"GP of gp-full and gp-ref: {self.gp_how}.")
        return notes

    def to_dict(self) -> dict[str, Any]:
        rows = []
        for (c, v, noise), g in sorted(self.groups.items()):
            row = g.to_dict()
            row["paper_rmse_mm"] = ex.PAPER_RMSE_MM[noise][c]
            if c != "nominal" and "nominal" in self.controllers:
                row["reduction_pct"] = {"rms_error": self.reduction(c, noise),
                                        "mean_error": self.reduction(c, noise, "mean_error"),
                                        "rms_error_paired": self.paired(c, noise).__dict__,
                                        "paper": ex.PAPER_REDUCTION_PCT[noise][c]}
            rows.append(row)
        return {
            "max_speed": self.max_speed, "backend": self.backend, "seeds": self.seeds, "rows": rows,
            "gp": self.gp_how, "claims": {"min_reduction_pct": self.claims[0], "max_gp_gap_mm": self.claims[1]},
            "timing_s": {c: self.timing(c) for c in self.controllers},
            "paper_opt_time_ms": ex.PAPER_OPT_TIME_MS,
            "checks": [chk.__dict__ for chk in self.checks()],
            "flights": [r.to_dict() for r in self.results],
        }


def run_table(args: argparse.Namespace, keep_trace: bool = False) -> TableReport:
    noises = parse_list(args.noise, ex.NOISE_LEVELS)
    gp_how = settle_model(args)
    specs = build_specs(args, [args.max_speed], noises)
    if keep_trace:
        specs = [replace(s, keep_trace=True) for s in specs]
    return TableReport(max_speed=args.max_speed, backend=args.backend, results=execute(args, specs, "table"),
                       claims=CLAIMS.get(args.fdm, CLAIMS["native"]), gp_how=gp_how,
                       gp_dataset=getattr(args, "gp_dataset", ""))


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--max-speed", type=float, default=ex.PAPER_MAX_SPEED,
                        help="peak speed of the lemniscate reference, m/s")
    parser.add_argument("--noise", default="off,paper", help="comma-separated noise levels: off, paper")
    parser.add_argument("--json", action="store_true", help="print JSON instead of Markdown")
    # one flight at a time by default: the optimisation times are compared within one run
    add_flight_options(parser, workers_default=1)


def run(args: argparse.Namespace) -> int:
    try:
        report = run_table(args)
    except ex.ExperimentError as exc:
        print(f"quadgp table: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report.to_dict(), indent=1, default=json_default))
    else:
        print(report.markdown())
    return 0 if all(r.ok for r in report.results) else 1

