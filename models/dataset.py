"""GP training data: labels of the paper's eq. (8) from consecutive control steps, and the file.

One sample per control step k (between the estimates at t_k and t_{k+1}):

    x_pred       = NominalModel.rk4(x_k, u_k, dt_k)        u_k: the rotor thrusts the MPC commanded
    v_body       = R(q_k)^T v_k                             the GP input
    v_body_next  = R(q_k)^T v_{k+1}                         the actual next velocity
    v_body_pred  = R(q_k)^T v_pred                          the nominal model's next velocity
    label        = (v_body_next - v_body_pred) / dt_k       eq. (8): body acceleration error

Attitude convention: **all three velocities are rotated with the same attitude, q_k** (the
attitude where the GP input is taken). Rotating v_{k+1} and v_pred with their own attitudes
would add |v| * (attitude error) / dt to the label: with 0.4 deg of attitude noise at 10 m/s and
dt = 20 ms that is ~3.5 m/s^2 of spurious "acceleration error", larger than the drag to learn.
The correction d the MPC applies is also body-frame, rotated by the current attitude (R(q) d).

x_k are what the offboard side measured (the filtered estimate, as on a real drone); the SITL's
ground truth, when known, gives the same quantities under `true_*` for analysis.

File (npz, `np.load(allow_pickle=False)`), schema version 1, n samples:
    format        str   "quadgp-gp-dataset"
    version       int   1
    metadata      str   JSON: params, noise, source, missions, seed, created, notes, convention
    flight        (n,)   int     flight index (hold out whole flights for testing)
    t, dt         (n,)   float   time of sample k (s, simulated) and t_{k+1} - t_k (s)
    x, x_next     (n,13) float   estimated state at k and k+1 (models.dynamics layout)
    u             (n,4)  float   commanded rotor thrusts over [t_k, t_{k+1}) (N)
    v_body, v_body_next, v_body_pred, label   (n,3) float   as above
    true_x, true_x_next (n,13), true_v_body, true_v_body_next, true_v_body_pred, true_label (n,3)
                                 the same from ground truth (optional: absent on a real vehicle)
"""
from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, field, fields
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .dynamics import NX, Q, V, NominalModel

DATASET_FORMAT = "quadgp-gp-dataset"
DATASET_VERSION = 1
CONVENTION = "label = R(q_k)^T (v_{k+1} - rk4(x_k, u_k, dt)_v) / dt; all velocities rotated by q_k"


class DatasetError(ValueError):
    """A dataset file is missing, corrupted, of another version or inconsistent."""


@dataclass
class Labels:
    """Eq. (8) quantities for n samples from one state source (estimate or truth)."""
    x: np.ndarray
    x_next: np.ndarray
    v_body: np.ndarray
    v_body_next: np.ndarray
    v_body_pred: np.ndarray
    label: np.ndarray


@dataclass
class Dataset:
    flight: np.ndarray
    t: np.ndarray
    dt: np.ndarray
    u: np.ndarray
    est: Labels
    truth: Labels | None = None
    metadata: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.t)

    # the GP training pair
    @property
    def v_body(self) -> np.ndarray:
        return self.est.v_body

    @property
    def label(self) -> np.ndarray:
        return self.est.label

    def select(self, mask: np.ndarray) -> "Dataset":
        sub = lambda L: None if L is None else Labels(**{f.name: getattr(L, f.name)[mask] for f in fields(L)})
        return Dataset(self.flight[mask], self.t[mask], self.dt[mask], self.u[mask], sub(self.est),
                       sub(self.truth), dict(self.metadata))


def rotations(q: np.ndarray) -> np.ndarray:
    """Batched R(q) (n,3,3), body to world, for quaternions (n,4) w x y z (normalised here)."""
    q = np.asarray(q, float)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    w, x, y, z = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
        np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], -1),
        np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def to_body(q: np.ndarray, v_world: np.ndarray) -> np.ndarray:
    """World vectors (n,3) in the body frames of attitudes q (n,4): R(q)^T v."""
    return np.einsum("nji,nj->ni", rotations(q), v_world)


def compute_labels(model: NominalModel, x: np.ndarray, x_next: np.ndarray, u: np.ndarray,
                   dt: np.ndarray, progress: bool = False) -> Labels:
    """Eq. (8) for each sample: x (n,13) at k, x_next (n,13) at k+1, u (n,4), dt (n,)."""
    n = len(x)
    pred = np.empty((n, NX))
    it = range(n)
    if progress:
        from tqdm import tqdm
        it = tqdm(it, desc="labels", unit="step", leave=False)
    for k in it:
        pred[k] = model.rk4(x[k], u[k], float(dt[k]))
    qk = x[:, Q]
    vb, vbn, vbp = to_body(qk, x[:, V]), to_body(qk, x_next[:, V]), to_body(qk, pred[:, V])
    return Labels(x.copy(), x_next.copy(), vb, vbn, vbp, (vbn - vbp) / dt[:, None])


