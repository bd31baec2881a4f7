"""The sections of the results page (`quadgp results --sections/--skip`), each timed apart, and
the two that fly beyond native Table I and Fig. 5: Table I on rotorpy's truth and the wind row.

A section is run or skipped as a whole; the page gives each run section's wall time and says of
a skipped one that it was not run in this generation (never an old number beside new ones).
"""
from __future__ import annotations

import argparse
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

from tools import experiments as ex

# The page's sections, in page order. "gp" (the native GP collected and trained in the run) is
# not a section of its own: it is timed apart, and run when a section needs it.
SECTIONS = ("table", "fig4", "fig5", "flight", "rotorpy", "wind")
TITLES = {"gp": "native GP (collect + train)", "table": "Table I (native truth)", "fig4": "Fig. 4 (GP plot)",
          "fig5": "Fig. 5 (sweep)", "flight": "flight plot", "rotorpy": "Table I on rotorpy's truth (GP trained there)",
          "wind": "wind row"}
NEEDS_GP = ("table", "fig4", "fig5", "wind")       # sections that fly (or draw) the native GP
NEEDS = {"flight": "table"}                        # the flight plot draws the table's flights


class SectionError(ValueError):
    """--sections / --skip name something the page does not have, or an impossible choice."""


def choose(sections: str, skip: str) -> tuple[str, ...]:
    """The sections to run, in page order, from --sections (comma list or 'all') and --skip."""
    def names(text: str) -> list[str]:
        out = [w.strip() for w in text.split(",") if w.strip()]
        bad = [w for w in out if w not in SECTIONS]
        if bad:
            raise SectionError(f"unknown section(s) {bad}: choose from {', '.join(SECTIONS)} (or all)")
        return out
    wanted = set(SECTIONS) if sections.strip() == "all" else set(names(sections))
    wanted -= set(names(skip))
    for section, needed in NEEDS.items():
        if section in wanted and needed not in wanted:
            raise SectionError(f"section {section!r} draws the flights of {needed!r}: run {needed!r} too, or skip {section!r}")
    if not wanted:
        raise SectionError("no section left to run")
    return tuple(s for s in SECTIONS if s in wanted)


@dataclass
class Timer:
    """Wall seconds (and process CPU seconds) per section of one generation of the page."""
    wall: dict[str, float] = field(default_factory=dict)
    cpu: dict[str, float] = field(default_factory=dict)

    @contextmanager
    def section(self, name: str) -> Iterator[None]:
        w0, c0 = time.perf_counter(), time.process_time()
        try:
            yield
        finally:
            self.wall[name] = self.wall.get(name, 0.0) + time.perf_counter() - w0
            self.cpu[name] = self.cpu.get(name, 0.0) + time.process_time() - c0

    def markdown(self, run: Sequence[str]) -> list[str]:
        lines = ["| section | wall time [min] | run |", "|---|---|---|"]
        for name in ("gp", *SECTIONS):
            if name in self.wall:
                lines.append(f"| {TITLES[name]} | {self.wall[name] / 60:.1f} | yes |")
            elif name in SECTIONS and name not in run:
                lines.append(f"| {TITLES[name]} | – | skipped (`--skip {name}`) |")
        lines += ["", "Wall times on a shared machine (the flights' subprocesses included); the main process's "
                  "CPU time is in the raw data (results_sections.json)."]
        return lines


# --------------------------------------------------------------------------------------------
# The wind row: gp-ref and nominal at 8 m/s, calm and in wind, without and with offset-free
# --------------------------------------------------------------------------------------------
WIND = (3.0, 0.0, 0.0)      # m/s ENU: issue #14's mean wind
GUSTS = 1.0                 # m/s per axis, Gauss-Markov
WIND_SPEED = 8.0            # m/s peak of the lemniscate
WIND_CONTROLLERS = ("nominal", "gp-ref")
SETTINGS_DEFAULT, SETTINGS_OFFSET_FREE = "default", "offset-free"


