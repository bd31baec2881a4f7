"""The experiment layer: many flights, described as data, run in parallel, aggregated over seeds.

One flight is a :class:`FlightSpec` (controller, peak reference speed, noise, seed, GP model,
vehicle parameters, the SITL's flight dynamics ``fdm``: native | jsbsim | rotorpy, backend) and gives a :class:`FlightResult` (tracking errors, the peak speed
reached, optimisation-time statistics). :func:`run_flights` maps specs to results with an
executor: a local process pool (default) or a Ray cluster (``executor="ray"``). A flight's
tracking numbers depend only on its spec (lockstep flights are deterministic for a seed), so the
executors give the same numbers for the same specs; the optimisation times are wall-clock
measurements and differ from run to run.

Backends (how one flight is flown):

- ``processes``: the real SITL and offboard processes, through ``tools.fly_cmd`` (what
  ``quadgp table`` and ``quadgp sweep`` use by default);
- ``harness``: the same sitl and offboard pieces in one process, through ``tools.harness``
  (fast; for development and tests);
- ``synthetic``: **no physics**: seeded random numbers shaped like a result, for checking the
  executors and a Ray cluster quickly. Its numbers are not flight results and are labelled so.

Metrics (see docs/results.md): ``rms_error`` is the true root mean square of the Euclidean
position error, sqrt(mean_t |p_ref - p|^2); ``mean_error`` is mean_t |p_ref - p|, the quantity
uzh-rpg/data_driven_mpc prints as "RMSE".
"""
from __future__ import annotations

import math
import os
import socket
import tempfile
import time
import traceback
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Callable, Iterable, Sequence

import numpy as np

from sitl.simulator import FDMS
from tools.evaluation import solve_time_stats, tracking_errors

CONTROLLERS = ("nominal", "gp-full", "gp-ref")
NOISE_LEVELS = ("off", "paper")
EXECUTORS = ("local", "ray")

# The paper's Table I (Choo & Kayacan), printed beside ours, never substituted.
PAPER_MAX_SPEED = 11.24  # m/s
PAPER_RMSE_MM = {
    "off": {"nominal": 127.7, "gp-full": 44.1, "gp-ref": 63.9},
    "paper": {"nominal": 129.1, "gp-full": 64.5, "gp-ref": 63.7},
}
PAPER_REDUCTION_PCT = {
    "off": {"gp-full": 65.0, "gp-ref": 50.0},
    "paper": {"gp-full": 50.0, "gp-ref": 50.0},
}
PAPER_OPT_TIME_MS = {"nominal": 1.489, "gp-full": 4.527, "gp-ref": 3.452}
PAPER_NAMES = {"nominal": "Nominal", "gp-full": "GP-MPC", "gp-ref": "GPy-MPC"}


class ExperimentError(RuntimeError):
    """An experiment cannot run as asked; the message says what to do."""


