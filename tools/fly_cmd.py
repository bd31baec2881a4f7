"""`quadgp fly`: one flight end to end, through the real SITL and offboard processes.

Starts an offboard process and a SITL process in lockstep on free local UDP ports
(tools.processes), uploads the mission (default: the paper's lemniscate at
``--max-speed``, as standard mission items), flies it, stops both processes (the SITL writes its
ground-truth log when stopped) and prints a summary evaluated against the SITL's ground truth
(tools.evaluation.evaluate_flight, which the experiments' processes backend reads too):

- tracking error over the mission reference's window ``[ref_t0, ref_t0 + ref_duration]`` of the
  flight log (take-off, holds and landing excluded), at the 50 Hz control instants, as RMS
  (sqrt of the mean squared Euclidean error) and mean Euclidean error;
- peak true speed in that window; MPC solve times and whole control-step times (estimate +
  corrections + solve + MAVLink send) median / p95; fallback steps;
- the estimator's RMS error against the truth beside the raw measurements' RMS error.

Files land in ``--out`` (mission, flight log, tlog, truth log, process logs, summary, plot).
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path

from offboard.settings import ControllerChoice, OffboardError, choose_controller, load_residual
from sitl.simulator import default_params
from tools.evaluation import EvaluatedFlight, EvaluationError, evaluate_flight
from tools.processes import FlightPaths, PairSetup, ProcessError, ProcessPair, add_truth_options

DESCRIPTION = ("Fly one mission through real SITL and offboard processes (lockstep): default the paper's "
               "lemniscate at --max-speed; print RMS/mean error against the SITL's ground truth, peak speed, "
               "solve and control-step times; write a plot.")


class FlyError(RuntimeError):
    """The flight could not be run or evaluated; the message says what to do."""


@dataclass
class FlightSetup(PairSetup):
    """A flight as `quadgp fly` takes it: the pair's setup with the "auto" controller rule
    (offboard.settings.choose_controller), the mission and a wall-clock limit."""

    controller: str = "auto"
    mission: Path | None = None          # None: the lemniscate at max_speed
    max_speed: float = 8.0
    timeout: float = 600.0               # wall s for the whole flight


def write_flight_mission(setup: FlightSetup, dst: Path) -> None:
    """The setup's mission file, or the lemniscate at its max_speed, as standard mission items at dst."""
    from models.mission import MissionFileError, read_mission, write_mission
    from models.params import load_params
    if setup.mission is not None:
        try:
            items = read_mission(setup.mission)
        except MissionFileError as exc:
            raise FlyError(str(exc)) from exc
    else:
        from tools.missions import lemniscate_mission
        items = lemniscate_mission(load_params(setup.params), setup.max_speed)
    write_mission(dst, items)


def open_flight(setup: FlightSetup) -> tuple[ProcessPair, ControllerChoice]:
    """The process pair of a setup, its mission written, not yet started (use it as a context
    manager: it always stops both processes), and the controller the "auto" rule chose."""
    from models.params import ParamsError, load_params
    try:
        params = load_params(setup.params)
    except ParamsError as exc:
        raise FlyError(str(exc)) from exc
    choice = choose_controller(setup.controller, setup.model, params.name)
    if choice.model is not None:
        # the offboard process refuses a GP of another vehicle (or warns when allowed): say so
        # here, before any process starts, and in the summary
        said: list[str] = []
        try:
            load_residual(choice.controller, choice.model, params,
                          allow_other_vehicle="--allow-model-mismatch" in setup.offboard_args, warn=said.append)
        except OffboardError as exc:
            raise FlyError(str(exc)) from exc
        if said:
            choice = replace(choice, note=f"{choice.note}; {said[0]}")
    pair_fields = {f.name: getattr(setup, f.name) for f in fields(PairSetup)}
    pair = ProcessPair(PairSetup(**{**pair_fields, "controller": choice.controller, "model": choice.model}))
    write_flight_mission(setup, pair.paths.mission)
    return pair, choice


def print_summary(summary: dict) -> None:
    e, st, sv = summary["estimator"], summary["step_time_ms"], summary["solve_time_ms"]
    lines = [
        f"controller      {summary['controller_note']}",
        f"result          offboard exit {summary['offboard_exit_code']}, {summary['control_steps']} control steps, "
        f"{summary['fallback_steps']} fallback steps, wall {summary['wall_time']:.1f} s",
        f"tracking error  RMS {summary['rms_error'] * 1e3:.1f} mm, mean {summary['mean_error'] * 1e3:.1f} mm, "
        f"max {summary['max_error'] * 1e3:.1f} mm (t = {summary['window'][0]:.2f}..{summary['window'][1]:.2f} s)",
        f"peak speed      {summary['peak_speed']:.2f} m/s (reference {summary['reference_peak_speed']:.2f} m/s)",
        f"solve time      median {sv['median']:.2f} ms, p95 {sv['p95']:.2f} ms, max {sv['max']:.2f} ms",
        f"control step    median {st['median']:.2f} ms, p95 {st['p95']:.2f} ms (estimate + corrections + solve + send)",
        f"estimator       position {e['position_rms'] * 1e3:.2f} mm RMS (raw {e['raw_position_rms'] * 1e3:.2f}), "
        f"velocity {e['velocity_rms'] * 1e3:.2f} mm/s RMS (raw {e['raw_velocity_rms'] * 1e3:.2f})",
        f"files           {summary['out']}",
    ]
    if summary.get("crash"):
        imp = summary.get("impact") or {}
        lines.insert(1, f"CRASH           the vehicle hit the ground at {imp.get('speed', float('nan')):.1f} m/s, "
                        f"tilt {imp.get('tilt_deg', float('nan')):.0f} deg (t = {imp.get('t', float('nan')):.2f} s)")
    print("\n".join(lines))