def offset_free_settings(path: Path) -> Path:
    """offboard/settings/default.toml with only `offset_free = true`, written to path (checked by
    the settings loader, so a renamed key fails here rather than silently flying the default)."""
    from offboard.mpc import MPCSettings  # noqa: PLC0415
    from offboard.settings import DEFAULT_SETTINGS  # noqa: PLC0415
    text = Path(DEFAULT_SETTINGS).read_text()
    if text.count("offset_free = false") != 1:
        raise SectionError(f"{DEFAULT_SETTINGS}: expected one `offset_free = false` line to turn on")
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text.replace("offset_free = false", "offset_free = true"))
    if not MPCSettings.load(path).offset_free:
        raise SectionError(f"{path}: offset_free did not read back as true")
    return path.resolve()


def wind_specs(model: str | None, backend: str, seeds: Sequence[int], offset_free: Path) -> list[ex.FlightSpec]:
    specs = []
    for setting in (SETTINGS_DEFAULT, SETTINGS_OFFSET_FREE):
        options = ex.make_options(settings=str(offset_free)) if setting == SETTINGS_OFFSET_FREE else ()
        for wind, gusts in ((None, 0.0), (WIND, GUSTS)):
            for c in WIND_CONTROLLERS:
                for seed in seeds:
                    specs.append(ex.FlightSpec(c, WIND_SPEED, "paper", seed, model=model, wind=wind, gusts=gusts,
                                               backend=backend, options=options))
    return specs


def setting_of(r: ex.FlightResult) -> str:
    return SETTINGS_OFFSET_FREE if r.spec.option_dict.get("settings") else SETTINGS_DEFAULT


@dataclass
class WindRow:
    results: list[ex.FlightResult]

    def rms_mm(self, controller: str, setting: str, windy: bool) -> float:
        v = [r.rms_error for r in self.results if r.ok and r.spec.controller == controller
             and setting_of(r) == setting and r.spec.windy == windy]
        return 1e3 * sum(v) / len(v) if v else float("nan")

    def failed(self) -> int:
        return sum(not r.ok for r in self.results)

    def markdown(self) -> list[str]:
        seeds = sorted({r.spec.seed for r in self.results})
        synthetic = any(r.spec.backend == "synthetic" for r in self.results)
        lines = ["**SYNTHETIC BACKEND: these numbers are random, not flight results.**", ""] if synthetic else []
        lines += [f"Lemniscate to {WIND_SPEED:g} m/s, the paper's noise, seed(s) {', '.join(map(str, seeds))}, backend "
                 f"`{self.results[0].spec.backend if self.results else '?'}`, the native truth and the GP of Table I; "
                 f"wind: {','.join(f'{v:g}' for v in WIND)} m/s (E,N,U) mean + {GUSTS:g} m/s Gauss-Markov gusts per "
                 "axis (`--wind 3,0,0 --gusts 1`). offset-free: `offboard/settings/default.toml` with "
                 "`[mpc] offset_free = true` (docs/mpc.md); default: `offset_free = false`.", "",
                 "| controller | settings | calm RMS [mm] | wind + gusts RMS [mm] | wind / calm |", "|---|---|---|---|---|"]
        for c in WIND_CONTROLLERS:
            for s in (SETTINGS_DEFAULT, SETTINGS_OFFSET_FREE):
                calm, windy = self.rms_mm(c, s, False), self.rms_mm(c, s, True)
                lines.append(f"| {c} | {s} | {calm:.1f} | {windy:.1f} | {windy / calm:.2f} x |")
        lines += ["", "Claims of issue #14, checked on these numbers:", ""]
        for ok, text in self.checks():
            lines.append(f"- [{'x' if ok else ' '}] {text}")
        if self.failed():
            lines.append(f"- {self.failed()} flight(s) failed: they are left out of the means above")
        return lines

    def checks(self) -> list[tuple[bool, str]]:
        out = []
        for s in (SETTINGS_DEFAULT, SETTINGS_OFFSET_FREE):
            calm, windy = self.rms_mm("gp-ref", s, False), self.rms_mm("gp-ref", s, True)
            ratio = windy / calm
            out.append((bool(ratio <= 1.3), f"gp-ref ({s}) in wind within 1.3x of its calm RMS: "
                                             f"{windy:.1f} / {calm:.1f} mm = {ratio:.2f} x"))
        nom = self.rms_mm("nominal", SETTINGS_OFFSET_FREE, True)
        out.append((bool(nom < 124.0), f"nominal with the offset-free correction in wind better than 124 mm "
                                       f"(the issue's measurement without it, mean wind only): {nom:.1f} mm"))
        return out

    def to_dict(self) -> dict:
        return {"wind": WIND, "gusts": GUSTS, "max_speed": WIND_SPEED,
                "rms_mm": {f"{c} {s} {'wind' if w else 'calm'}": self.rms_mm(c, s, w)
                           for c in WIND_CONTROLLERS for s in (SETTINGS_DEFAULT, SETTINGS_OFFSET_FREE)
                           for w in (False, True)},
                "checks": [{"passed": ok, "text": t} for ok, t in self.checks()],
                "flights": [r.to_dict() for r in self.results]}


