"""How a flight is judged, in one place: the position-error metrics and the timing statistics
used by `quadgp fly`, the harness, the experiment layer and the results page.

``rms`` is the true root mean square of the Euclidean position error, sqrt(mean_t |p_ref - p|^2);
``mean`` is mean_t |p_ref - p|, the quantity uzh-rpg/data_driven_mpc prints as "RMSE".
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

NAN = float("nan")


class EvaluationError(ValueError):
    """The flight's data cannot be evaluated as given; the message says what is wrong."""


def tracking_errors(p: np.ndarray, p_ref: np.ndarray) -> dict[str, float]:
    """Position-error metrics from matched samples p, p_ref (n,3) in m.

    ``rms`` = sqrt(mean |e|^2) (true root mean square), ``mean`` = mean |e| (the "RMSE" of
    data_driven_mpc), ``max``, and the same two on x, y only.
    """
    p, p_ref = np.asarray(p, float), np.asarray(p_ref, float)
    if p.shape != p_ref.shape or p.ndim != 2 or p.shape[1] != 3 or len(p) == 0:
        raise EvaluationError(f"tracking_errors needs two (n,3) arrays, got {p.shape} and {p_ref.shape}")
    e = p_ref - p
    norm = np.linalg.norm(e, axis=1)
    norm_xy = np.linalg.norm(e[:, :2], axis=1)
    return {
        "rms": float(np.sqrt(np.mean(norm**2))),
        "mean": float(np.mean(norm)),
        "max": float(np.max(norm)),
        "rms_xy": float(np.sqrt(np.mean(norm_xy**2))),
        "mean_xy": float(np.mean(norm_xy)),
    }


def solve_time_stats(times: Sequence[float]) -> dict[str, float]:
    t = np.asarray(times, float)
    t = t[np.isfinite(t)]
    if len(t) == 0:
        return {"median": NAN, "mean": NAN, "p95": NAN, "max": NAN}
    return {"median": float(np.median(t)), "mean": float(np.mean(t)),
            "p95": float(np.percentile(t, 95)), "max": float(np.max(t))}


# --------------------------------------------------------------------------------------------
# One flight of the real processes, judged against the SITL's ground truth
# --------------------------------------------------------------------------------------------
SYNC_TOLERANCE = 0.011   # s: a control instant and its truth row are at most one truth sample apart
MEAS_DROPPED = 6         # offboard.flightlog meas_outcome of a packet the link dropped (--drop-telemetry)


@dataclass
class EvaluatedFlight:
    """One process flight, read once: the offboard's flight log and JSON summary (offboard.out)
    against the SITL's truth log. Arrays over the mission reference's window
    ``[ref_t0, ref_t0 + ref_duration]`` at the 50 Hz control instants; lengths in m, times in s."""

    t: np.ndarray                 # control instants in the window
    p: np.ndarray                 # true position there (n,3)
    p_ref: np.ndarray             # reference position (n,3)
    v: np.ndarray                 # true world velocity (n,3)
    x_ref_v: np.ndarray           # reference velocity (n,3)
    solve_times: np.ndarray       # MPC solve time of every tracking step
    step_times: np.ndarray        # whole control-step time of every tracking step
    window: tuple[float, float]
    errors: dict[str, float]      # tracking_errors(p, p_ref)
    estimator: dict[str, float]   # the estimator's and the raw measurements' RMS error against the truth
    control_steps: int
    solver_failures: int
    offboard: dict[str, Any]      # the offboard process's own summary (exit_code, step_time_median/p95, ...)
    meta: dict[str, Any]          # the flight log's meta
    events: list[str]
    truth_events: list[dict]
    truth_summary: dict           # the truth log's summary: crash flag, impact, max tilt
    code: dict[str, Any]          # the digest of the code each process flew (models.codeid): offboard, sitl

    @property
    def crash(self) -> bool:
        """The SITL's truth says the vehicle hit the ground too fast or too tilted (not a landing)."""
        return bool(self.truth_summary.get("crash"))

    @property
    def lockstep_fallbacks(self) -> int:
        """How often the SITL gave up waiting for its lockstep partner and ran in real time (its
        "Lockstep: no ack ..." event): a flight with one is not reproducible from its seed."""
        return sum("running in real time" in str(e.get("text", "")) for e in self.truth_events)

    @property
    def peak_speed(self) -> float:
        return float(np.max(np.linalg.norm(self.v, axis=1)))

    def summary(self) -> dict[str, Any]:
        """The numbers `quadgp fly` prints (errors in m, times in ms)."""
        st = solve_time_stats(self.solve_times)
        return {
            "rms_error": self.errors["rms"], "mean_error": self.errors["mean"], "max_error": self.errors["max"],
            "window": [self.window[0], self.window[1]],
            "peak_speed": self.peak_speed,
            "reference_peak_speed": float(np.max(np.linalg.norm(self.x_ref_v, axis=1))),
            "solve_time_ms": {k: st[k] * 1e3 for k in ("median", "p95", "max")},
            "step_time_ms": {"median": self.offboard["step_time_median"] * 1e3,
                             "p95": self.offboard["step_time_p95"] * 1e3,
                             "max": float(np.max(self.step_times)) * 1e3},
            "control_steps": self.control_steps,
            "fallback_steps": int(self.offboard["fallback_steps"]),
            "solver_failures": self.solver_failures,
            "estimator": dict(self.estimator),
            "controller": self.meta.get("controller"), "model": self.meta.get("model"),
            "offboard_exit_code": self.offboard["exit_code"], "events": list(self.events),
            "truth_events": list(self.truth_events),
            "crash": self.crash, "impact": self.truth_summary.get("impact"),
            "max_tilt_deg": self.truth_summary.get("max_tilt_deg"),
            "lockstep_fallbacks": self.lockstep_fallbacks,
            "code": dict(self.code),
        }