# --------------------------------------------------------------------------------------------
# Specs and results
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FlightSpec:
    """One flight, as data. Hashable and picklable, so it travels to any worker."""

    controller: str                 # "nominal" | "gp-full" | "gp-ref"
    max_speed: float                # m/s, peak speed of the lemniscate reference
    noise: str = "off"              # "off" | "paper" (7 mm, 0.4 deg, 7 mm/s, 0.4 deg/s)
    seed: int = 0
    model: str | None = None        # GP model file; None: the backend's default model
    params: str = "hummingbird"     # vehicle parameter set (name or TOML path)
    fdm: str = "native"             # the truth's flight dynamics (sitl.simulator.FDMS), in every backend
    wind: tuple[float, float, float] | None = None   # the truth's mean wind, m/s world ENU (None: calm)
    gusts: float = 0.0              # Gauss-Markov gusts on top, standard deviation per axis, m/s
    backend: str = "processes"
    keep_trace: bool = False        # return the time series (t, p, p_ref, v) in the result
    options: tuple[tuple[str, Any], ...] = ()   # extra backend keywords, as sorted pairs

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ExperimentError(f"unknown controller {self.controller!r}: use one of {CONTROLLERS}")
        if self.noise not in NOISE_LEVELS:
            raise ExperimentError(f"unknown noise level {self.noise!r}: use one of {NOISE_LEVELS}")
        if self.fdm not in FDMS:
            raise ExperimentError(f"unknown fdm {self.fdm!r}: use one of {FDMS}")
        if self.backend not in BACKENDS:
            raise ExperimentError(f"unknown backend {self.backend!r}: use one of {tuple(BACKENDS)}")
        if not self.max_speed > 0:
            raise ExperimentError(f"max_speed must be > 0 m/s, got {self.max_speed}")
        if self.wind is not None:
            w = tuple(float(v) for v in self.wind)
            if len(w) != 3 or not all(math.isfinite(v) for v in w):
                raise ExperimentError(f"wind must be three finite numbers E,N,U in m/s, got {self.wind!r}")
            object.__setattr__(self, "wind", w)
        if not (math.isfinite(self.gusts) and self.gusts >= 0):
            raise ExperimentError(f"gusts must be a standard deviation >= 0 m/s, got {self.gusts!r}")

    @property
    def seeded(self) -> bool:
        """Whether the seed enters the flight: it draws the SITL's sensor noise and its gusts, and
        nothing else (the lockstep clock makes the rest deterministic). A flight without either is
        the same flight, bit for bit, for every seed (tests/test_experiments.py flies two)."""
        return self.noise != "off" or self.gusts > 0

    @property
    def windy(self) -> bool:
        return bool(self.gusts) or (self.wind is not None and any(self.wind))

    def wind_config(self):
        """The truth's sitl.wind.WindConfig, or None in calm air."""
        if not self.windy:
            return None
        from sitl.wind import WindConfig  # noqa: PLC0415
        return WindConfig(mean=self.wind or (0.0, 0.0, 0.0), gust_sigma=(self.gusts,) * 3)

    @property
    def option_dict(self) -> dict[str, Any]:
        return dict(self.options)

    def label(self) -> str:
        wind = f" wind={','.join(f'{v:g}' for v in self.wind or (0, 0, 0))}+{self.gusts:g}" if self.windy else ""
        return f"{self.controller} v={self.max_speed:g} noise={self.noise} seed={self.seed}{wind}"


def make_options(**kwargs: Any) -> tuple[tuple[str, Any], ...]:
    """Backend keywords as the hashable, ordered form FlightSpec keeps."""
    return tuple(sorted((k, v) for k, v in kwargs.items() if v is not None))


NAN = float("nan")


@dataclass
class FlightResult:
    """What one flight measured. Lengths in m, speeds in m/s, times in s."""

    spec: FlightSpec
    rms_error: float = NAN          # sqrt(mean |e|^2), the true RMS of the position error
    mean_error: float = NAN         # mean |e| (data_driven_mpc's "RMSE")
    max_error: float = NAN
    rms_error_xy: float = NAN       # the same on the horizontal plane only
    mean_error_xy: float = NAN
    peak_speed: float = NAN         # the vehicle's peak speed reached (truth)
    solve_time_median: float = NAN
    solve_time_mean: float = NAN
    solve_time_p95: float = NAN
    solve_time_max: float = NAN
    n_steps: int = 0                # controller steps (optimisations) measured
    solver_failures: int = 0
    duration: float = NAN           # simulated seconds of tracking
    wall_time: float = NAN          # wall seconds the flight took, including set-up
    error: str = ""                 # non-empty: the flight failed, metrics are NaN
    worker: str = ""                # host:pid that flew it
    solve_times: list[float] = field(default_factory=list, repr=False)
    trace: dict[str, Any] | None = field(default=None, repr=False)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.error

    def to_dict(self, with_arrays: bool = False, with_trace: bool = False) -> dict[str, Any]:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name not in ("spec", "solve_times", "trace")}
        d["spec"] = asdict(self.spec)
        d["spec"]["options"] = dict(self.spec.options)
        if with_arrays:
            d["solve_times"] = list(self.solve_times)
        if with_trace:
            if self.trace is not None:
                d["trace"] = {k: np.asarray(v).tolist() for k, v in self.trace.items()}
        return d

    def numbers(self) -> tuple[float, ...]:
        """The deterministic numbers of the flight (no wall-clock times), for comparisons."""
        return (self.rms_error, self.mean_error, self.max_error, self.rms_error_xy,
                self.mean_error_xy, self.peak_speed, float(self.n_steps), float(self.solver_failures))


