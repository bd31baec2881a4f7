"""`quadgp fly`: one flight end to end, through the real SITL and offboard processes.

Starts an offboard process (listening first, so no telemetry is lost) and a SITL process in
lockstep on free local UDP ports, uploads the mission (default: the paper's lemniscate at
``--max-speed``, as standard mission items), flies it, stops both processes (the SITL writes its
ground-truth log when stopped) and prints a summary evaluated against the SITL's ground truth:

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
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

DESCRIPTION = ("Fly one mission through real SITL and offboard processes (lockstep): default the paper's "
               "lemniscate at --max-speed; print RMS/mean error against the SITL's ground truth, peak speed, "
               "solve and control-step times; write a plot.")
REPO = Path(__file__).resolve().parents[1]


class FlyError(RuntimeError):
    """The flight could not be run or evaluated; the message says what to do."""


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def default_controller() -> tuple[str, str | None, str]:
    """gp-ref with the shipped GP model when there is one; else nominal, and say so."""
    from models import gp
    path = gp.default_model_path()
    if path.is_file():
        return "gp-ref", str(path), f"gp-ref with the shipped model {path.name}"
    return "nominal", None, "nominal (no GP model is shipped yet: pass --model FILE for gp-ref)"


@dataclass
class FlightSetup:
    out: Path
    mission: Path | None = None          # None: the lemniscate at max_speed
    max_speed: float = 8.0
    controller: str = "auto"
    model: str | None = None
    settings: str | None = None
    params: str = "hummingbird"
    noise: str = "paper"
    seed: int = 0
    lockstep: bool = True
    drop_telemetry: float = 0.0
    sitl_args: list[str] = field(default_factory=list)
    offboard_args: list[str] = field(default_factory=list)
    offboard_port: int | None = None
    gcs_port: int | None = None
    timeout: float = 600.0               # wall s for the whole flight
    arm: bool = True                     # False: the offboard process waits for a ground station to arm


class Flight:
    """The two processes of one flight; a context manager that always stops them."""

    def __init__(self, setup: FlightSetup):
        self.s = setup
        self.out = Path(setup.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.offboard: subprocess.Popen | None = None
        self.sitl: subprocess.Popen | None = None
        self.controller, self.model, self.controller_note = self._controller()
        self.paths = {k: self.out / v for k, v in dict(
            mission="mission.waypoints", log="flight.npz", tlog="flight.tlog", truth="truth.npz",
            sitl_log="sitl.log", offboard_log="offboard.log", offboard_out="offboard.out").items()}
        self.wall = 0.0

    def _controller(self):
        s = self.s
        if s.controller == "auto":
            if s.model:
                return "gp-ref", s.model, "gp-ref"
            return default_controller()
        return s.controller, s.model, s.controller

    def write_mission(self) -> Path:
        from models.mission import MissionFileError, read_mission, write_mission
        from models.params import load_params
        dst = self.paths["mission"]
        if self.s.mission is not None:
            try:
                items = read_mission(self.s.mission)
            except MissionFileError as exc:
                raise FlyError(str(exc)) from exc
        else:
            from tools.missions import lemniscate_mission
            items = lemniscate_mission(load_params(self.s.params), self.s.max_speed)
        write_mission(dst, items)
        return dst

    def _env(self) -> dict:
        return dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")

    def start(self) -> None:
        s = self.s
        p_off = s.offboard_port or free_udp_port()
        p_gcs = s.gcs_port or free_udp_port()
        mission = self.write_mission()
        off = [sys.executable, "-m", "offboard", "--connect", f"udpin:127.0.0.1:{p_off}", "--mission", str(mission),
               "--controller", self.controller, "--params", s.params, "--log", str(self.paths["log"]),
               "--tlog", str(self.paths["tlog"]), "--seed", str(s.seed)]
        if s.arm:
            off.append("--arm")
        if self.model:
            off += ["--model", self.model]
        if s.settings:
            off += ["--settings", s.settings]
        if s.drop_telemetry:
            off += ["--drop-telemetry", str(s.drop_telemetry)]
        off += s.offboard_args
        sitl = [sys.executable, "-m", "sitl", "--offboard", f"udpout:127.0.0.1:{p_off}", "--gcs",
                f"udpout:127.0.0.1:{p_gcs}", "--vehicle", s.params, "--noise", s.noise, "--seed", str(s.seed),
                "--truth-log", str(self.paths["truth"])]
        if s.lockstep:
            sitl.append("--lockstep")
        sitl += s.sitl_args
        self.t_start = time.monotonic()
        # the offboard process first: it binds its port before the SITL sends the first packet
        with open(self.paths["offboard_log"], "wb") as err, open(self.paths["offboard_out"], "wb") as out:
            self.offboard = subprocess.Popen(off, cwd=REPO, env=self._env(), stdin=subprocess.DEVNULL,
                                             stdout=out, stderr=err)
        self._wait_for_text(self.paths["offboard_log"], "listening on", 120.0, self.offboard, "offboard")
        with open(self.paths["sitl_log"], "wb") as err:
            self.sitl = subprocess.Popen(sitl, cwd=REPO, env=self._env(), stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL, stderr=err)

    def _wait_for_text(self, path: Path, text: str, timeout: float, proc, name: str) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if text in path.read_text(errors="replace"):
                return
            if proc.poll() is not None:
                raise FlyError(f"the {name} process exited with code {proc.returncode} before it was ready:\n"
                               + path.read_text(errors="replace")[-2000:])
            time.sleep(0.05)
        raise FlyError(f"the {name} process was not ready within {timeout:g} s (see {path})")

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the offboard process to end its flight; its exit code."""
        timeout = self.s.timeout if timeout is None else timeout
        try:
            return self.offboard.wait(timeout)
        except subprocess.TimeoutExpired as exc:
            raise FlyError(f"the flight did not end within {timeout:g} s wall; see {self.paths['offboard_log']} "
                           f"and {self.paths['sitl_log']}") from exc

    def stop(self) -> None:
        """SIGTERM both (the SITL writes its truth log on the way out), then SIGKILL what lingers."""
        for proc in (self.offboard, self.sitl):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in (self.offboard, self.sitl):
            if proc is None:
                continue
            try:
                proc.wait(15.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
        self.wall = time.monotonic() - getattr(self, "t_start", time.monotonic())

    def __enter__(self) -> "Flight":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


# -- evaluation ----------------------------------------------------------------------------------
def load_truth(path: Path) -> dict:
    if not Path(path).is_file():
        raise FlyError(f"no truth log at {path}: the SITL did not write one (see its log)")
    with np.load(path, allow_pickle=False) as z:
        d = {k: z[k] for k in z.files}
    for k in ("t", "x"):
        if k not in d:
            raise FlyError(f"{path}: not a SITL truth log (no {k!r})")
    return d


def _at(t_truth: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the truth row at each time (the nearest; both logs share simulated time)."""
    i = np.clip(np.searchsorted(t_truth, t), 1, len(t_truth) - 1)
    return np.where(np.abs(t_truth[i - 1] - t) <= np.abs(t_truth[i] - t), i - 1, i)


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1)))) if len(e) else math.nan


def _stats(x: np.ndarray, scale: float = 1e3) -> dict:
    if len(x) == 0:
        return {"median": math.nan, "p95": math.nan, "max": math.nan}
    return {"median": float(np.median(x)) * scale, "p95": float(np.percentile(x, 95)) * scale,
            "max": float(np.max(x)) * scale}


def evaluate(flight_log: Path, truth_log: Path) -> dict:
    """The summary numbers (see the module docstring); times in ms, errors in m."""
    from offboard.flightlog import load_flight_log
    f = load_flight_log(flight_log)
    tr = load_truth(truth_log)
    meta = f["meta"]
    t0, dur = meta.get("ref_t0"), meta.get("ref_duration")
    if t0 is None or dur is None or len(f["t"]) == 0:
        raise FlyError(f"{flight_log}: the reference was never flown (no ref_t0); see the offboard log")
    t = f["t"]
    win = (t >= t0 - 1e-9) & (t <= t0 + dur + 1e-9)
    tt, xt = tr["t"], tr["x"]
    k = _at(tt, t[win])
    if np.max(np.abs(tt[k] - t[win]), initial=0.0) > 0.011:
        raise FlyError("flight and truth logs do not share times (more than one truth sample apart)")
    e = xt[k, 0:3] - f["x_ref"][win, 0:3]
    track = f["phase"] == 2
    # estimator against truth vs the raw measurements against truth (tracking window, every packet)
    mt, meas = f["meas_t"], f["meas"]
    mwin = (mt >= t0) & (mt <= t0 + dur) & (f["meas_outcome"] != 6)
    km = _at(tt, mt[mwin])
    exact = np.abs(tt[km] - mt[mwin]) < 1e-6
    raw_p = meas[mwin][exact, 0:3] - xt[km[exact], 0:3]
    raw_v = meas[mwin][exact, 7:10] - xt[km[exact], 7:10]
    est_p = f["x_est"][win, 0:3] - xt[k, 0:3]
    est_v = f["x_est"][win, 7:10] - xt[k, 7:10]
    events = [e_["text"] for e_ in f["events"]]
    return {
        "rms_error": _rms(e),
        "mean_error": float(np.mean(np.linalg.norm(e, axis=1))) if len(e) else math.nan,
        "max_error": float(np.max(np.linalg.norm(e, axis=1))) if len(e) else math.nan,
        "window": [float(t0), float(t0 + dur)],
        "peak_speed": float(np.max(np.linalg.norm(xt[k, 7:10], axis=1))) if len(k) else math.nan,
        "reference_peak_speed": float(np.max(np.linalg.norm(f["x_ref"][win, 7:10], axis=1))) if win.any() else math.nan,
        "solve_time_ms": _stats(f["solve_time"][track]),
        "step_time_ms": _stats(f["step_time"][track]),
        "control_steps": int(track.sum()),
        "fallback_steps": int(np.sum(f["fallback"][track] > 0)),
        "solver_failures": int(np.sum(~f["cmd_ok"][track])),
        "estimator": {"position_rms": _rms(est_p), "velocity_rms": _rms(est_v),
                      "raw_position_rms": _rms(raw_p), "raw_velocity_rms": _rms(raw_v)},
        "controller": meta.get("controller"), "model": meta.get("model"),
        "offboard_exit_code": meta.get("exit_code"), "events": events,
        "truth_events": json.loads(str(tr["events"])) if "events" in tr else [],
    }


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
    print("\n".join(lines))


def fly(setup: FlightSetup, plot: str | None = "") -> dict:
    """Run one flight and return its summary (also written to OUT/summary.json)."""
    with Flight(setup) as flight:
        flight.start()
        code = flight.wait()
    try:
        summary = evaluate(flight.paths["log"], flight.paths["truth"])
    except FlyError as exc:
        tail = flight.paths["offboard_log"].read_text(errors="replace")[-1500:]
        raise FlyError(f"{exc}\noffboard exit code {code}; the end of its log:\n{tail}") from exc
    summary.update(offboard_exit_code=code, wall_time=flight.wall, out=str(flight.out),
                   controller_note=flight.controller_note, max_speed=setup.max_speed if setup.mission is None else None,
                   mission=str(setup.mission) if setup.mission else f"lemniscate {setup.max_speed:g} m/s")
    if plot is not None:
        from tools.plot_flight import plot_flight
        target = Path(plot) if plot else flight.out / "flight.png"
        plot_flight(flight.paths["log"], flight.paths["truth"], target)
        summary["plot"] = str(target)
    (flight.out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
    return summary


# -- tools.experiments backend ("processes") -------------------------------------------------
def fly_spec(spec, offboard_port: int | None = None, gcs_port: int | None = None) -> dict:
    """One FlightSpec through the processes: the time series tools.experiments wants."""
    from offboard.flightlog import load_flight_log
    opts = spec.option_dict
    model = spec.model
    if spec.controller != "nominal" and model is None:
        _, model, _ = default_controller()
        if model is None:
            raise FlyError(f"{spec.controller} needs a GP model and none is shipped: give FlightSpec.model")
    with tempfile.TemporaryDirectory(prefix="quadgp-fly-") as tmp:
        setup = FlightSetup(out=Path(opts.get("out", tmp)), max_speed=spec.max_speed, controller=spec.controller,
                            model=model, params=spec.params, noise=spec.noise, seed=spec.seed,
                            settings=opts.get("settings"), offboard_port=offboard_port, gcs_port=gcs_port)
        summary = fly(setup, plot=None)
        f = load_flight_log(setup.out / "flight.npz")
        tr = load_truth(setup.out / "truth.npz")
        t0, t1 = summary["window"]
        win = (f["t"] >= t0 - 1e-9) & (f["t"] <= t1 + 1e-9)
        k = _at(tr["t"], f["t"][win])
        track = f["phase"] == 2
        return {"t": f["t"][win], "p": tr["x"][k, 0:3], "p_ref": f["x_ref"][win, 0:3], "v": tr["x"][k, 7:10],
                "solve_times": list(f["solve_time"][track]), "solver_failures": summary["solver_failures"],
                "step_time_median_ms": summary["step_time_ms"]["median"],
                "step_time_p95_ms": summary["step_time_ms"]["p95"]}


# -- command line ------------------------------------------------------------------------------
def configure(p) -> None:
    p.add_argument("--max-speed", type=float, default=8.0, help="peak speed of the lemniscate mission, m/s")
    p.add_argument("--mission", metavar="FILE", default=None, help="fly this mission file instead of the lemniscate")
    p.add_argument("--controller", choices=("auto", "nominal", "gp-full", "gp-ref"), default="auto",
                   help="auto: gp-ref with the shipped (or --model) GP model, nominal when there is none")
    p.add_argument("--model", metavar="FILE", default=None, help="GP model file for the gp controllers")
    p.add_argument("--settings", metavar="FILE", default=None, help="offboard settings TOML")
    p.add_argument("--params", default="hummingbird", help="vehicle parameter set")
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
                        controller=args.controller, model=args.model, settings=args.settings, params=args.params,
                        noise=args.noise, seed=args.seed, lockstep=not args.real_time,
                        drop_telemetry=args.drop_telemetry, sitl_args=list(args.sitl_arg), timeout=args.timeout)
    try:
        summary = fly(setup, plot=None if args.no_plot else args.plot)
    except FlyError as exc:
        print(f"quadgp fly: {exc}", file=sys.stderr)
        return 1
    if args.json:
        print(json.dumps(summary, default=float))
    else:
        print_summary(summary)
    return 0 if summary["offboard_exit_code"] == 0 else 1

