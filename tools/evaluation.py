"""How a flight is judged, in one place: the position-error metrics and the timing statistics
used by `quadgp fly`, the harness, the experiment layer and the results page.

``rms`` is the true root mean square of the Euclidean position error, sqrt(mean_t |p_ref - p|^2);
``mean`` is mean_t |p_ref - p|, the quantity uzh-rpg/data_driven_mpc prints as "RMSE".
"""
from __future__ import annotations

from typing import Sequence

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