def run_wind(args: argparse.Namespace, model: str | None) -> WindRow:
    """The wind row's flights, one at a time; the offset-free settings file lives while they fly."""
    import tempfile  # noqa: PLC0415
    seeds = list(range(args.wind_seeds))
    with tempfile.TemporaryDirectory(prefix="quadgp-wind-") as tmp:
        specs = wind_specs(model, args.backend, seeds, offset_free_settings(Path(tmp) / "offset_free.toml"))
        return WindRow(ex.run_flights(specs, workers=1, progress=not args.no_progress, desc="wind"))


# --------------------------------------------------------------------------------------------
# What each part of the stack is given, per truth
# --------------------------------------------------------------------------------------------
KNOWLEDGE = """\
## What each part of the stack is given

| truth | part | given | not given |
|---|---|---|---|
| native (`sitl/aero.py`, RotorS law; set `hummingbird`) | nominal MPC | the `hummingbird` set: mass, inertia, arm geometry, thrust/torque constants, limits | any drag (the paper's nominal) |
| native | Kalman filter | the same set's rotor-drag law (`drag_model = "analytic"`): **the truth's own law and coefficient**, the commanded thrust and rates, the paper's noise model | the wind, the gusts |
| native | GP | (air-relative body velocity, eq. 8 label) pairs from the nominal MPC's flights on that truth (`quadgp collect`, labels from the filter's estimate) | the drag law, its coefficient, any flight of the table |
| rotorpy (UPenn's `Multirotor`: rotor drag, parasitic drag, inflow, translational lift) | nominal MPC | the `rotorpy_hummingbird` set converted from rotorpy's own module (`quadgp params from-rotorpy`): mass, inertia, arm geometry, thrust/torque constants, rotor order and spin, limits | any of rotorpy's aerodynamics (the set's drag coefficients are 0) |
| rotorpy | Kalman filter | the same set: its drag law is empty, so no wind estimate; the disturbance state b takes all of rotorpy's drag | rotorpy's aerodynamics |
| rotorpy | GP | (body velocity, label) pairs from the nominal MPC's flights on rotorpy, collected and trained in this run (`tools/truth_gp.py`: `quadgp collect --fdm rotorpy`, `quadgp train`) | rotorpy's aerodynamic laws and coefficients, any flight of the table |

In both truths the rate controller, mixer, motor model and sensors in front of the dynamics are
quadgp's own (sitl/); with `--fdm rotorpy` rotorpy receives rotor speed commands and supplies the
motor lag and every aerodynamic force (docs/sitl-physics.md).
"""
