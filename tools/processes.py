"""The one launcher of a SITL + offboard process pair on local UDP ports, and the free-port helper.

Used by `quadgp fly`, `quadgp collect`, the experiments' ``processes`` backend and the tests'
helpers (tests/processes.py). Every flight has its own output folder holding its mission, flight
log, tlog, truth log, the two processes' stderr (``offboard.log``, ``sitl.log``) and the offboard
process's stdout (``offboard.out``: its one-line JSON summary, read by tools.evaluation).

Start order: the offboard process first, and the SITL only once the offboard says it is
listening. The other order loses what the SITL sends before its peer listens: in lockstep it
runs to its first sync instant at once and then waits (repeating that instant once a wall
second), so the first ODOMETRY packets go nowhere and the filter starts from a later one (which
ones depends on wall-clock timing); in real time the loss goes on for as long as the offboard
process takes to start.
"""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STOP_TIMEOUT = 15.0      # wall s between SIGTERM and SIGKILL (the SITL writes its truth log on SIGTERM)
READY_TIMEOUT = 120.0    # wall s for the offboard process to open its link (imports, settings, model)


class ProcessError(RuntimeError):
    """A process could not be started or did not finish as it should; the message says what to do."""


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that was free a moment ago (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def process_env() -> dict[str, str]:
    """The environment of a launched process: MAVLink 2, unbuffered output, one BLAS / OpenMP
    thread (parallel flights must not fight over cores, and reductions must not depend on the
    thread count)."""
    return dict(os.environ, MAVLINK20="1", PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1",
                OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")


def flags(**options) -> list[str]:
    """Options as command-line flags: underscores -> dashes, True -> bare flag, False / None ->
    left out, lists -> the flag repeated; ``--flag=value`` so values such as "-33.9,151.2" stay values."""
    out: list[str] = []
    for key, value in options.items():
        flag = "--" + key.replace("_", "-")
        if value is True:
            out.append(flag)
        elif value is False or value is None:
            continue
        elif isinstance(value, (list, tuple)):
            out += [f"{flag}={v}" for v in value]
        else:
            out.append(f"{flag}={value}")
    return out


def parse_wind(text: str) -> tuple[float, float, float]:
    """``E,N,U`` (m/s, world ENU) as a wind vector; a ValueError that says the format otherwise."""
    try:
        vals = tuple(float(v) for v in str(text).split(","))
    except ValueError:
        vals = ()
    if len(vals) != 3 or not all(abs(v) < 1e3 for v in vals):   # also refuses nan and inf
        raise ValueError(f"wind must be E,N,U in m/s (three finite numbers, e.g. 3,0,0), got {text!r}")
    return vals  # type: ignore[return-value]


def parse_gusts(text: str) -> float:
    """A gust standard deviation in m/s (>= 0)."""
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0.0 <= v < 1e3:
        raise ValueError(f"gusts must be a standard deviation >= 0 in m/s (e.g. 1), got {text!r}")
    return v


def add_truth_options(p, who: str = "the SITL's") -> None:
    """The options that describe the truth a flight flies in (--params, --fdm, --wind, --gusts),
    worded once for every command that takes them (`quadgp fly`, `table`, `sweep`)."""
    from sitl.simulator import FDM_DEFAULT_PARAMS, FDMS  # noqa: PLC0415
    p.add_argument("--params", default=None,
                   help="vehicle parameter set (name or TOML path); default: the --fdm's own "
                        f"({', '.join(f'{k}: {v}' for k, v in FDM_DEFAULT_PARAMS.items())})")
    p.add_argument("--fdm", choices=FDMS, default="native",
                   help=f"{who} flight dynamics (rotorpy needs pip install -e '.[rotorpy]')")
    p.add_argument("--wind", type=parse_wind, default=None, metavar="E,N,U",
                   help=f"{who} mean wind, m/s world ENU, e.g. 3,0,0 (default calm)")
    p.add_argument("--gusts", type=parse_gusts, default=0.0, metavar="SIGMA",
                   help="Gauss-Markov gusts on top of --wind, standard deviation per axis, m/s (1 s correlation)")


def sitl_command(offboard_port: int | None = None, gcs_port: int | None = None, **options) -> list[str]:
    """``python -m sitl`` sending to the offboard and ground-station ports on 127.0.0.1."""
    cmd = [sys.executable, "-m", "sitl"]
    for name, port in (("offboard", offboard_port), ("gcs", gcs_port)):
        if port is not None:
            cmd.append(f"--{name}=udpout:127.0.0.1:{port}")
    return cmd + flags(**options)


def start_process(cmd: list[str], stderr: Path, stdout: Path | None = None) -> subprocess.Popen:
    """Start cmd in the repository with :func:`process_env`; stderr (and stdout, else discarded) to files."""
    with open(stderr, "wb") as err, (open(stdout, "wb") if stdout else open(os.devnull, "wb")) as out:
        return subprocess.Popen(cmd, cwd=REPO, env=process_env(), stdin=subprocess.DEVNULL, stdout=out, stderr=err)


def stop_process(proc: subprocess.Popen | None, timeout: float = STOP_TIMEOUT) -> int | None:
    """SIGTERM, wait up to timeout, then SIGKILL. Returns the exit code (None: never started)."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
    return proc.returncode


def wait_for_text(path: Path, text: str, proc: subprocess.Popen, name: str, timeout: float = READY_TIMEOUT) -> None:
    """Wait until the process's log file holds text; ProcessError if it exits or times out first."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if text in path.read_text(errors="replace"):
            return
        if proc.poll() is not None:
            raise ProcessError(f"the {name} process exited with code {proc.returncode} before it was ready:\n"
                               + path.read_text(errors="replace")[-2000:])
        time.sleep(0.05)
    raise ProcessError(f"the {name} process was not ready within {timeout:g} s (see {path})")


def _as_file(name: str | None, suffixes: tuple[str, ...]) -> str | None:
    """A file argument as an absolute path; a bundled name (a parameter set, "analytic") as given."""
    if name is None:
        return None
    path = Path(name)
    return str(path.resolve()) if path.exists() or path.suffix in suffixes else name


@dataclass
class PairSetup:
    """What the two processes of one flight are started with."""

    out: Path                            # the flight's own folder (created)
    controller: str = "nominal"          # an explicit one (offboard.settings.choose_controller settles "auto")
    model: str | None = None
    settings: str | None = None
    params: str = "hummingbird"
    fdm: str = "native"                  # the SITL's flight dynamics (sitl.simulator.FDMS)
    noise: str = "paper"
    seed: int = 0
    lockstep: bool = True
    arm: bool = True                     # False: the offboard process waits for a ground station to arm
    drop_telemetry: float = 0.0
    wind: tuple[float, float, float] | None = None   # SITL mean wind, m/s world ENU (None: calm)
    gusts: float = 0.0                   # SITL gust standard deviation per axis, m/s (Gauss-Markov)
    sitl_args: list[str] = field(default_factory=list)
    offboard_args: list[str] = field(default_factory=list)
    offboard_port: int | None = None     # None: a free port
    gcs_port: int | None = None

    def __post_init__(self) -> None:
        # the processes run in the repository (cwd=REPO): a file named relative to where the
        # user typed the command is made absolute here, or it would be looked for there
        self.out = Path(self.out).resolve()
        self.settings = _as_file(self.settings, (".toml",))
        self.model = _as_file(self.model, (".npz", ".json"))
        self.params = _as_file(self.params, (".toml",))


@dataclass(frozen=True)
class FlightPaths:
    """The files of one flight, in its folder."""

    mission: Path
    log: Path
    tlog: Path
    truth: Path
    sitl_log: Path
    offboard_log: Path
    offboard_out: Path

    @staticmethod
    def of(out: Path) -> "FlightPaths":
        return FlightPaths(mission=out / "mission.waypoints", log=out / "flight.npz", tlog=out / "flight.tlog",
                           truth=out / "truth.npz", sitl_log=out / "sitl.log", offboard_log=out / "offboard.log",
                           offboard_out=out / "offboard.out")


class ProcessPair:
    """The SITL and offboard processes of one flight; a context manager that always stops them.
    Write the mission to ``paths.mission`` before :meth:`start`."""

    def __init__(self, setup: PairSetup):
        self.setup = setup
        self.out = Path(setup.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.paths = FlightPaths.of(self.out)
        self.offboard: subprocess.Popen | None = None
        self.sitl: subprocess.Popen | None = None
        self.wall = 0.0
        self._t_start: float | None = None

    def commands(self, offboard_port: int, gcs_port: int) -> tuple[list[str], list[str]]:
        s, p = self.setup, self.paths
        off = [sys.executable, "-m", "offboard"] + flags(
            connect=f"udpin:127.0.0.1:{offboard_port}", mission=p.mission, controller=s.controller,
            params=s.params, log=p.log, tlog=p.tlog, seed=s.seed, arm=s.arm, model=s.model, settings=s.settings,
            drop_telemetry=s.drop_telemetry or None) + list(s.offboard_args)
        sitl = sitl_command(offboard_port, gcs_port, vehicle=s.params, fdm=s.fdm, noise=s.noise, seed=s.seed,
                            truth_log=p.truth, lockstep=s.lockstep,
                            wind=",".join(f"{v:g}" for v in s.wind) if s.wind else None,
                            gusts=s.gusts or None) + list(s.sitl_args)
        return off, sitl

    def start(self) -> None:
        s = self.setup
        off, sitl = self.commands(s.offboard_port or free_udp_port(), s.gcs_port or free_udp_port())
        self._t_start = time.monotonic()
        self.offboard = start_process(off, self.paths.offboard_log, stdout=self.paths.offboard_out)
        wait_for_text(self.paths.offboard_log, "listening on", self.offboard, "offboard")
        self.sitl = start_process(sitl, self.paths.sitl_log)

    def wait(self, timeout: float) -> int:
        """Wait for the offboard process to end its flight; its exit code."""
        try:
            return self.offboard.wait(timeout)
        except subprocess.TimeoutExpired as exc:
            raise ProcessError(f"the flight did not end within {timeout:g} s wall; see {self.paths.offboard_log} "
                               f"and {self.paths.sitl_log}") from exc

    def stop(self) -> None:
        """SIGTERM both (the SITL writes its truth log on the way out), then SIGKILL what lingers."""
        for proc in (self.offboard, self.sitl):
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in (self.offboard, self.sitl):
            stop_process(proc)
        if self._t_start is not None:
            self.wall = time.monotonic() - self._t_start

    def __enter__(self) -> "ProcessPair":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


def fly_pair(setup: PairSetup, timeout: float) -> tuple[FlightPaths, int, float]:
    """Start, fly and stop one pair: (paths, the offboard exit code, wall seconds). The mission
    must already be at ``FlightPaths.of(setup.out).mission``."""
    with ProcessPair(setup) as pair:
        pair.start()
        code = pair.wait(timeout)
    return pair.paths, code, pair.wall

