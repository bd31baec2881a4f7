"""The `quadgp` command: one entry point, one module per subcommand.

Each subcommand module defines ``configure(parser)`` (its options) and ``run(args) -> int``.
Modules are imported only when their subcommand runs, so ``quadgp --help`` stays fast (torch
and casadi take a second to import).
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

os.environ.setdefault("MAVLINK20", "1")  # before anything imports pymavlink's mavutil

# name -> (module, one-line help). Add a subcommand by adding a line here and a module.
COMMANDS: dict[str, tuple[str, str]] = {
    "sim": ("tools.sim_cmd", "fly the SITL physics + rate controller: take-off, hover, steps, landing; print a summary"),
    "bench": ("tools.bench", "measure speeds: `bench physics` (native, JSBSim and rotorpy physics + rate controller steps/s), `bench gp`, `bench mpc` (per-step time of nominal, gp-full, gp-ref)"),
    "table": ("tools.table_cmd", "reproduce the paper's Table I (errors and optimisation times, ours beside the paper's)"),
    "sweep": ("tools.sweep_cmd", "reproduce the paper's Fig. 5 (error vs peak speed; local pool or Ray)"),
    "results": ("tools.results_cmd", "regenerate docs/results.md and its figures (table, Fig. 4, Fig. 5, a flight)"),
    "collect": ("tools.collect_cmd", "fly the nominal MPC through the SITL + offboard processes and write a GP dataset"),
    "train": ("tools.train_cmd", "train the GP residual model (dense -> sparse GP per axis) from a dataset"),
    "gp-extrapolation": ("tools.gp_extrapolation_cmd", "held-out R^2 of the GP beyond its training speeds (--fdm native|rotorpy): collect, train, score"),
    "gp-default": ("tools.gp_default_cmd", "regenerate the shipped GP model (collect with the paper's noise, train, score, Fig. 4)"),
    "params": ("tools.params_cmd", "vehicle parameter sets: `params from-rotorpy hummingbird -o FILE.toml` (converted from rotorpy's own module)"),
    "plot": ("tools.plot_cmd", "make a figure: `plot gp` (the paper's Fig. 4), ..."),
    "sitl": ("tools.sitl_cmd", "run the simulated quadrotor as a PX4-like MAVLink vehicle (same as `python -m sitl`)"),
    "mission": ("tools.mission_cmd", "missions over the GCS link: upload FILE, download -o FILE, clear, check FILE"),
    "fly": ("tools.fly_cmd", "fly a mission (default: the lemniscate at --max-speed) through SITL + offboard processes; summary vs ground truth"),
    "failsafe": ("tools.failsafe_cmd", "kill the companion at random moments of OFFBOARD flights (`failsafe kill`): does the vehicle brake upright and land?"),
    "offboard": ("tools.offboard_cmd", "run the offboard GP-MPC process (same as `python -m offboard`): mission, take-off, OFFBOARD flight, land"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="quadgp",
        description="quadgp: data-driven (GP) MPC for agile quadrotors over MAVLink.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module)
        # configure lazily only for the chosen command: see main()
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if argv and argv[0] not in ("-h", "--help"):
            parser.parse_args(argv)  # prints "invalid choice" and exits 2
        parser.print_help()
        return 0 if argv else 2
    name = argv[0]
    module_name, help_text = COMMANDS[name]
    if name == "offboard":                  # the process by hand: as `python -m offboard` (offboard/__init__.py)
        from offboard import one_blas_thread  # noqa: PLC0415
        one_blas_thread()
    module = importlib.import_module(module_name)
    sub = argparse.ArgumentParser(prog=f"quadgp {name}", description=getattr(module, "DESCRIPTION", help_text),
                                  formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    module.configure(sub)
    args = sub.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