# --------------------------------------------------------------------------------------------
# Metrics (tools.evaluation)
# --------------------------------------------------------------------------------------------
def result_from_arrays(spec: FlightSpec, t: np.ndarray, p: np.ndarray, p_ref: np.ndarray,
                       v: np.ndarray, solve_times: Sequence[float], solver_failures: int = 0,
                       **extra: Any) -> FlightResult:
    """A FlightResult from a flight's time series (used by every physical backend)."""
    err = tracking_errors(p, p_ref)
    st = solve_time_stats(solve_times)
    t = np.asarray(t, float)
    res = FlightResult(
        spec=spec, rms_error=err["rms"], mean_error=err["mean"], max_error=err["max"],
        rms_error_xy=err["rms_xy"], mean_error_xy=err["mean_xy"],
        peak_speed=float(np.max(np.linalg.norm(np.asarray(v, float), axis=1))),
        solve_time_median=st["median"], solve_time_mean=st["mean"], solve_time_p95=st["p95"],
        solve_time_max=st["max"], n_steps=len(solve_times), solver_failures=int(solver_failures),
        duration=float(t[-1] - t[0]) if len(t) > 1 else 0.0,
        solve_times=[float(s) for s in solve_times], extra=dict(extra),
    )
    if spec.keep_trace:
        res.trace = {"t": t, "p": np.asarray(p, float), "p_ref": np.asarray(p_ref, float),
                     "v": np.asarray(v, float)}
    return res


# --------------------------------------------------------------------------------------------
# Backends: FlightSpec -> FlightResult
# --------------------------------------------------------------------------------------------
def fly_synthetic(spec: FlightSpec) -> FlightResult:
    """NO PHYSICS. Seeded random numbers shaped like a result, to check executors and clusters."""
    seed = [spec.seed, CONTROLLERS.index(spec.controller), NOISE_LEVELS.index(spec.noise),
            int(round(spec.max_speed * 1000))]
    rng = np.random.default_rng(seed)
    n = 200
    t = np.arange(n) * 0.02
    p_ref = np.zeros((n, 3))
    p = rng.normal(0.0, 0.01 * spec.max_speed, (n, 3))
    v = np.full((n, 3), spec.max_speed / math.sqrt(3.0))
    times = list(rng.uniform(1e-3, 2e-3, n))
    return result_from_arrays(spec, t, p, p_ref, v, times, synthetic=True)


TRAJECTORY_OPTIONS = ("radius", "altitude", "accel", "laps_at_peak", "pad")


def fly_harness(spec: FlightSpec) -> FlightResult:
    """One flight through the in-process harness (tools.harness): the SITL physics and the MPC in
    one loop, no MAVLink. In calm air the MPC is fed the newest raw measurement (no Kalman
    filter); in wind (spec.wind / gusts) the offboard Kalman filter (build_estimator), because
    the wind estimate and the offset-free correction come from it (result extra "estimator")."""
    from tools.harness import fly  # noqa: PLC0415
    mpc, ref, sim, estimator = _harness_setup(spec)
    return _harness_result(spec, fly(mpc, ref, sim, estimator=estimator), estimator)


