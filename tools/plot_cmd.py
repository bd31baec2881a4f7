"""`quadgp plot KIND ...`: figures. One subcommand per figure, each in its own module.

Add a figure by adding a line to PLOTS and a module with ``configure(parser)`` and
``run(args) -> int`` (the same contract as the top-level subcommands); it is imported only when
chosen, so matplotlib loads only for plots.
"""
from __future__ import annotations

import argparse
import importlib

DESCRIPTION = "Make a figure (PNG/PDF/SVG by the output file's extension)."

# name -> (module, one-line help)
PLOTS: dict[str, tuple[str, str]] = {
    "gp": ("tools.plot_gp", "the paper's Fig. 4: per axis the data, the dense GP and the sparse GP with its 2-sigma band"),
    "flight": ("tools.plot_flight", "a flight log: top view of reference and flown path, position error over time"),
}


def configure(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="plot", metavar="KIND", required=True)
    for name, (module, help_text) in PLOTS.items():
        sp = sub.add_parser(name, help=help_text, description=help_text,
                            formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        # each figure's options are its own; importing its module here is cheap (no matplotlib
        # at import time by convention: import it inside run())
        importlib.import_module(module).configure(sp)
        sp.set_defaults(_plot_module=module)


def run(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display needed
    return int(importlib.import_module(args._plot_module).run(args) or 0)