def fly_evaluated(setup: FlightSetup) -> tuple[EvaluatedFlight, dict]:
    """Run one flight and evaluate it: the evaluation and the summary `quadgp fly` prints."""
    pair, choice = open_flight(setup)
    with pair:
        pair.start()
        code = pair.wait(setup.timeout)
    try:
        evaluated = evaluate_flight(pair.paths.log, pair.paths.truth, pair.paths.offboard_out)
    except EvaluationError as exc:
        tail = pair.paths.offboard_log.read_text(errors="replace")[-1500:]
        raise FlyError(f"{exc}\noffboard exit code {code}; the end of its log:\n{tail}") from exc
    summary = evaluated.summary()
    summary.update(wall_time=pair.wall, out=str(pair.out), controller_note=choice.note,
                   max_speed=setup.max_speed if setup.mission is None else None,
                   mission=str(setup.mission) if setup.mission else f"lemniscate {setup.max_speed:g} m/s")
    return evaluated, summary


def fly(setup: FlightSetup, plot: str | None = "") -> dict:
    """Run one flight and return its summary (also written to OUT/summary.json)."""
    _, summary = fly_evaluated(setup)
    paths = FlightPaths.of(Path(summary["out"]))
    if plot is not None:
        from tools.plot_flight import plot_flight
        target = Path(plot) if plot else Path(summary["out"]) / "flight.png"
        plot_flight(paths.log, paths.truth, target)
        summary["plot"] = str(target)
    (Path(summary["out"]) / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    return summary


# -- command line ------------------------------------------------------------------------------
def configure(p) -> None:
    p.add_argument("--max-speed", type=float, default=8.0, help="peak speed of the lemniscate mission, m/s")
    p.add_argument("--mission", metavar="FILE", default=None, help="fly this mission file instead of the lemniscate")
    p.add_argument("--controller", choices=("auto", "nominal", "gp-full", "gp-ref"), default="auto",
                   help="auto: gp-ref with the shipped (or --model) GP model, nominal when there is none")
    p.add_argument("--model", metavar="FILE", default=None, help="GP model file for the gp controllers")
    p.add_argument("--settings", metavar="FILE", default=None, help="offboard settings TOML")
    p.add_argument("--allow-model-mismatch", action="store_true",
                   help="fly a GP model trained for another parameter set than --params (a warning is printed)")
    add_truth_options(p)
    p.add_argument("--noise", choices=("paper", "off"), default="paper", help="SITL measurement noise")
    p.add_argument("--seed", type=int, default=0, help="seed of the SITL noise (and of --drop-telemetry)")
    p.add_argument("--real-time", action="store_true", help="run the SITL in real time instead of lockstep")
    p.add_argument("--drop-telemetry", type=float, default=0.0, metavar="P",
                   help="TEST ONLY: the offboard process drops this share of ODOMETRY packets")
    p.add_argument("--sitl-arg", action="append", default=[], metavar="ARG",
                   help="extra argument for the SITL (repeat), e.g. --sitl-arg=--param --sitl-arg=COM_OBL_RC_ACT=4")
    p.add_argument("--out", metavar="DIR", default=None, help="where the files go (default flights/fly-<UTC time>)")
    p.add_argument("--plot", metavar="FILE.png", default="", help="the flight plot (default OUT/flight.png)")
    p.add_argument("--no-plot", action="store_true", help="no plot")
    p.add_argument("--timeout", type=float, default=600.0, help="wall seconds for the whole flight")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args) -> int:
    out = Path(args.out) if args.out else Path("flights") / time.strftime("fly-%Y%m%d-%H%M%S", time.gmtime())
    if not args.max_speed > 0:
        print("quadgp fly: --max-speed must be > 0 m/s", file=sys.stderr)
        return 2
    setup = FlightSetup(out=out, mission=Path(args.mission) if args.mission else None, max_speed=args.max_speed,
                        controller=args.controller, model=args.model, settings=args.settings,
                        params=args.params or default_params(args.fdm), fdm=args.fdm, noise=args.noise,
                        seed=args.seed, lockstep=not args.real_time, drop_telemetry=args.drop_telemetry,
                        wind=args.wind, gusts=args.gusts, sitl_args=list(args.sitl_arg), timeout=args.timeout,
                        offboard_args=["--allow-model-mismatch"] if args.allow_model_mismatch else [])
    try:
        summary = fly(setup, plot=None if args.no_plot else args.plot)
    except (FlyError, ProcessError) as exc:
        print(f"quadgp fly: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary, default=float))
    else:
        print_summary(summary)
    return exit_code(summary)


def exit_code(summary: dict) -> int:
    """0 only for a flight the offboard process completed (exit 0) and the truth saw end without
    a crash; 1 otherwise."""
    return 0 if summary["offboard_exit_code"] == 0 and not summary.get("crash") else 1