def fly_harness_side_by_side(specs: Sequence[FlightSpec]) -> list[FlightResult]:
    """Calm harness flights that differ only in their controller (``side_by_side``), one control
    step of each in turn (tools.harness.fly_together, as ``quadgp bench mpc`` flies them): each
    the same flight as ``fly_harness``'s, bit for bit, but their solve times measured under the
    same load. Flown one after the other, a controller's few seconds met whatever speed the shared
    VM had then: the harness table's gp-ref/nominal solve ratio spread 0.98-1.09 over four runs of
    the same code (docs/performance.md). A spec whose setup fails (a missing model) comes back with
    its error and the others fly; an error in flight is every one's."""
    from tools.harness import fly_together  # noqa: PLC0415
    results: list[FlightResult | None] = [None] * len(specs)
    ready = []
    for i, spec in enumerate(specs):
        try:
            ready.append((i, _harness_setup(spec)))
        except Exception as exc:  # reported per flight, as run_flight reports a failed one
            results[i] = FlightResult(spec=spec, error=f"{type(exc).__name__}: {exc}")
    if ready:
        try:
            flights = fly_together([r[1][0] for r in ready], ready[0][1][1], [r[1][2] for r in ready])
            for (i, _), r in zip(ready, flights):
                results[i] = _harness_result(specs[i], r, None)
        except Exception as exc:  # noqa: BLE001 -- the flights shared every step: all failed
            for i, _ in ready:
                results[i] = FlightResult(spec=specs[i], error=f"{type(exc).__name__} (side by side): {exc}\n"
                                          f"{traceback.format_exc(limit=4)}")
    return list(results)  # type: ignore[arg-type]


def side_by_side(specs: Sequence[FlightSpec]) -> list[list[int]]:
    """``specs``' indices in runs of neighbours that ``fly_harness_side_by_side`` flies together:
    calm harness flights equal but for the controller and its model (one reference, one truth
    configuration, one seed); every other spec alone."""
    def key(spec: FlightSpec):
        if spec.backend != "harness" or spec.windy:
            return None
        return replace(spec, controller=CONTROLLERS[0], model=None, keep_trace=False)
    groups: list[list[int]] = []
    last = None
    for i, spec in enumerate(specs):
        k = key(spec)
        if k is not None and k == last and groups:
            groups[-1].append(i)
        else:
            groups.append([i])
        last = k
    return groups


def _harness_setup(spec: FlightSpec):
    """The harness flight's MPC, reference, simulator and estimator (None in calm air)."""
    from models.dynamics import NominalModel  # noqa: PLC0415
    from models.params import load_params  # noqa: PLC0415
    from offboard.mpc import MPC  # noqa: PLC0415
    from offboard.reference.trajectory import lemniscate  # noqa: PLC0415
    from offboard.settings import load_residual, settings_file  # noqa: PLC0415
    from sitl.simulator import Simulator  # noqa: PLC0415

    params = load_params(spec.params)
    opts = spec.option_dict
    settings = settings_file(opts.get("settings"), params.name)    # the offboard process's rule
    residual, _ = load_residual(spec.controller, spec.model, params)
    mpc = MPC(NominalModel(params), settings=settings, controller=spec.controller, residual=residual)
    ref = lemniscate(params, spec.max_speed, **{k: opts[k] for k in TRAJECTORY_OPTIONS if k in opts})
    estimator = None
    if spec.windy:
        from offboard.estimator import build_estimator  # noqa: PLC0415
        from offboard.settings import read_settings  # noqa: PLC0415
        estimator = build_estimator(params, read_settings(settings)[1])
    sim = Simulator(params, fdm=spec.fdm, noise=spec.noise, seed=spec.seed, wind=spec.wind_config())
    return mpc, ref, sim, estimator