def _nearest(t_truth: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Index of the truth row at each time (the nearest; both logs share simulated time)."""
    i = np.clip(np.searchsorted(t_truth, t), 1, len(t_truth) - 1)
    return np.where(np.abs(t_truth[i - 1] - t) <= np.abs(t_truth[i] - t), i - 1, i)


def _rms(a: np.ndarray, b: np.ndarray) -> float:
    """RMS of the Euclidean distance between matched rows (NaN for none). Summed squares rather
    than squared norms: the estimator numbers `quadgp fly` has always printed, to the last bit."""
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1)))) if len(a) else NAN


def read_offboard_summary(path: Path) -> dict[str, Any]:
    """The last line of the offboard process's stdout: its JSON summary (offboard.app)."""
    lines = Path(path).read_text(errors="replace").strip().splitlines() if Path(path).is_file() else []
    try:
        return json.loads(lines[-1]) if lines else {}
    except json.JSONDecodeError:
        return {}


def evaluate_flight(flight_log: Path, truth_log: Path, offboard_out: Path) -> EvaluatedFlight:
    """Read one process flight's logs, once, and judge it (see :class:`EvaluatedFlight`)."""
    from offboard.flightlog import load_flight_log  # noqa: PLC0415
    from sitl.truth_log import load_truth_log  # noqa: PLC0415
    if not Path(truth_log).is_file():
        raise EvaluationError(f"no truth log at {truth_log}: the SITL did not write one (see its log)")
    offboard = read_offboard_summary(offboard_out)
    if "step_time_median" not in offboard:
        raise EvaluationError(f"{offboard_out}: the offboard process wrote no summary of tracking steps "
                              "(it ended before flying the reference; see its log)")
    f = load_flight_log(flight_log)
    tr = load_truth_log(truth_log)
    meta = f["meta"]
    t0, dur = meta.get("ref_t0"), meta.get("ref_duration")
    if t0 is None or dur is None or len(f["t"]) == 0:
        raise EvaluationError(f"{flight_log}: the reference was never flown (no ref_t0); see the offboard log")
    t = f["t"]
    win = (t >= t0 - 1e-9) & (t <= t0 + dur + 1e-9)
    tt, xt = tr["t"], tr["x"]
    k = _nearest(tt, t[win])
    if np.max(np.abs(tt[k] - t[win]), initial=0.0) > SYNC_TOLERANCE:
        raise EvaluationError("flight and truth logs do not share times (more than one truth sample apart)")
    track = f["phase"] == 2
    # estimator against truth vs the raw measurements against truth (tracking window, every packet)
    mt, meas = f["meas_t"], f["meas"]
    mwin = (mt >= t0) & (mt <= t0 + dur) & (f["meas_outcome"] != MEAS_DROPPED)
    km = _nearest(tt, mt[mwin])
    exact = np.abs(tt[km] - mt[mwin]) < 1e-6
    estimator = {"position_rms": _rms(f["x_est"][win, 0:3], xt[k, 0:3]),
                 "velocity_rms": _rms(f["x_est"][win, 7:10], xt[k, 7:10]),
                 "raw_position_rms": _rms(meas[mwin][exact, 0:3], xt[km[exact], 0:3]),
                 "raw_velocity_rms": _rms(meas[mwin][exact, 7:10], xt[km[exact], 7:10])}
    p, p_ref = xt[k, 0:3], f["x_ref"][win, 0:3]
    return EvaluatedFlight(
        t=t[win], p=p, p_ref=p_ref, v=xt[k, 7:10], x_ref_v=f["x_ref"][win, 7:10],
        solve_times=f["solve_time"][track], step_times=f["step_time"][track],
        window=(float(t0), float(t0 + dur)), errors=tracking_errors(p, p_ref), estimator=estimator,
        control_steps=int(track.sum()), solver_failures=int(np.sum(~f["cmd_ok"][track])),
        offboard=offboard, meta=meta, events=[e["text"] for e in f["events"]], truth_events=list(tr["events"]),
        truth_summary=dict(tr.get("summary") or {}),
        code={"offboard": meta.get("code"), "sitl": tr["meta"].get("code")},
    )
