"""`quadgp results`: regenerate docs/results.md and its figures in one command.

Runs `quadgp table` (Table I) and `quadgp sweep` (Fig. 5), draws a flight plot from the table's
flights and the GP figure (Fig. 4, `quadgp plot gp`), and writes the page with the machine it
ran on, the date, the versions and the exact command.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import shlex
import subprocess
import sys
from dataclasses import replace
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from offboard.settings import ANALYTIC_MODEL
from tools import experiments as ex
from tools import results_sections as rs
from tools import sweep_cmd, table_cmd
from tools.report import json_default

DESCRIPTION = ("Regenerate the results page (docs/results.md) and its figures: Table I, Fig. 4, "
               "Fig. 5, a flight plot, Table I on rotorpy's truth and the wind row, all measured in "
               "this run, each section timed (--sections / --skip choose them).")

REPO = Path(__file__).resolve().parent.parent
PACKAGES = ("numpy", "casadi", "torch", "pymavlink", "jsbsim", "filterpy", "matplotlib", "ray", "quadgp")


def configure(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out-dir", type=Path, default=REPO / "docs", help="where results.md and the PNGs go")
    parser.add_argument("--backend", choices=list(ex.BACKENDS), default="processes",
                        help="flight backend (see `quadgp table --help`)")
    parser.add_argument("--gp", choices=("retrain", "shipped"), default="retrain",
                        help="retrain: collect a data set and train the GP in this run (`quadgp gp-default` "
                             "into --gp-workdir), then fly with it; shipped: fly models/data/hummingbird_gp.npz "
                             "(Fig. 4 then needs its data set: runs/gp-default/train.npz or --dataset)")
    parser.add_argument("--gp-workdir", type=Path, default=REPO / "runs" / "results-gp",
                        help="where --gp retrain puts its data sets and model (not committed)")
    parser.add_argument("--gp-samples", type=int, default=10_000, help="training samples for --gp retrain")
    parser.add_argument("--reuse-gp", action="store_true",
                        help="with --gp retrain: reuse the model and data set already in --gp-workdir")
    parser.add_argument("--model", default=None, help="GP model file for gp-full and gp-ref (overrides --gp)")
    parser.add_argument("--model-noisy", default=None, help="GP model for the noisy flights (default: --model)")
    parser.add_argument("--dataset", nargs="*", default=None,
                        help="data set file(s) shown in Fig. 4 (default: the bundled one, if any)")
    parser.add_argument("--params", default="hummingbird", help="vehicle parameter set")
    parser.add_argument("--seeds", type=int, default=5, help="seeds of the table")
    parser.add_argument("--sweep-seeds", type=int, default=3, help="seeds per point of the sweep")
    parser.add_argument("--speeds", default="2,4,6,8,10,12", help="sweep peak reference speeds, m/s")
    parser.add_argument("--max-speed", type=float, default=ex.PAPER_MAX_SPEED, help="table speed, m/s")
    parser.add_argument("--executor", choices=list(ex.EXECUTORS), default="local", help="for the sweep")
    parser.add_argument("--workers", type=int, default=2, help="parallel flights of the sweep "
                        "(the table always flies one at a time, so its timings compare)")
    parser.add_argument("--ray-address", default=None, help="Ray cluster address for the sweep")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    g = parser.add_argument_group("sections (tools.results_sections)")
    g.add_argument("--sections", default="all",
                   help=f"comma-separated sections to run: {', '.join(rs.SECTIONS)} (default all)")
    g.add_argument("--skip", default="", help="comma-separated sections not to run, e.g. rotorpy,wind")
    g.add_argument("--rotorpy-seeds", type=int, default=1, help="seeds of Table I on rotorpy's truth")
    g.add_argument("--rotorpy-noise", default="paper", help="noise levels of Table I on rotorpy's truth")
    g.add_argument("--rotorpy-gp-samples", type=int, default=10_000,
                   help="training samples of the GP collected on rotorpy's truth in the run")
    g.add_argument("--rotorpy-settings", type=Path, default=None, metavar="FILE",
                   help="offboard settings TOML of the rotorpy table's flights (default: the bundled one); "
                        "the page names it")
    g.add_argument("--wind-seeds", type=int, default=1, help="seeds of the wind row")


def _sub_args(module: Any, argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    module.configure(p)
    return p.parse_args(argv)


def _common(args: argparse.Namespace) -> list[str]:
    argv = ["--backend", args.backend, "--params", args.params]
    for flag, value in (("--model", args.model), ("--model-noisy", args.model_noisy)):
        if value:
            argv += [flag, value]
    if args.no_progress:
        argv.append("--no-progress")
    return argv


def table_args(args: argparse.Namespace) -> argparse.Namespace:
    return _sub_args(table_cmd, _common(args) + ["--seeds", str(args.seeds), "--max-speed", str(args.max_speed),
                                                 "--workers", "1", "--save", str(args.out_dir / "results_table.json")])


def sweep_args(args: argparse.Namespace) -> argparse.Namespace:
    argv = _common(args) + ["--seeds", str(args.sweep_seeds), "--speeds", args.speeds, "--executor", args.executor,
                            "--workers", str(args.workers), "--plot", str(args.out_dir / "fig5_sweep.png")]
    if args.ray_address:
        argv += ["--ray-address", args.ray_address]
    return _sub_args(sweep_cmd, argv)


# --------------------------------------------------------------------------------------------
# The machine
# --------------------------------------------------------------------------------------------
def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return {
        "cpu": cpu, "cores": os.cpu_count(), "platform": platform.platform(),
        "python": platform.python_version(), "packages": versions,
        "load_average": os.getloadavg() if hasattr(os, "getloadavg") else None,
        "git_commit": _git("rev-parse", "HEAD"), "git_dirty": bool(_git("status", "--porcelain", "--untracked-files=no")),
    }


def _git(*argv: str) -> str:
    try:
        return subprocess.run(["git", *argv], cwd=REPO, capture_output=True, text=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


# --------------------------------------------------------------------------------------------
# Figures
# --------------------------------------------------------------------------------------------
def flight_plot(results: list[ex.FlightResult], noise: str, seed: int, path: Path) -> Path | None:
    """xy path against the reference and |error| over time, one flight per controller."""
    flights = [r for r in results if r.ok and r.trace is not None and r.spec.noise == noise and r.spec.seed == seed]
    if not flights:
        return None
    import matplotlib  # noqa: PLC0415
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    fig, (ax_xy, ax_e) = plt.subplots(1, 2, figsize=(12, 4.5), gridspec_kw={"width_ratios": [1.2, 1]})
    ref = flights[0].trace
    ax_xy.plot(ref["p_ref"][:, 0], ref["p_ref"][:, 1], color="tab:blue", lw=2.5, alpha=0.4, label="reference")
    for r in flights:
        tr, c = r.trace, r.spec.controller
        color = sweep_cmd.COLORS.get(c)
        ax_xy.plot(tr["p"][:, 0], tr["p"][:, 1], color=color, lw=1, label=c)
        err = np.linalg.norm(tr["p_ref"] - tr["p"], axis=1)
        ax_e.plot(tr["t"], err * 1e3, color=color, lw=1, label=f"{c}: RMS {r.rms_error * 1e3:.1f} mm")
    speed = ax_e.twinx()
    speed.plot(ref["t"], np.linalg.norm(ref["v"], axis=1), color="tab:blue", lw=0.8, ls=":")
    speed.set_ylabel("speed of the first flight [m/s] (dotted)")
    ax_xy.set_xlabel("x [m]"), ax_xy.set_ylabel("y [m]"), ax_xy.set_aspect("equal", adjustable="datalim")
    ax_xy.legend(fontsize=8), ax_xy.grid(alpha=0.3)
    ax_e.set_xlabel("t [s]"), ax_e.set_ylabel("|p_ref - p| [mm]"), ax_e.legend(fontsize=8), ax_e.grid(alpha=0.3)
    fig.suptitle(f"Lemniscate to {flights[0].spec.max_speed:g} m/s, noise {noise}, seed {seed}", fontsize=11)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def prepare_gp(args: argparse.Namespace) -> str:
    """Settle the GP model (and Fig. 4's data set) of the run; returns a note for the page.

    Sets ``args.model`` (the file every GP flight uses) and ``args.dataset``.
    """
    if args.model:
        return f"given: `--model {args.model}`"
    if args.gp == "shipped":
        from models.gp import default_model_path  # noqa: PLC0415
        args.model = str(default_model_path())
        shipped_data = REPO / "runs" / "gp-default" / "train.npz"
        if not args.dataset and shipped_data.is_file():
            args.dataset = [str(shipped_data)]
        return "the shipped model (`quadgp gp-default`)"
    work = args.gp_workdir
    model, data = work / "model.npz", work / "train.npz"
    if not (args.reuse_gp and model.is_file() and data.is_file()):
        from tools.cli import main  # noqa: PLC0415
        argv = ["gp-default", "-o", str(model), "--workdir", str(work), "--samples", str(args.gp_samples),
                "--params", args.params] + (["--no-progress"] if args.no_progress else [])
        print("$ quadgp " + " ".join(argv), flush=True)
        if main(argv) != 0:
            raise ex.ExperimentError(f"`quadgp {' '.join(argv)}` failed: see its output above")
        how = f"trained in this run: `quadgp {' '.join(argv)}`"
    else:
        how = f"reused from {work} (`--reuse-gp`)"
    args.model = str(model)
    args.dataset = args.dataset or [str(data)]
    return how


def gp_figure(args: argparse.Namespace, path: Path) -> tuple[Path | None, str]:
    if not args.model or not args.dataset:
        return None, "no data set for the GP model: pass --dataset FILE (the model's training data)"
    from tools.cli import main  # noqa: PLC0415
    rc = main(["plot", "gp", args.model, *args.dataset, "-o", str(path)])
    return (path if rc == 0 else None), f"`quadgp plot gp {args.model} {' '.join(args.dataset)}` (exit {rc})"


def model_note(model: str | None) -> str:
    """Where the GP model of the flights came from, from its own metadata."""
    if model == ANALYTIC_MODEL:
        return ("`analytic`: the rotor-drag law (models.residual.AnalyticDragResidual), **not a learned GP**; "
                "a development stand-in")
    try:
        from models import gp  # noqa: PLC0415
        path = Path(model) if model else gp.default_model_path()
        m = gp.load_model(path)
    except Exception as exc:  # the page still says what happened
        return f"`{model or 'bundled default'}` (could not be read: {exc})"
    i = m.info
    ranges = ", ".join(f"{s.get('axis')} [{s['v_range'][0]:+.1f}, {s['v_range'][1]:+.1f}]"
                       for s in (i.summary or []) if isinstance(s, dict) and "v_range" in s)
    return (f"`{os.path.relpath(path, REPO) if path.is_absolute() else path}`: parameter set `{i.params}`, data noise "
            f"`{i.noise}`, {i.n_samples} training samples, data set sha256 `{i.dataset_sha256[:12]}`, created "
            f"{i.created}; body velocities in the training data (m/s): {ranges or 'not recorded'} (beyond them the "
            f"GP returns towards its prior mean)\n\n```\n{gp.describe(m)}\n```")


def reference_note(params_name: str, max_speed: float, backend: str = "processes") -> str:
    """Peak speed, duration and the feasibility warnings of the reference the table's flights
    track: for the processes backend the lemniscate *mission* (what `quadgp fly` uploads) as the
    offboard process turns it into a reference; for the harness the parametric curve."""
    import logging  # noqa: PLC0415
    from models.params import load_params  # noqa: PLC0415
    from offboard.reference.trajectory import lemniscate  # noqa: PLC0415

    class _Keep(logging.Handler):
        def __init__(self) -> None:
            super().__init__(logging.WARNING)
            self.messages: list[str] = []

        def emit(self, record: logging.LogRecord) -> None:
            self.messages.append(record.getMessage())

    params = load_params(params_name)
    keep, logger = _Keep(), logging.getLogger("offboard")      # offboard.reference.trajectory, offboard.reference.mission
    logger.addHandler(keep)
    try:
        if backend == "processes":
            from models.mission import as_downloaded  # noqa: PLC0415
            from offboard.reference.mission import flown_reference  # noqa: PLC0415
            from tools.missions import lemniscate_mission  # noqa: PLC0415
            items = lemniscate_mission(params, max_speed)
            # as the offboard process gets it: downloaded (MISSION_ITEM_INT), from its take-off point
            ref = flown_reference(as_downloaded(items), params, None, np.zeros(3))
            what = (f"the lemniscate at {max_speed:g} m/s as a mission of {len(items)} items "
                    "(`tools.missions.lemniscate_mission`), as the offboard process turns it into a "
                    "reference after the vehicle's take-off (`offboard.reference.mission.flown_reference`)")
        else:
            ref = lemniscate(params, max_speed)
            what = f"the parametric lemniscate at {max_speed:g} m/s (`offboard.reference.trajectory.lemniscate`)"
    finally:
        logger.removeHandler(keep)
    v = float(np.max(np.linalg.norm(ref.x_ref[:, 7:10], axis=1)))
    note = f"Reference of the table: {what}; its peak speed {v:.2f} m/s, {ref.duration:.1f} s."
    if keep.messages:
        note += " The trajectory generator warned: " + "; ".join(dict.fromkeys(keep.messages)) + "."
    return note


def models_lines(results: list[ex.FlightResult]) -> list[str]:
    """One paragraph per distinct GP model the GP flights used, with the noise levels it flew."""
    used: dict[str | None, list[str]] = {}
    for r in results:
        if r.spec.controller != "nominal":
            noises = used.setdefault(r.spec.model, [])
            if r.spec.noise not in noises:
                noises.append(r.spec.noise)
    return [f"GP model of the flights with noise {', '.join(n)}: {model_note(m)}\n" for m, n in used.items()]


METHOD = """\
## How it was measured

- **Flights.** The paper's lemniscate x = 5 cos(th) - 5, y = 5 sin(th) cos(th), z = 2.5 m, ramped
  from hover to the peak speed at the crossing and back to rest (`offboard.reference.trajectory.lemniscate`).
  Backend `processes`: a SITL process and an offboard process per flight, in lockstep over MAVLink
  on free local UDP ports (`quadgp fly`). The curve travels as a mission (dense waypoints, each leg's
  speed in a DO_CHANGE_SPEED), which the offboard process turns back into a reference (see below for
  what it became); the offboard side estimates the state with its Kalman filter from the (noisy)
  100 Hz ODOMETRY. Backend `harness`: the same simulator and MPC in one process,
  the MPC fed the newest raw measurement.
- **Errors** are of the SITL's *true* position against the reference at the 50 Hz control instants,
  over the mission reference only (take-off, holds and landing excluded). RMS = sqrt(mean |e|^2);
  mean Eucl. = mean |e| (what uzh-rpg/data_driven_mpc prints as "RMSE", and most likely what the
  paper's Table I reports; see the table's notes). RMS xy: the horizontal part only (the paper quotes
  39 mm on x, y for both GP controllers).
- **Noise** `paper`: zero-mean Gaussian on the measured state, 7 mm, 0.4 deg, 7 mm/s, 0.4 deg/s.
- **Seeds** seed the simulator's random numbers (the sensor noise); a lockstep flight is
  deterministic for its seed. Reductions are given on the seed means and paired per seed.
- **Optimisation time** is the wall time of the MPC solve per 50 Hz step, as the offboard process
  logs it, pooled over every step of every flight of the controller. The table's flights run one at a
  time, interleaved by controller, so the three controllers see the same machine load; the machine is
  shared, so compare the medians (the means and p95 carry the load of other processes).
- Same model for gp-full and gp-ref, from one data set (below). Same controller settings for all
  three (`offboard/settings/default.toml`: N = 10 nodes over 1 s, 50 Hz, the same weights; body
  rates sent 45 ms ahead of the plan for the vehicle's rate loop, `rate_lead` in `docs/mpc.md`; the
  collective thrust read off the plan one motor time constant ahead for the rotors' lag, `thrust_lead`).
"""


# --------------------------------------------------------------------------------------------
# The page
# --------------------------------------------------------------------------------------------
def _repo_rel(path: str) -> str:
    """A path inside the repository as the page shows it: relative to the repository root."""
    p = Path(path).resolve()
    return str(p.relative_to(REPO)) if p.is_relative_to(REPO) else str(path)


def _rel(path: Path | None, out_dir: Path) -> str | None:
    return os.path.relpath(path, out_dir) if path else None


def rotorpy_args(args: argparse.Namespace) -> argparse.Namespace:
    """`quadgp table --fdm rotorpy` as the page runs it: rotorpy's own parameter set, no --model,
    so the table collects and trains its GP on that truth in the run (--gp-train always)."""
    argv = ["--backend", args.backend, "--fdm", "rotorpy", "--seeds", str(args.rotorpy_seeds),
            "--noise", args.rotorpy_noise, "--max-speed", str(args.max_speed), "--workers", "1",
            "--gp-train", "always", "--gp-workdir", str(args.gp_workdir / "rotorpy"),
            "--gp-samples", str(args.rotorpy_gp_samples), "--save", str(args.out_dir / "results_rotorpy.json")]
    argv += ["--reuse-gp"] if args.reuse_gp else []
    argv += ["--settings", str(args.rotorpy_settings)] if args.rotorpy_settings else []
    return _sub_args(table_cmd, argv + (["--no-progress"] if args.no_progress else []))


def skipped(name: str) -> list[str]:
    return [f"Not run in this generation of the page (`--skip {name}` or `--sections`): no numbers are shown "
            "rather than older ones.", ""]


def header(command: str, machine: dict[str, Any], table: table_cmd.TableReport | None, started: str,
           minutes: float) -> list[str]:
    pk = ", ".join(f"{k} {v}" for k, v in machine["packages"].items())
    first = table.results[0].spec if table and table.results else None
    return [
        "# quadgp results: reproducing Choo & Kayacan, Table I and Fig. 5",
        "",
        "Generated by one command, from the repository root (all numbers on this page were measured by it):",
        "",
        f"    {command}",
        "",
        f"- date: {started} UTC, {minutes:.1f} min wall time",
        f"- machine: {machine['cpu']}, {machine['cores']} cores, {machine['platform']}; "
        f"load average at start {tuple(round(x, 2) for x in machine['load_average'] or ())}",
        f"- python {machine['python']}; {pk}",
        f"- git commit {machine['git_commit'] or 'unknown'}{' (with uncommitted changes)' if machine['git_dirty'] else ''}",
        f"- flight backend `{table.backend if table else '?'}`; vehicle `{first.params if first else '?'}`; "
        f"GP model `{_repo_rel(first.model) if first and first.model else 'bundled default'}`",
        "",
    ]


def native_lines(table: table_cmd.TableReport | None, gp_how: str) -> list[str]:
    if table is None:
        return ["## Table I", "", *skipped("table")]
    return ["## Table I", "", table.markdown(), "", METHOD,
            reference_note(table.results[0].spec.params, table.max_speed, table.results[0].spec.backend)
            if table.results else "", "", *models_lines(table.results), f"How the model was made: {gp_how}.", ""]


def failure_lines(results: list[ex.FlightResult]) -> list[str]:
    """Why each failed flight failed, in its own words (a failed flight has no numbers above)."""
    failed = [r for r in results if not r.ok]
    if not failed:
        return []
    return ["Failed flights (left out of the means and checks above):", "",
            *[f"- {r.spec.label()}: {r.error.splitlines()[0]}" for r in failed], ""]


def settings_diff(path: Path | None) -> list[str]:
    """The lines of a --settings file that differ from the bundled default, for the page: a reader
    sees what was changed, not only a file name."""
    import difflib  # noqa: PLC0415
    from offboard.settings import DEFAULT_SETTINGS  # noqa: PLC0415
    if path is None or Path(path).resolve() == Path(DEFAULT_SETTINGS).resolve():
        return []
    old, new = Path(DEFAULT_SETTINGS).read_text().splitlines(), Path(path).read_text().splitlines()
    changed = [f"    {line}" for line in difflib.unified_diff(old, new, lineterm="", n=0)
               if line[:1] in "+-" and not line.startswith(("+++", "---"))]
    return [f"Settings of these flights: `{_repo_rel(str(path))}`, which differs from "
            "`offboard/settings/default.toml` in (- default, + used):", "", *(changed or ["    (nothing)"]), ""]


def rotorpy_lines(rp: table_cmd.TableReport | None, fig: Path | None, out_dir: Path,
                  settings: Path | None = None) -> list[str]:
    lines = ["## Table I on rotorpy's truth", ""]
    if rp is None:
        return lines + skipped("rotorpy")
    lines += ["The same table on an aerodynamics nobody here wrote: UPenn's rotorpy `Multirotor` behind the "
              "same SITL (`--fdm rotorpy`), the nominal MPC and the filter with the `rotorpy_hummingbird` set "
              "(no drag law), gp-full and gp-ref with a GP collected and trained on rotorpy's truth in this run "
              "(the shipped GP is the native truth's and is refused for this vehicle). What each part is given: "
              "the next section.", "", rp.markdown(), "", *settings_diff(settings), *failure_lines(rp.results),
              *models_lines(rp.results)]
    return lines + ([f"![Fig. 4 on rotorpy]({_rel(fig, out_dir)})", ""] if fig else [])


def page(command: str, machine: dict[str, Any], parts: dict[str, Any], figs: dict[str, Path | None],
         gp_note: str, gp_how: str, out_dir: Path, started: str, minutes: float, timer: rs.Timer,
         run: tuple[str, ...], rotorpy_settings: Path | None = None) -> str:
    table, sweep, wind = parts.get("table"), parts.get("fig5"), parts.get("wind")
    lines = header(command, machine, table, started, minutes)
    lines += ["## Wall time per section", "", *timer.markdown(run), ""]
    lines += native_lines(table, gp_how)
    lines += ["## Fig. 4: the GP residual model", ""]
    if "fig4" not in run:
        lines += skipped("fig4")
    else:
        lines += [f"![Fig. 4]({_rel(figs.get('fig4'), out_dir)})" if figs.get("fig4") else f"Not drawn: {gp_note}.", ""]
    lines += ["## Fig. 5: tracking error against peak speed", ""]
    lines += [f"![Fig. 5]({_rel(figs.get('fig5'), out_dir)})", "", sweep.markdown(), ""] if sweep else skipped("fig5")
    lines += ["## A flight", ""]
    if "flight" not in run:
        lines += skipped("flight")
    else:
        lines += [f"![flight]({_rel(figs.get('flight'), out_dir)})" if figs.get("flight")
                  else "No flight trace was recorded.", ""]
    if rotorpy_settings is None:   # what the offboard process reads for that vehicle without --settings
        from offboard.settings import bundled_settings  # noqa: PLC0415
        from sitl.simulator import default_params  # noqa: PLC0415
        rotorpy_settings = bundled_settings(default_params("rotorpy"))
    lines += rotorpy_lines(parts.get("rotorpy"), figs.get("fig4_rotorpy"), out_dir, rotorpy_settings)
    lines += [rs.KNOWLEDGE, "## In wind", ""]
    lines += [*wind.markdown(), ""] if wind else skipped("wind")
    lines += ["## Raw data", "",
              "Every flight's numbers (and solve times) are in `results_table.json`, `results_sweep.json`, "
              "`results_rotorpy.json` and `results_wind.json` beside this page (those of the sections run), the "
              "section times in `results_sections.json`."]
    return "\n".join(lines) + "\n"


def run_sections(args: argparse.Namespace, run: tuple[str, ...], timer: rs.Timer) -> tuple[dict[str, Any], str]:
    """Fly and draw the chosen sections, each timed; returns their reports and how the GP was made."""
    parts: dict[str, Any] = {}
    gp_how = "not needed by the sections run"
    if set(run) & set(rs.NEEDS_GP):
        with timer.section("gp"):
            gp_how = "none (synthetic backend)" if args.backend == "synthetic" else prepare_gp(args)
    if "table" in run:
        with timer.section("table"):
            targs = table_args(args)
            specs = [replace(s, keep_trace=True)
                     for s in table_cmd.build_specs(targs, [targs.max_speed], list(ex.NOISE_LEVELS))]
            parts["table"] = table_cmd.TableReport(args.max_speed, args.backend, table_cmd.execute(targs, specs, "table"))
    if "fig5" in run:
        with timer.section("fig5"):
            parts["fig5"] = sweep_cmd.run_sweep(sweep_args(args))
            (args.out_dir / "results_sweep.json").write_text(
                json.dumps(parts["fig5"].to_dict(), indent=1, default=json_default))
    if "rotorpy" in run:
        with timer.section("rotorpy"):
            parts["rotorpy"] = table_cmd.run_table(rotorpy_args(args))
    if "wind" in run:
        with timer.section("wind"):
            parts["wind"] = rs.run_wind(args, args.model)
            (args.out_dir / "results_wind.json").write_text(
                json.dumps(parts["wind"].to_dict(), indent=1, default=json_default))
    return parts, gp_how


def draw(args: argparse.Namespace, run: tuple[str, ...], parts: dict[str, Any], timer: rs.Timer) -> tuple[dict, str]:
    figs: dict[str, Path | None] = {}
    gp_note = "not drawn"
    if "fig5" in run:
        figs["fig5"] = parts["fig5"].plot(args.out_dir / "fig5_sweep.png")
    if "flight" in run:
        with timer.section("flight"):
            figs["flight"] = flight_plot(parts["table"].results, "paper", 0, args.out_dir / "flight.png")
    if "fig4" in run:
        with timer.section("fig4"):
            figs["fig4"], gp_note = gp_figure(args, args.out_dir / "fig4_gp.png")
    rp = parts.get("rotorpy")
    models = sorted({r.spec.model for r in rp.results if r.spec.model}) if rp is not None else []
    if rp is not None and rp.gp_dataset and len(models) == 1:
        with timer.section("rotorpy"):
            figs["fig4_rotorpy"], _ = gp_figure(argparse.Namespace(model=models[0], dataset=[rp.gp_dataset]),
                                                args.out_dir / "fig4_rotorpy.png")
    return figs, gp_note


def run(args: argparse.Namespace) -> int:
    args.out_dir.mkdir(parents=True, exist_ok=True)
    started = dt.datetime.now(dt.timezone.utc)
    command = " ".join(["quadgp results", *(shlex.quote(a) for a in sys.argv[2:])]) \
        if sys.argv[1:2] == ["results"] else "quadgp results"
    machine = machine_info()
    timer = rs.Timer()
    try:
        chosen = rs.choose(args.sections, args.skip)
        parts, gp_how = run_sections(args, chosen, timer)
    except (ex.ExperimentError, rs.SectionError) as exc:
        print(f"quadgp results: {exc}", file=sys.stderr)
        return 2
    figs, gp_note = draw(args, chosen, parts, timer)
    minutes = (dt.datetime.now(dt.timezone.utc) - started).total_seconds() / 60.0
    (args.out_dir / "results_sections.json").write_text(json.dumps(
        {"run": chosen, "wall_s": timer.wall, "main_process_cpu_s": timer.cpu}, indent=1))
    text = page(command, machine, parts, figs, gp_note, gp_how, args.out_dir,
                started.strftime("%Y-%m-%d %H:%M"), minutes, timer, chosen, args.rotorpy_settings)
    (args.out_dir / "results.md").write_text(text)
    print(f"wrote {args.out_dir / 'results.md'} and its figures")
    failed = [r for part in parts.values() for r in part.results if not r.ok]
    if failed:
        print(f"{len(failed)} flight(s) failed; see the page", file=sys.stderr)
    return 1 if failed else 0