def samples_from_log(model: NominalModel, t: np.ndarray, x_est: np.ndarray, u: np.ndarray,
                     x_true: np.ndarray | None = None, valid: np.ndarray | None = None,
                     flight: int = 0, max_dt_ratio: float = 1.5, progress: bool = False) -> Dataset:
    """Samples from one flight log: per control step k the time t[k], the estimate x_est[k],
    the rotor thrusts u[k] commanded at t[k] (held to t[k+1]) and optionally the truth x_true[k].

    A sample k (from step k to k+1) is kept when both steps are `valid` (e.g. airborne, under
    offboard control, a successful solve), everything is finite, and dt is positive and at most
    `max_dt_ratio` times the median step (a gap in the log is not a control step).
    """
    t = np.asarray(t, float)
    x_est, u = np.asarray(x_est, float), np.asarray(u, float)
    n = len(t)
    if x_est.shape != (n, NX) or u.shape != (n, 4):
        raise ValueError(f"flight log shapes: t {t.shape}, x_est {x_est.shape} (n,13), u {u.shape} (n,4)")
    if x_true is not None and np.shape(x_true) != (n, NX):
        raise ValueError(f"x_true has shape {np.shape(x_true)}, expected {(n, NX)}")
    if n < 2:
        raise ValueError("a flight log needs at least two control steps")
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool)
    dt = np.diff(t)
    med = float(np.median(dt))
    keep = valid[:-1] & valid[1:] & (dt > 0) & (dt <= max_dt_ratio * med)
    keep &= np.all(np.isfinite(x_est[:-1]), 1) & np.all(np.isfinite(x_est[1:]), 1) & np.all(np.isfinite(u[:-1]), 1)
    if x_true is not None:
        x_true = np.asarray(x_true, float)
        keep &= np.all(np.isfinite(x_true[:-1]), 1) & np.all(np.isfinite(x_true[1:]), 1)
    idx = np.flatnonzero(keep)
    est = compute_labels(model, x_est[idx], x_est[idx + 1], u[idx], dt[idx], progress)
    truth = None
    if x_true is not None:
        truth = compute_labels(model, x_true[idx], x_true[idx + 1], u[idx], dt[idx], progress)
    return Dataset(np.full(len(idx), flight, np.int32), t[idx], dt[idx], u[idx].copy(), est, truth)


def concatenate(parts: list[Dataset], metadata: dict | None = None) -> Dataset:
    if not parts:
        raise ValueError("nothing to concatenate")
    has_truth = all(p.truth is not None for p in parts)
    cat = lambda get: np.concatenate([get(p) for p in parts])
    lab = lambda which: Labels(**{f.name: cat(lambda p: getattr(getattr(p, which), f.name)) for f in fields(Labels)})
    return Dataset(cat(lambda p: p.flight), cat(lambda p: p.t), cat(lambda p: p.dt), cat(lambda p: p.u),
                   lab("est"), lab("truth") if has_truth else None, dict(metadata or parts[0].metadata))


# ----------------------------------------------------------------------------------------------
# The file
# ----------------------------------------------------------------------------------------------
_LABEL_SHAPES = {"x": NX, "x_next": NX, "v_body": 3, "v_body_next": 3, "v_body_pred": 3, "label": 3}


def save_dataset(ds: Dataset, path: str | Path) -> Path:
    path = Path(path)
    meta = dict(ds.metadata)
    meta.setdefault("created", datetime.now(timezone.utc).isoformat(timespec="seconds"))
    meta["convention"] = CONVENTION
    arrays = {"flight": ds.flight.astype(np.int32), "t": ds.t, "dt": ds.dt, "u": ds.u}
    arrays |= {name: getattr(ds.est, name) for name in _LABEL_SHAPES}
    if ds.truth is not None:
        arrays |= {"true_" + name: getattr(ds.truth, name) for name in _LABEL_SHAPES}
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez_compressed(f, format=np.array(DATASET_FORMAT), version=np.array(DATASET_VERSION),
                            metadata=np.array(json.dumps(meta)), **arrays)
    return path


def load_dataset(path: str | Path) -> Dataset:
    path = Path(path)
    if not path.is_file():
        raise DatasetError(f"dataset file {str(path)!r} does not exist; make one with `quadgp collect -o FILE`")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as exc:
        raise DatasetError(f"{path}: not a readable npz dataset ({exc}); re-run `quadgp collect`") from exc
    if str(data.get("format", "")) != DATASET_FORMAT:
        raise DatasetError(f"{path}: not a quadgp GP dataset (format {str(data.get('format', ''))!r})")
    try:
        version = int(data.get("version", -1))
    except (TypeError, ValueError):
        version = -1
    if version != DATASET_VERSION:
        raise DatasetError(f"{path}: dataset version {version}, this quadgp reads "
                           f"{DATASET_VERSION}; re-run `quadgp collect`")
    try:
        meta = json.loads(str(data["metadata"]))
        n = len(data["t"])
        want = {"flight": (n,), "t": (n,), "dt": (n,), "u": (n, 4)}
        want |= {k: (n, w) for k, w in _LABEL_SHAPES.items()}
        has_truth = "true_label" in data
        if has_truth:
            want |= {"true_" + k: (n, w) for k, w in _LABEL_SHAPES.items()}
        for k, shape in want.items():
            if data[k].shape != shape:
                raise DatasetError(f"{path}: array {k!r} has shape {data[k].shape}, expected {shape}")
    except KeyError as exc:
        raise DatasetError(f"{path}: missing array {exc}; the file is incomplete") from exc
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: metadata is not JSON ({exc})") from exc
    if n == 0:
        raise DatasetError(f"{path}: the dataset has no samples")
    lab = lambda pre: Labels(**{k: data[pre + k].astype(float) for k in _LABEL_SHAPES})
    return Dataset(data["flight"].astype(int), data["t"], data["dt"], data["u"], lab(""),
                   lab("true_") if has_truth else None, meta)


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