def _harness_result(spec: FlightSpec, r, estimator) -> FlightResult:
    return result_from_arrays(spec, r.t, r.x_true[:, 0:3], r.x_ref[:, 0:3], r.x_true[:, 7:10],
                              r.solve_time, solver_failures=r.failures, deviation_steps=int(r.deviation_steps),
                              route=r.route, estimator="kalman" if estimator is not None else "raw")


def fly_processes(spec: FlightSpec) -> FlightResult:
    """One flight through real SITL and offboard processes (`quadgp fly`'s flight and evaluation),
    on free UDP ports, in a temporary folder."""
    from tools.fly_cmd import FlightSetup, fly_evaluated  # noqa: PLC0415
    with tempfile.TemporaryDirectory(prefix="quadgp-fly-") as tmp:
        setup = FlightSetup(out=Path(tmp), max_speed=spec.max_speed, controller=spec.controller, model=spec.model,
                            params=spec.params, fdm=spec.fdm, noise=spec.noise, seed=spec.seed,
                            wind=spec.wind if spec.windy else None, gusts=spec.gusts,
                            settings=spec.option_dict.get("settings"))
        ev, summary = fly_evaluated(setup)
    code = summary.get("offboard_exit_code")
    if code != 0 or summary.get("crash"):
        # a flight that ended early (HOLD after "did not track", a crash) has errors over a cut
        # window: counted as a failed flight, never as a short good one
        ended = [e for e in summary.get("events", []) if "ended early" in e or "did not track" in e]
        raise ExperimentError(f"offboard exit code {code}{', crashed' if summary.get('crash') else ''}"
                              f"{': ' + ended[-1] if ended else ''}")
    return result_from_arrays(spec, ev.t, ev.p, ev.p_ref, ev.v, ev.solve_times, solver_failures=ev.solver_failures,
                              step_time_median_ms=summary["step_time_ms"]["median"],
                              step_time_p95_ms=summary["step_time_ms"]["p95"],
                              lockstep_fallbacks=summary["lockstep_fallbacks"], code=summary["code"])


# The backends by name: how one flight is flown (FlightSpec.backend).
BACKENDS: dict[str, Callable[[FlightSpec], FlightResult]] = {
    "processes": fly_processes,
    "harness": fly_harness,
    "synthetic": fly_synthetic,
}


def _limit_threads() -> None:
    """One thread per flight: parallel flights must not fight over cores, and reductions in
    torch / BLAS must not depend on the thread count (same numbers in every executor)."""
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
        os.environ.setdefault(var, "1")
    try:
        import torch  # noqa: PLC0415
        torch.set_num_threads(1)
    except Exception:  # torch absent or already configured: nothing to do
        pass


def run_flight(spec: FlightSpec) -> FlightResult:
    """Fly one spec with its backend. Never raises: a failed flight comes back with ``error``."""
    _limit_threads()
    t0 = time.perf_counter()
    try:
        res = BACKENDS[spec.backend](spec)
    except Exception as exc:  # a crashed flight must not end a sweep; it is reported instead
        res = FlightResult(spec=spec, error=f"{type(exc).__name__}: {exc}\n{traceback.format_exc(limit=4)}")
    res.wall_time = time.perf_counter() - t0
    res.worker = f"{socket.gethostname()}:{os.getpid()}"
    return res


def run_side_by_side(specs: Sequence[FlightSpec]) -> list[FlightResult]:
    """A group of ``side_by_side``: one spec flown by ``run_flight``, more together (harness), each
    result's ``wall_time`` the group's share."""
    if len(specs) == 1:
        return [run_flight(specs[0])]
    _limit_threads()
    t0 = time.perf_counter()
    results = fly_harness_side_by_side(specs)
    share = (time.perf_counter() - t0) / len(specs)
    for res in results:
        res.wall_time = share
        res.worker = f"{socket.gethostname()}:{os.getpid()}"
    return results


# --------------------------------------------------------------------------------------------
# Executors
# --------------------------------------------------------------------------------------------
def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm  # noqa: PLC0415
    return tqdm(total=total, desc=desc, unit="flight", disable=not enabled, dynamic_ncols=True)


def _worker_init() -> None:
    _limit_threads()


def run_local(specs: Sequence[FlightSpec], workers: int = 1, progress: bool = True,
              desc: str = "flights") -> list[FlightResult]:
    """Run specs on a local process pool (``workers`` processes; 1: serially in this process)."""
    results: list[FlightResult | None] = [None] * len(specs)
    with _progress(len(specs), desc, progress) as bar:
        if workers <= 1:
            for group in side_by_side(specs):
                for i, res in zip(group, run_side_by_side([specs[i] for i in group])):
                    results[i] = res
                    bar.update(1)
            return list(results)  # type: ignore[arg-type]
        import multiprocessing as mp  # noqa: PLC0415
        from concurrent.futures import ProcessPoolExecutor, as_completed  # noqa: PLC0415
        ctx = mp.get_context("spawn")  # fresh interpreters, as Ray workers are
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_worker_init) as pool:
            futures = {pool.submit(run_flight, spec): i for i, spec in enumerate(specs)}
            for fut in as_completed(futures):
                results[futures[fut]] = fut.result()
                bar.update(1)
    return list(results)  # type: ignore[arg-type]


def run_ray(specs: Sequence[FlightSpec], workers: int | None = None, address: str | None = None,
            progress: bool = True, desc: str = "flights") -> list[FlightResult]:
    """Run specs as Ray tasks (one CPU each) on the cluster at ``address``.

    With no address and no running Ray, starts a local instance with ``workers`` CPUs and shuts
    it down afterwards. Every node must have quadgp installed (``pip install -e '.[ray]'``).
    """
    try:
        import ray  # noqa: PLC0415
    except ImportError as exc:
        raise ExperimentError("the Ray executor needs Ray: pip install -e '.[ray]' "
                              "(or use --executor local)") from exc
    started = False
    if not ray.is_initialized():
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        if address:
            kwargs["address"] = address
        elif workers:
            kwargs["num_cpus"] = int(workers)
        ray.init(**kwargs)
        started = True
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(run_flight)
        refs = [remote.remote(spec) for spec in specs]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list[FlightResult | None] = [None] * len(specs)
        pending = list(refs)
        with _progress(len(specs), desc, progress) as bar:
            while pending:
                done, pending = ray.wait(pending, num_returns=1)
                for ref in done:
                    results[index[ref]] = ray.get(ref)
                    bar.update(1)
        return list(results)  # type: ignore[arg-type]
    finally:
        if started:
            ray.shutdown()


def run_flights(specs: Sequence[FlightSpec], executor: str = "local", workers: int = 1,
                address: str | None = None, progress: bool = True, desc: str = "flights") -> list[FlightResult]:
    """Run specs with the named executor; results come back in the order of ``specs``."""
    specs = list(specs)
    if executor == "local":
        return run_local(specs, workers=workers, progress=progress, desc=desc)
    if executor == "ray":
        return run_ray(specs, workers=workers, address=address, progress=progress, desc=desc)
    raise ExperimentError(f"unknown executor {executor!r}: use one of {EXECUTORS}")


# --------------------------------------------------------------------------------------------
# Aggregation over seeds
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Stat:
    """A metric over seeds: mean, sample standard deviation, range, count."""

    mean: float
    std: float
    min: float
    max: float
    n: int

    @staticmethod
    def of(values: Iterable[float]) -> "Stat":
        a = np.asarray([v for v in values if v is not None and np.isfinite(v)], float)
        if len(a) == 0:
            return Stat(NAN, NAN, NAN, NAN, 0)
        std = float(np.std(a, ddof=1)) if len(a) > 1 else 0.0
        return Stat(float(np.mean(a)), std, float(np.min(a)), float(np.max(a)), int(len(a)))

    def fmt(self, scale: float = 1.0, digits: int = 1) -> str:
        if self.n == 0:
            return "n/a"
        if self.n == 1:
            return f"{self.mean * scale:.{digits}f}"
        return f"{self.mean * scale:.{digits}f} ± {self.std * scale:.{digits}f}"


METRICS = ("rms_error", "mean_error", "max_error", "rms_error_xy", "mean_error_xy", "peak_speed",
           "solve_time_median", "solve_time_mean", "solve_time_p95", "solve_time_max", "solver_failures")


@dataclass
class Group:
    """The flights that differ only by seed, with their metrics over seeds."""

    controller: str
    max_speed: float
    noise: str
    seeds: list[int]
    n_failed: int
    stats: dict[str, Stat]
    pooled_solve_time: dict[str, float]   # median/mean/p95/max over every step of every seed
    errors: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["stats"] = {k: asdict(v) for k, v in self.stats.items()}
        return d


def group_key(spec: FlightSpec) -> tuple[str, float, str]:
    return (spec.controller, float(spec.max_speed), spec.noise)


def aggregate(results: Sequence[FlightResult]) -> dict[tuple[str, float, str], Group]:
    """Group results by (controller, max_speed, noise) and summarise each metric over seeds."""
    buckets: dict[tuple[str, float, str], list[FlightResult]] = {}
    for r in results:
        buckets.setdefault(group_key(r.spec), []).append(r)
    groups = {}
    for key, rs in buckets.items():
        ok = [r for r in rs if r.ok]
        pooled = [t for r in ok for t in r.solve_times]
        groups[key] = Group(
            controller=key[0], max_speed=key[1], noise=key[2], seeds=sorted(r.spec.seed for r in ok),
            n_failed=len(rs) - len(ok), stats={m: Stat.of(getattr(r, m) for r in ok) for m in METRICS},
            pooled_solve_time=solve_time_stats(pooled), errors=[r.error.splitlines()[0] for r in rs if not r.ok],
        )
    return groups


def paired_reduction(results: Sequence[FlightResult], controller: str, noise: str, max_speed: float,
                     metric: str = "rms_error", baseline: str = "nominal") -> Stat:
    """Per-seed reduction in % of ``metric`` against ``baseline`` (same seed, noise, speed)."""
    by = {(r.spec.controller, r.spec.seed): getattr(r, metric) for r in results
          if r.ok and r.spec.noise == noise and float(r.spec.max_speed) == float(max_speed)}
    red = [100.0 * (1.0 - by[(controller, s)] / by[(baseline, s)])
           for (c, s) in by if c == controller and (baseline, s) in by and by[(baseline, s)] > 0]
    return Stat.of(red)


def specs_grid(controllers: Sequence[str], speeds: Sequence[float], noises: Sequence[str],
               seeds: Sequence[int], group_offset: int = 0, **common: Any) -> list[FlightSpec]:
    """Every combination, ordered noise > speed > seed > controller (so one seed's controllers
    fly side by side in time, and share whatever load the machine had then), the controllers in
    the given order in even groups and reversed in odd ones (counted from ``group_offset``): a
    flight later in a sequence runs slower (measured in the harness table: ~2 % of gp-ref's
    solve-time ratio when it always flew last, docs/performance.md), so no controller always
    takes the same place.

    A flight the seed does not enter (no noise, no gusts: ``FlightSpec.seeded``) is flown for the
    first seed only: the other seeds would repeat it bit for bit, so its group has one flight and
    its spread over seeds is none, which the tables say."""
    first = min((int(s) for s in seeds), default=0)
    specs: list[FlightSpec] = []
    for g, (n, v, sd) in enumerate((n, v, sd) for n in noises for v in speeds for sd in seeds):
        order = controllers if (g + group_offset) % 2 == 0 else list(reversed(controllers))
        group = [FlightSpec(controller=c, max_speed=float(v), noise=n, seed=int(sd), **common) for c in order]
        specs += [s for s in group if s.seeded or s.seed == first]
    return specs

