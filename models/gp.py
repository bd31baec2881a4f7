"""GP residual models (paper Sections II-D, III-A, IV-B): dense exact GP -> sparse GP -> evaluators.

One 1-D GP per body axis: v_x -> a_x, v_y -> a_y, v_z -> a_z (eq. 9), RBF kernel
k(a, b) = sf2 * exp(-(a - b)^2 / (2 l^2)) and a drag-shaped prior mean (model file version 2)
    m(v) = c0 + c1 v + c2 v|v|                                   (`prior_mean`, one definition)
c1 v is rotor drag (linear in the air velocity: RotorS, rotorpy's rotor drag, quadgp's sitl/aero),
c2 v|v| is parasitic (body) drag, c0 a bias (thrust-constant or hover-trim error). Outside the
training velocities the posterior returns to m(v), so the GP extrapolates like drag instead of
flattening to a constant (version 1's constant mean predicted -1.6 m/s^2 at 10 m/s body-x where
rotorpy's truth is -5.5). The coefficients are fitted WITH the hyperparameters: for given
(l, sf2, sn2) the marginal likelihood's maximiser over c is the generalised least-squares
estimate c = (H' K^-1 H)^-1 H' K^-1 y, so c is profiled out in closed form and L-BFGS maximises
the profile likelihood over (l, sf2, sn2) only. The drag terms are sign-constrained, c1 <= 0 and
c2 <= 0 (drag cannot push along the velocity; `_signed_gls` solves the constrained GLS exactly):
unconstrained, the shipped model's x axis fitted c2 = +0.023, a mean that peaked at 8.3 m/s
and fell beyond, the opposite of drag where the GP extrapolates. Joint, not "least squares first, GP on the
residual": an ordinary least-squares fit ignores the kernel's correlations and would hand the
kernel a trend it then fights; the profile likelihood splits the signal between the trend and
the RBF consistently with the noise model.

Training (`train_gp_residual`), as the paper's Section IV-B:
1. Dense GP per axis on the medians of (up to) 400 equal-width velocity bins (empty bins are
   skipped), each median with the noise sn2 * min(1, pi / 2n) of a median of n labels. The
   hyperparameters (l, sf2, sn2, m) maximise the exact log marginal likelihood, computed in
   torch float64 and optimised by L-BFGS from a few starts.
2. Sparse GP per axis with (up to) 20 inducing inputs Z = the mean velocity of each of 20
   equal-width bins of the whole data set. Its targets are the dense GP's posterior at Z
   (mean mu_Z, variance s2_Z): the paper's "effective prior". What is implemented exactly:
   the sparse GP is the GP with the dense kernel (l, sf2, m) conditioned on the pseudo-data
   (Z, mu_Z) with heteroscedastic pseudo-noise D = diag(s2_Z) + jitter:
       A      = K_ZZ + D,      alpha = A^-1 (mu_Z - m)
       mean(v) = m + k(v, Z) alpha
       var(v)  = sf2 - k(v, Z) A^-1 k(Z, v)            (latent variance, no sn2)
   Mean and variance come from the same posterior, so they are consistent: near the data the
   pseudo-noise is small and the sparse mean reproduces the dense one; away from the data the
   variance grows to sf2 and the mean returns to m, as the dense GP does.

Output scaling by rotor speed (model file version 3, `FitSettings.output_scaling`): rotor drag
is proportional to rotor speed (RotorS / sitl/aero.py: -sum_i |w_i| c_d v_perp / m; rotorpy's
rotor drag likewise), and rotor speed goes as sqrt(thrust). A GP of v alone averages over the
thrusts that went with each velocity in the training mix, which need not be the mission's. So
with "rotor_speed" (the default) the GP learns g(v) on the labels divided by
    s(T) = sqrt(clip(T, T_floor, T_max) / (m g))                   (`rotor_speed_factor`)
T the collective thrust commanded with the sample (sum of the dataset's u), m g and T_max
the parameter set's hover and maximum collective thrust, stored in the model file
("thrust_scale"), and the residual is d(v, T) = s(T) g(v). The floor T_floor = 1 % of hover
(s >= 0.1) only keeps ds/dT finite for gp-full's Jacobians at zero thrust (sqrt's slope is
infinite there); the reference can ask for negative thrust, which is clipped. "none" is the
paper's form d(v) = g(v) (thrust ignored). Without a thrust (thrust=None) a scaled model gives
g(v), its residual at the hover rotor speed.

Evaluation (`GPResidual`, the ResidualModel protocol of docs/interfaces.md): numpy single point
(node 0, all three axes in one vectorised expression), numpy batched (the gp-ref precompute)
and a CasADi expression (gp-full), all the same arithmetic on the same stored arrays.

Model files are plain npz (no pickles): see `save_model` / `load_model` for the schema.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import zipfile
from dataclasses import asdict, dataclass, field, fields
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

DATA_DIR = Path(__file__).parent / "data"
DEFAULT_MODEL = "hummingbird_gp.npz"  # the shipped default (docs/gp.md says how it is made)
MODEL_FORMAT = "quadgp-gp-residual"
# 3: output scaling by rotor speed ("output_scaling", "thrust_scale"); 2: drag-shaped prior mean
# c0 + c1 v + c2 v|v| ("mean_coef"); 1: constant mean
MODEL_VERSION = 3
MEAN_TERMS = ("1", "v", "v|v|")
# the drag terms c1 v, c2 v|v| (indices into MEAN_TERMS) are fitted with c <= 0: drag opposes velocity
DRAG_TERMS = (1, 2)
MEAN_CHOICES = {"drag": 3, "constant": 1}   # FitSettings.mean -> how many of MEAN_TERMS are fitted
AXES = ("x", "y", "z")
SCALINGS = ("rotor_speed", "none")   # FitSettings.output_scaling: d = s(T) g(v), or d = g(v)
THRUST_FLOOR_RATIO = 0.01            # of hover thrust: keeps ds/dT finite at T <= 0 (module doc)


class GPModelError(ValueError):
    """A GP model file is missing, corrupted, of another version, or of the wrong shape."""


# ----------------------------------------------------------------------------------------------
# Kernel and exact 1-D GP (numpy; the training objective is in torch below)
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RBFHyper:
    """Hyperparameters of one 1-D GP. Variances, not standard deviations."""
    lengthscale: float
    signal_var: float   # sf2
    noise_var: float    # sn2, the noise of one label (a bin median of n labels: ~ sn2 pi / 2n)
    mean: tuple         # prior-mean coefficients (c0, c1, c2) of `prior_mean`


def prior_mean(c, v, absf=np.abs):
    """m(v) = c0 + c1 v + c2 v|v|: THE prior mean, for every evaluator. `c` indexes to three
    coefficients (floats, arrays broadcasting against v, or torch tensors) and `absf` is the
    library's absolute value (np.abs, torch.abs, casadi.fabs), so numpy, torch and CasADi all
    evaluate this one expression. v|v| is C^1 (derivative 2|v|), fine for the SQP's Jacobians."""
    return c[0] + c[1] * v + c[2] * v * absf(v)


def rotor_speed_factor(thrust, hover: float, maximum: float, fmin=np.minimum, fmax=np.maximum, sqrt=np.sqrt):
    """s(T) = sqrt(clip(T, T_floor, T_max) / T_hover): the rotor speed relative to hover for a
    collective thrust T (N), THE scaling of every evaluator and of the training labels. As
    `prior_mean`, the library's min/max/sqrt are passed (numpy, casadi.fmin/fmax/sqrt)."""
    return sqrt(fmin(fmax(thrust, THRUST_FLOOR_RATIO * hover), maximum) / hover)


def rbf(a: np.ndarray, b: np.ndarray, h: RBFHyper) -> np.ndarray:
    d = np.asarray(a, float)[:, None] - np.asarray(b, float)[None, :]
    return h.signal_var * np.exp(-0.5 * (d / h.lengthscale) ** 2)


@dataclass
class ExactGP1D:
    """An exact GP on (x, y) with noise `noise` (scalar or per point) added to the Gram matrix."""
    x: np.ndarray
    y: np.ndarray
    hyper: RBFHyper
    noise: np.ndarray  # (n,) noise variance per training point
    alpha: np.ndarray = field(init=False)
    _chol: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self.x = np.asarray(self.x, float)
        self.y = np.asarray(self.y, float)
        self.noise = np.broadcast_to(np.asarray(self.noise, float), self.x.shape).copy()
        A = rbf(self.x, self.x, self.hyper) + np.diag(self.noise)
        self._chol = np.linalg.cholesky(A)
        self.alpha = _chol_solve(self._chol, self.y - prior_mean(self.hyper.mean, self.x))

    def mean(self, xs: np.ndarray) -> np.ndarray:
        xs = np.asarray(xs, float)
        return prior_mean(self.hyper.mean, xs) + rbf(xs, self.x, self.hyper) @ self.alpha

    def var(self, xs: np.ndarray) -> np.ndarray:
        """Latent (noise-free) posterior variance."""
        k = rbf(self.x, xs, self.hyper)
        v = np.linalg.solve(self._chol, k)
        return np.maximum(self.hyper.signal_var - np.sum(v * v, axis=0), 0.0)


def _chol_solve(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.linalg.solve(L.T, np.linalg.solve(L, b))


# ----------------------------------------------------------------------------------------------
# Hyperparameters by maximum marginal likelihood (torch, float64)
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FitSettings:
    n_dense: int = 400          # velocity bins for the dense GP's training points (medians)
    n_inducing: int = 20        # bins for the sparse GP's inducing inputs (means)
    restarts: int = 4           # L-BFGS starts per axis (different initial length scales)
    max_iter: int = 200         # L-BFGS iterations per start
    min_noise_ratio: float = 1e-6   # noise variance floor, relative to var(y): keeps K invertible
    # length-scale bounds in units of std(v): an upper bound keeps a (near-)linear trend such as
    # rotor drag from driving l and sf2 to infinity (the RBF's linear limit), which would make
    # the Gram matrices singular and the extrapolation beyond the data grow without bound.
    min_lengthscale: float = 0.02
    # ... and at least this many inducing-bin widths (range / n_inducing): the sparse GP cannot
    # represent structure finer than its inducing grid (between the points its mean would fall
    # back to the prior), and the time-correlated noise of flight data (a flight crosses a
    # velocity bin in one stretch of time, so neighbouring bins share errors) otherwise lets
    # the marginal likelihood prefer such fine wiggles on an axis with little signal (z).
    min_lengthscale_bins: float = 1.0
    # 0.5 std of the binned velocities (~1/7 of their range) since the rotor-speed scaling: on
    # the scaled labels, which are near-linear with a slight flattening at the range's ends,
    # the likelihood's optimum under a bound of 2.0 was a global RBF bump (l = 5.5 m/s,
    # sf = 14.5 m/s^2) that carried the drag slope while the mean took c0 = +4.8, c1 = 0: in the
    # data it fitted as well (held-out truth R^2 0.999), beyond them it predicted +5.6 m/s^2 at
    # 12 m/s body-x (drag pushing forward). An RBF that long is a second trend term the mean
    # and the kernel cannot be told apart by; kept local, the mean takes the trend (c1 = -0.19)
    max_lengthscale: float = 0.5
    jitter_ratio: float = 1e-8      # jitter on the sparse Gram matrix, relative to sf2
    # jitter on the dense Gram matrix, relative to sf2: with (near-)noise-free data on a linear
    # trend sn2 falls to its floor while sf2 and l grow, and the Cholesky factorisation fails
    dense_jitter_ratio: float = 1e-6
    seed: int = 0
    # the prior mean's terms: "drag" = c0 + c1 v + c2 v|v| (the default), "constant" = c0 only
    # (version 1's model, kept for ablations: it flattens to c0 outside the data)
    mean: str = "drag"
    # fit the drag terms with c1 <= 0, c2 <= 0 (drag opposes the velocity; see `_signed_gls`);
    # False: unconstrained (the first version-2 models, for ablations)
    signed_drag: bool = True
    # "rotor_speed": learn g(v) on label / s(T) and predict s(T) g(v) (module doc); "none": the
    # paper's d = g(v)
    output_scaling: str = "rotor_speed"


def fit_hyper(x: np.ndarray, y: np.ndarray, settings: FitSettings = FitSettings(),
              rel_noise: np.ndarray | None = None, min_lengthscale: float = 0.0) -> tuple[RBFHyper, float]:
    """Maximise the exact log marginal likelihood of a 1-D RBF GP with the prior mean
    `prior_mean` (its coefficients profiled out by generalised least squares, see the module doc).

    The noise of point i is sn2 * rel_noise[i] (default 1): for bin medians, the relative
    variance of a median of n_i samples (`median_noise_ratio`), so sn2 is the noise of one label.
    `min_lengthscale` (in the units of x) raises the lower length-scale bound of the settings.

    Returns the hyperparameters and the negative log marginal likelihood per point. The data are
    standardised first (so the starts and the noise floor are scale free) and the result mapped
    back to the original units: y is centred and scaled, x only scaled inside the mean's basis
    (x/xs, x|x|/xs^2: v|v| is not shift-invariant) and centred in the kernel (which is).
    """
    import torch

    x = np.asarray(x, float)
    y = np.asarray(y, float)
    if settings.mean not in MEAN_CHOICES:
        raise ValueError(f"FitSettings.mean must be one of {sorted(MEAN_CHOICES)}, got {settings.mean!r}")
    if x.ndim != 1 or x.shape != y.shape or len(x) < 3:
        raise ValueError(f"fit_hyper needs two equal 1-D arrays of >= 3 points, got {x.shape}, {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("fit_hyper: the training data contain NaN or inf")
    xs, ys = max(float(np.std(x)), 1e-9), max(float(np.std(y)), 1e-12)
    xm, ym = float(np.mean(x)), float(np.mean(y))
    torch.manual_seed(settings.seed)
    X = torch.tensor((x - xm) / xs, dtype=torch.float64)
    Xu = torch.tensor(x / xs, dtype=torch.float64)     # scaled, not centred: the mean's input
    Y = torch.tensor((y - ym) / ys, dtype=torch.float64)
    r = np.ones_like(x) if rel_noise is None else np.asarray(rel_noise, float)
    if r.shape != x.shape or np.any(~np.isfinite(r)) or np.any(r <= 0):
        raise ValueError("fit_hyper: rel_noise must be positive, one per point")
    R = torch.tensor(r, dtype=torch.float64)
    floor = settings.min_noise_ratio
    n_terms = MEAN_CHOICES[settings.mean]
    best = None
    starts = np.geomspace(0.1, 2.0, max(1, settings.restarts))
    lb = max(settings.min_lengthscale, min_lengthscale / xs)   # bounds in units of std(x)
    ub = max(settings.max_lengthscale, 2.0 * lb)
    for l0 in starts:
        l0 = min(max(l0, 1.01 * lb), 0.99 * ub)
        raw = torch.tensor([math.log((l0 - lb) / (ub - l0)), 0.0, math.log(0.1)], dtype=torch.float64,
                           requires_grad=True)
        opt = torch.optim.LBFGS([raw], lr=1.0, max_iter=settings.max_iter, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            loss = _nlml(raw, X, Xu, Y, R, floor, lb, ub, settings.dense_jitter_ratio, n_terms,
                         settings.signed_drag)[0]
            loss.backward()
            return loss

        try:
            opt.step(closure)
            with torch.no_grad():
                loss, beta = _nlml(raw, X, Xu, Y, R, floor, lb, ub, settings.dense_jitter_ratio, n_terms,
                                   settings.signed_drag)
                loss = float(loss)
        except RuntimeError:  # a Cholesky failure in a bad start: try the next start
            continue
        if math.isfinite(loss) and (best is None or loss < best[0]):
            best = (loss, raw.detach().numpy().copy(), beta.numpy().copy())
    if best is None:
        raise RuntimeError("marginal-likelihood fit failed from every start (data degenerate?)")
    loss, r, b = best
    h = RBFHyper(
        lengthscale=float(_bounded(r[0], lb, ub) * xs),
        signal_var=float(math.exp(r[1]) * ys**2),
        noise_var=float((math.exp(r[2]) + floor) * ys**2),
        mean=unscale_mean(b, xs, ym, ys),
    )
    # per-point NLML in original units: add the Jacobian of the y standardisation
    return h, loss / len(x) + math.log(ys)


def unscale_mean(b, xs: float, ym: float, ys: float) -> tuple:
    """The training path's mean coefficients (standardised units: y = ym + ys * m_b(x / xs))
    in the original units, term by term, so that prior_mean(result, x) is the same function."""
    return (float(ym + ys * b[0]), float(ys * b[1] / xs), float(ys * b[2] / xs**2))


def _bounded(raw, lb, ub):
    """lb + (ub - lb) * sigmoid(raw): a length scale inside (lb, ub), for floats and tensors."""
    import torch

    if isinstance(raw, torch.Tensor):
        return lb + (ub - lb) * torch.sigmoid(raw)
    return lb + (ub - lb) / (1.0 + math.exp(-raw))


def _nlml(raw, X, Xu, Y, R, floor, lb, ub, jitter, n_terms=len(MEAN_TERMS), signed=True):
    """Negative log marginal likelihood (standardised units) with the prior mean's coefficients
    at their GLS optimum for these hyperparameters (drag terms sign-constrained if `signed`);
    returns (nlml, coefficients)."""
    import torch

    l = _bounded(raw[0], lb, ub)
    sf2, sn2 = torch.exp(raw[1]), torch.exp(raw[2]) + floor
    d = X[:, None] - X[None, :]
    K = sf2 * torch.exp(-0.5 * (d / l) ** 2) + torch.diag(sn2 * R + jitter * sf2)
    L = torch.linalg.cholesky(K)
    eye = torch.eye(len(MEAN_TERMS), dtype=torch.float64)
    H = torch.stack([prior_mean(e, Xu, torch.abs) for e in eye[:n_terms]], dim=1)   # (n,terms): basis
    KH = torch.cholesky_solve(H, L)
    beta = _signed_gls(H.T @ KH, KH.T @ Y, n_terms, DRAG_TERMS if signed else ())
    r = (Y - prior_mean(beta, Xu, torch.abs))[:, None]
    a = torch.cholesky_solve(r, L)
    n = len(X)
    nlml = 0.5 * (r * a).sum() + torch.log(torch.diagonal(L)).sum() + 0.5 * n * math.log(2 * math.pi)
    return nlml, beta.detach()


def _signed_gls(G, g, n_terms, signed_terms=DRAG_TERMS):
    """The GLS coefficients c = argmin (y - Hc)' K^-1 (y - Hc) with the drag terms' signs
    constrained: c1 <= 0 and c2 <= 0 (`signed_terms`, default `DRAG_TERMS`), i.e. neither drag
    term can push along the velocity. G = H'K^-1H, g = H'K^-1y. The objective is the convex
    quadratic c'Gc - 2g'c, so the constrained optimum is the unconstrained optimum of the best feasible active set: every
    subset of the sign-constrained terms is tried fixed at zero (at most four solves of <= 3x3)
    and the feasible solution with the lowest objective kept. Without this the shipped model's
    x axis fitted c2 = +0.023 (its mean peaked at 8.3 m/s and fell beyond: drag pushing forward).
    Returns the (len(MEAN_TERMS),) coefficients, zero beyond n_terms."""
    import itertools

    import torch

    signed = [i for i in signed_terms if i < n_terms]
    best, best_obj = None, None
    for k in range(len(signed) + 1):
        for fixed in itertools.combinations(signed, k):
            free = [i for i in range(n_terms) if i not in fixed]
            Gf = G[free][:, free]
            # a tiny ridge keeps G invertible when the data barely span a term (an axis at rest)
            cf = torch.linalg.solve(Gf + 1e-9 * torch.eye(len(free), dtype=G.dtype), g[free])
            c = torch.zeros(len(MEAN_TERMS), dtype=G.dtype)
            c[free] = cf
            if any(float(c[i].detach()) > 0.0 for i in signed):
                continue
            obj = float((c[:n_terms] @ G @ c[:n_terms] - 2.0 * g @ c[:n_terms]).detach())
            if best is None or obj < best_obj:
                best, best_obj = c, obj
    return best   # never None: all signed terms fixed at zero is always feasible


# ----------------------------------------------------------------------------------------------
# Binning (the paper: medians of 400 bins for the dense GP, means of 20 bins for Z)
# ----------------------------------------------------------------------------------------------
def _bin_index(x: np.ndarray, n_bins: int) -> np.ndarray:
    lo, hi = float(np.min(x)), float(np.max(x))
    if hi <= lo:
        return np.zeros(len(x), dtype=int)
    return np.minimum(((x - lo) / (hi - lo) * n_bins).astype(int), n_bins - 1)


def bin_medians(x: np.ndarray, y: np.ndarray, n_bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Median (x, y) and sample count of each non-empty equal-width bin of x.

    Medians resist label outliers. The counts matter: at the edges of the velocity range a bin
    holds one or two samples, in the middle hundreds, so the medians' noise differs by 10x.
    """
    idx = _bin_index(x, n_bins)
    xs, ys, ns = [], [], []
    for b in np.unique(idx):
        sel = idx == b
        xs.append(np.median(x[sel]))
        ys.append(np.median(y[sel]))
        ns.append(int(sel.sum()))
    return np.array(xs), np.array(ys), np.array(ns)


def median_noise_ratio(counts: np.ndarray) -> np.ndarray:
    """Variance of the median of n Gaussian samples relative to one sample: ~ pi / (2n) for
    large n (and at most 1: the median of one sample is that sample)."""
    return np.minimum(1.0, np.pi / (2.0 * np.asarray(counts, float)))


def bin_means(x: np.ndarray, n_bins: int) -> np.ndarray:
    idx = _bin_index(x, n_bins)
    return np.array([np.mean(x[idx == b]) for b in np.unique(idx)])


# ----------------------------------------------------------------------------------------------
# The trained model: per axis a dense GP (kept for plots and checks) and the sparse GP (flown)
# ----------------------------------------------------------------------------------------------
@dataclass
class AxisModel:
    hyper: RBFHyper
    dense: ExactGP1D
    sparse: ExactGP1D          # conditioned on (Z, mu_Z) with pseudo-noise D
    nlml: float                # dense NLML per point at the optimum

    @property
    def Z(self) -> np.ndarray:
        return self.sparse.x


def fit_axis(v: np.ndarray, a: np.ndarray, settings: FitSettings = FitSettings()) -> AxisModel:
    """Dense GP on bin medians, then the sparse GP from the dense posterior at the bin means."""
    xd, yd, counts = bin_medians(v, a, settings.n_dense)
    rel = median_noise_ratio(counts)
    if len(xd) < 3:
        raise ValueError(f"only {len(xd)} distinct velocity bins: the data do not vary along this axis")
    width = (float(np.max(v)) - float(np.min(v))) / settings.n_inducing
    hyper, nlml = fit_hyper(xd, yd, settings, rel, settings.min_lengthscale_bins * width)
    dense = ExactGP1D(xd, yd, hyper, hyper.noise_var * rel + settings.dense_jitter_ratio * hyper.signal_var)
    Z = bin_means(v, settings.n_inducing)
    mu_z, s2_z = dense.mean(Z), dense.var(Z)
    jitter = settings.jitter_ratio * hyper.signal_var
    sparse = ExactGP1D(Z, mu_z, hyper, s2_z + jitter)
    return AxisModel(hyper, dense, sparse, nlml)


@dataclass
class TrainInfo:
    """What goes into the model file's metadata besides the arrays."""
    params: str = "unknown"
    noise: str = "unknown"            # the measurement-noise level of the data (e.g. "paper", "none")
    dataset_sha256: str = ""
    dataset_path: str = ""
    n_samples: int = 0
    created: str = ""
    settings: dict = field(default_factory=dict)
    summary: list = field(default_factory=list)  # per axis: fit numbers
    evaluation: dict = field(default_factory=dict)  # held-out scores: {name: {labels: [R2 x, y, z]}}
    notes: str = ""


def train_gp_residual(v_body: np.ndarray, label: np.ndarray, settings: FitSettings = FitSettings(),
                      info: TrainInfo | None = None, progress: bool = False, thrust: np.ndarray | None = None,
                      thrust_scale: tuple[float, float] | None = None) -> "GPResidual":
    """Train the three axis GPs on body velocities (n,3) and body acceleration errors (n,3).

    ``output_scaling = "rotor_speed"`` needs the collective thrust commanded with each sample
    (``thrust``, (n,) N) and the parameter set's (hover m g, maximum) collective thrust
    (``thrust_scale``): the GPs learn label / s(T) (module doc)."""
    v_body = np.asarray(v_body, float)
    label = np.asarray(label, float)
    if v_body.ndim != 2 or v_body.shape[1] != 3 or label.shape != v_body.shape:
        raise ValueError(f"train needs v_body and label of shape (n,3), got {v_body.shape}, {label.shape}")
    if settings.output_scaling not in SCALINGS:
        raise ValueError(f"FitSettings.output_scaling must be one of {SCALINGS}, got {settings.output_scaling!r}")
    scaled = settings.output_scaling == "rotor_speed"
    ok = np.all(np.isfinite(v_body), axis=1) & np.all(np.isfinite(label), axis=1)
    if scaled:
        if thrust is None or thrust_scale is None:
            raise ValueError("output_scaling 'rotor_speed' needs the samples' thrust and the set's thrust_scale "
                             "(hover m g, maximum); or train with output_scaling 'none'")
        thrust = np.asarray(thrust, float).reshape(-1)
        if thrust.shape != (len(v_body),):
            raise ValueError(f"thrust must have one value per sample, got {thrust.shape} for {len(v_body)}")
        hover, tmax = (float(t) for t in thrust_scale)
        if not (0.0 < hover < tmax and math.isfinite(tmax)):
            raise ValueError(f"thrust_scale must be 0 < hover < maximum, got {thrust_scale}")
        ok &= np.isfinite(thrust)
    if ok.sum() < 3 * settings.n_inducing:
        raise ValueError(f"only {int(ok.sum())} finite samples: too few to train")
    v_body, label = v_body[ok], label[ok]
    if scaled:
        label = label / rotor_speed_factor(thrust[ok], hover, tmax)[:, None]
    axes = _fit_axes(v_body, label, settings, progress)
    info = info or TrainInfo()
    info.settings = asdict(settings)
    info.n_samples = int(len(v_body))
    info.created = info.created or datetime.now(timezone.utc).isoformat(timespec="seconds")
    model = GPResidual.from_axes(axes, info, settings.output_scaling,
                                 (hover, tmax) if scaled else (0.0, 0.0))
    info.summary = [fit_summary(ax, v_body[:, i], label[:, i]) | {"axis": AXES[i]} for i, ax in enumerate(axes)]
    model.info = info
    return model


def _fit_axes(v_body: np.ndarray, label: np.ndarray, settings: FitSettings, progress: bool) -> list[AxisModel]:
    """The three independent axis fits, two at a time in threads: torch's kernels release the GIL
    (one intra-op thread each, as train sets it), 15.5 -> 10.7 s for the three on 2 cores at load
    4; each fit is its own computation, so the models are those of a serial fit, bit for bit."""
    from concurrent.futures import ThreadPoolExecutor
    workers = max(1, min(3, (os.cpu_count() or 1)))
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(fit_axis, v_body[:, i], label[:, i], settings) for i in range(3)]
        if progress:
            from tqdm import tqdm
            with tqdm(total=3, desc="GP axes", unit="axis") as bar:
                for f in futures:
                    f.result()
                    bar.update(1)
        return [f.result() for f in futures]


def explained_variance(pred: np.ndarray, target: np.ndarray) -> np.ndarray:
    """1 - Var(target - pred) / Var(target), per column (the R^2 of the regression)."""
    pred, target = np.atleast_2d(pred), np.atleast_2d(target)
    return 1.0 - np.var(target - pred, axis=0) / np.maximum(np.var(target, axis=0), 1e-300)


def fit_summary(ax: AxisModel, v: np.ndarray, a: np.ndarray) -> dict:
    lo, hi = float(np.min(v)), float(np.max(v))
    grid = np.linspace(lo, hi, 200)
    return {
        "n_dense": int(len(ax.dense.x)),
        "n_inducing": int(len(ax.Z)),
        "lengthscale": ax.hyper.lengthscale,
        "signal_std": math.sqrt(ax.hyper.signal_var),
        "noise_std": math.sqrt(ax.hyper.noise_var),
        "prior_mean": list(ax.hyper.mean),   # (c0, c1, c2) of c0 + c1 v + c2 v|v|
        "nlml_per_point": ax.nlml,
        "v_range": [lo, hi],
        "r2_dense_train": float(explained_variance(ax.dense.mean(v)[:, None], a[:, None])[0]),
        "r2_sparse_train": float(explained_variance(ax.sparse.mean(v)[:, None], a[:, None])[0]),
        "max_sparse_dense_gap": float(np.max(np.abs(ax.sparse.mean(grid) - ax.dense.mean(grid)))),
    }


@dataclass(eq=False)
class GPResidual:
    """The flown model: three sparse GPs. Implements models.residual.ResidualModel.

    Arrays are padded to a common number M of inducing points; padded entries have alpha = 0
    and Z = 0, so they add exactly zero to the mean (variance uses the per-axis count). Built
    by keyword only (`from_axes` after training, `load_model` from a file): sixteen arrays of
    like shapes must not be matched up by position.
    """
    Z: np.ndarray                 # (3,M) inducing inputs
    alpha: np.ndarray             # (3,M) A^-1 (mu_Z - m)
    count: np.ndarray             # (3,) inducing points per axis
    A_chol: np.ndarray            # (3,M,M) Cholesky factor of A = K_ZZ + D
    lengthscale: np.ndarray       # (3,) hyperparameters l, sf2, sn2
    signal_var: np.ndarray
    noise_var: np.ndarray
    mean_coef: np.ndarray         # (3,3) per axis the prior mean's (c0, c1, c2), see `prior_mean`
    dense_x: np.ndarray           # (3,Nd) the dense GP: inputs, targets, noise, alpha
    dense_y: np.ndarray
    dense_noise: np.ndarray
    dense_alpha: np.ndarray
    dense_count: np.ndarray       # (3,) dense points per axis
    pseudo_targets: np.ndarray    # (3,M) dense posterior mean and variance at Z
    pseudo_noise: np.ndarray
    # the residual is s(T) g(v) ("rotor_speed") or g(v) ("none"); thrust_scale (2,) = the
    # parameter set's collective hover thrust m g and maximum T_max (N) of s(T), zeros for "none"
    output_scaling: str
    thrust_scale: np.ndarray
    info: TrainInfo = field(default_factory=TrainInfo)
    content_sha256: str = ""      # the file's content hash, when loaded from one

    def __post_init__(self) -> None:
        self.count = self.count.astype(int)
        self.dense_count = self.dense_count.astype(int)
        self.output_scaling = str(self.output_scaling)
        if self.output_scaling not in SCALINGS:
            raise GPModelError(f"output_scaling {self.output_scaling!r} unknown: one of {SCALINGS}")
        self.thrust_scale = np.asarray(self.thrust_scale, float).reshape(2)
        self.scaled = self.output_scaling == "rotor_speed"
        self._hover, self._tmax = float(self.thrust_scale[0]), float(self.thrust_scale[1])
        if self.scaled and not 0.0 < self.thrust_scale[0] < self.thrust_scale[1]:
            raise GPModelError(f"thrust_scale {self.thrust_scale.tolist()} must be 0 < hover < maximum")
        self._dense_chol: dict[int, np.ndarray] = {}  # built when first needed (plots, checks)
        # precomputed for the single-point evaluator: one vectorised expression for 3 axes
        self._nhl2 = (-0.5 / self.lengthscale**2)[:, None]        # (3,1)
        self._w = self.signal_var[:, None] * self.alpha            # (3,M): sf2 folded into alpha
        self._c = self.mean_coef.T.copy()                          # (3 terms, 3 axes) for prior_mean

    @classmethod
    def from_axes(cls, axes: list[AxisModel], info: TrainInfo | None = None, output_scaling: str = "none",
                  thrust_scale=(0.0, 0.0)) -> "GPResidual":
        M = max(len(a.Z) for a in axes)
        Nd = max(len(a.dense.x) for a in axes)
        Z, alpha, A_chol = np.zeros((3, M)), np.zeros((3, M)), np.zeros((3, M, M))
        tz, nz = np.zeros((3, M)), np.zeros((3, M))
        dx, dy, dn, da = np.zeros((3, Nd)), np.zeros((3, Nd)), np.zeros((3, Nd)), np.zeros((3, Nd))
        for i, a in enumerate(axes):
            m, n = len(a.Z), len(a.dense.x)
            Z[i, :m], alpha[i, :m], A_chol[i, :m, :m] = a.Z, a.sparse.alpha, a.sparse._chol
            tz[i, :m], nz[i, :m] = a.sparse.y, a.sparse.noise
            dx[i, :n], dy[i, :n], dn[i, :n], da[i, :n] = a.dense.x, a.dense.y, a.dense.noise, a.dense.alpha
        hs = [a.hyper for a in axes]
        return cls(Z=Z, alpha=alpha, count=np.array([len(a.Z) for a in axes]), A_chol=A_chol,
                   lengthscale=np.array([h.lengthscale for h in hs]),
                   signal_var=np.array([h.signal_var for h in hs]),
                   noise_var=np.array([h.noise_var for h in hs]),
                   mean_coef=np.array([h.mean for h in hs], float).reshape(3, len(MEAN_TERMS)),
                   dense_x=dx, dense_y=dy, dense_noise=dn, dense_alpha=da,
                   dense_count=np.array([len(a.dense.x) for a in axes]),
                   pseudo_targets=tz, pseudo_noise=nz, output_scaling=output_scaling,
                   thrust_scale=np.asarray(thrust_scale, float), info=info or TrainInfo())

    # ---- the three evaluators (ResidualModel) ---------------------------------------------
    # ``thrust``: the collective thrust (N) the residual goes with (a scaled model multiplies
    # g(v) by s(T)); None: g(v), the residual at hover rotor speed. "none" models ignore it.
    def scale(self, thrust):
        """s(T) for numpy thrusts (scalar or (n,)); 1 for an unscaled model or thrust None."""
        if not self.scaled or thrust is None:
            return 1.0
        if np.ndim(thrust) == 0:     # node 0's scalar: the same function with math's min/max/sqrt (~1 us)
            return rotor_speed_factor(float(thrust), self._hover, self._tmax, min, max, math.sqrt)
        return rotor_speed_factor(np.asarray(thrust, float), self._hover, self._tmax)

    def predict(self, v_body: np.ndarray, thrust: float | None = None) -> np.ndarray:
        """Node 0: (3,) body velocity -> (3,) body acceleration error. ~ a few microseconds."""
        v = np.asarray(v_body, float).reshape(3)
        d = v[:, None] - self.Z                                    # (3,M)
        return ((np.exp(d * d * self._nhl2) * self._w).sum(axis=1) + prior_mean(self._c, v)) * self.scale(thrust)

    def predict_batch(self, v_body: np.ndarray, thrust: np.ndarray | None = None) -> np.ndarray:
        """(n,3) [and thrusts (n,)] -> (n,3), same arithmetic as `predict`, vectorised over points."""
        v = np.asarray(v_body, float)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"predict_batch needs shape (n,3), got {v.shape}")
        d = v[:, :, None] - self.Z[None]                        # (n,3,M)
        k = np.exp(d * d * self._nhl2[None])
        g = np.einsum("nam,am->na", k, self._w) + prior_mean(self._c, v)
        return g if not self.scaled or thrust is None else g * self._scale_rows(thrust, len(v))

    def _scale_rows(self, thrust, n: int) -> np.ndarray:
        s = np.asarray(self.scale(thrust), float).reshape(-1)
        if s.shape != (n,):
            raise ValueError(f"thrust must have one value per point: {s.shape} for {n} points")
        return s[:, None]

    def casadi_numbers(self) -> np.ndarray:
        """The model's numbers in its CasADi expression, in the order ``casadi(..., numbers)``
        reads them: per axis the inducing points, the weights, -1/(2 l^2), the mean's
        coefficients; then (scaled) hover and maximum thrust. As inputs of a compiled function
        they make its C the same for every model of this shape (offboard.ocp: gp-full)."""
        parts = []
        for i in range(3):
            m = int(self.count[i])
            parts += [self.Z[i, :m], self._w[i, :m], self._nhl2[i], self.mean_coef[i]]
        if self.scaled:
            parts.append(self.thrust_scale)
        return np.concatenate(parts).astype(float)

    def casadi(self, v_body, thrust=None, numbers=None):
        """Symbolic (3,1) [and the collective thrust, scalar] -> (3,1) for the gp-full MPC (SX or MX).
        ``numbers``: a symbolic vector laid out as :meth:`casadi_numbers` (None: the model's own
        values as constants)."""
        import casadi as ca

        th = ca.DM(self.casadi_numbers()) if numbers is None else numbers
        out, o = [], 0
        for i in range(3):
            m, nc = int(self.count[i]), self.mean_coef.shape[1]
            z, w, nhl2, c = th[o:o + m], th[o + m:o + 2 * m], th[o + 2 * m], th[o + 2 * m + 1:o + 2 * m + 1 + nc]
            o += 2 * m + 1 + nc
            d = v_body[i] - z
            out.append(ca.dot(ca.exp(d * d * nhl2), w) + prior_mean([c[j] for j in range(nc)], v_body[i], ca.fabs))
        g = ca.vertcat(*out)
        if not self.scaled or thrust is None:
            return g
        return g * rotor_speed_factor(thrust, th[o], th[o + 1], ca.fmin, ca.fmax, ca.sqrt)

    def variance_batch(self, v_body: np.ndarray, include_noise: bool = False,
                       thrust: np.ndarray | None = None) -> np.ndarray:
        """(n,3) latent predictive variance of the sparse GP (plus the label noise sn2 if asked);
        with a scaled model and thrusts, of s(T) g(v): times s^2."""
        v = np.asarray(v_body, float)
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"variance_batch needs shape (n,3), got {v.shape}")
        out = np.empty_like(v)
        for i in range(3):
            m = int(self.count[i])
            d = v[:, i, None] - self.Z[i, None, :m]
            k = self.signal_var[i] * np.exp(d * d * self._nhl2[i, 0])
            w = np.linalg.solve(self.A_chol[i, :m, :m], k.T)     # L^-1 k: stable, unlike A^-1
            out[:, i] = self.signal_var[i] - np.sum(w * w, axis=0)
        out = np.maximum(out, 0.0)
        out = out + self.noise_var if include_noise else out
        return out if not self.scaled or thrust is None else out * self._scale_rows(thrust, len(v)) ** 2

    # ---- the dense GP, for plots and checks ------------------------------------------------
    def dense_mean(self, axis: int, v: np.ndarray) -> np.ndarray:
        n = int(self.dense_count[axis])
        d = np.asarray(v, float)[:, None] - self.dense_x[axis, None, :n]
        k = self.signal_var[axis] * np.exp(d * d * self._nhl2[axis, 0])
        return k @ self.dense_alpha[axis, :n] + prior_mean(self.mean_coef[axis], np.asarray(v, float))

    def dense_var(self, axis: int, v: np.ndarray) -> np.ndarray:
        n = int(self.dense_count[axis])
        d = self.dense_x[axis, :n, None] - np.asarray(v, float)[None, :]
        k = self.signal_var[axis] * np.exp(d * d * self._nhl2[axis, 0])
        if axis not in self._dense_chol:
            h, x = self.hyper(axis), self.dense_x[axis, :n]
            self._dense_chol[axis] = np.linalg.cholesky(rbf(x, x, h) + np.diag(self.dense_noise[axis, :n]))
        w = np.linalg.solve(self._dense_chol[axis], k)
        return np.maximum(self.signal_var[axis] - np.sum(w * w, axis=0), 0.0)

    def dense_training_points(self, axis: int) -> np.ndarray:
        return self.dense_x[axis, : int(self.dense_count[axis])]

    def hyper(self, axis: int) -> RBFHyper:
        return RBFHyper(float(self.lengthscale[axis]), float(self.signal_var[axis]),
                        float(self.noise_var[axis]), tuple(float(c) for c in self.mean_coef[axis]))

    # ---- files -----------------------------------------------------------------------------
    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "Z": self.Z, "alpha": self.alpha, "count": self.count, "A_chol": self.A_chol,
            "lengthscale": self.lengthscale, "signal_var": self.signal_var,
            "noise_var": self.noise_var, "mean_coef": self.mean_coef,
            "pseudo_targets": self.pseudo_targets, "pseudo_noise": self.pseudo_noise,
            "dense_x": self.dense_x, "dense_y": self.dense_y, "dense_noise": self.dense_noise,
            "dense_alpha": self.dense_alpha, "dense_count": self.dense_count,
            "output_scaling": np.array(self.output_scaling), "thrust_scale": self.thrust_scale,
        }

    @classmethod
    def from_arrays(cls, arrays: dict[str, np.ndarray], info: TrainInfo, content_sha256: str = "") -> "GPResidual":
        """The inverse of `arrays` (other arrays, the stored checks, are ignored)."""
        names = [f.name for f in fields(cls) if f.name not in ("info", "content_sha256")]
        return cls(**{n: arrays[n] for n in names}, info=info, content_sha256=content_sha256)


# ----------------------------------------------------------------------------------------------
# Model file: npz, plain arrays + a JSON metadata string; verified on load
# ----------------------------------------------------------------------------------------------
# Schema (version 3; version 2 had no output scaling (d = g(v)), version 1 a constant "prior_mean"
# (3,) instead of "mean_coef"). M = inducing points (padded), Nd = dense points (padded), per axis x, y, z:
#   format (str), version (int), metadata (str, JSON: TrainInfo + content_sha256)
#   Z (3,M), alpha (3,M), count (3,) int, A_chol (3,M,M)       sparse GP: mean; Cholesky of A for var
#   lengthscale, signal_var, noise_var (3,)                    shared hyperparameters
#   mean_coef (3,3)                                             per axis c0, c1, c2 of the prior mean
#   pseudo_targets, pseudo_noise (3,M)                          dense posterior at Z
#   dense_x, dense_y, dense_noise, dense_alpha (3,Nd), dense_count (3,)   the dense GP
#   output_scaling (str) "rotor_speed" | "none", thrust_scale (2,)  d = s(T) g(v): hover m g, T_max (N)
#   check_v (K,3), check_thrust (K,), check_mean (K,3), check_var (K,3)   reference predictions
_SHAPES = {  # name -> shape pattern; "M", "N", "K" are consistent symbols
    "Z": (3, "M"), "alpha": (3, "M"), "count": (3,), "A_chol": (3, "M", "M"),
    "lengthscale": (3,), "signal_var": (3,), "noise_var": (3,), "mean_coef": (3, 3),
    "pseudo_targets": (3, "M"), "pseudo_noise": (3, "M"),
    "dense_x": (3, "N"), "dense_y": (3, "N"), "dense_noise": (3, "N"), "dense_alpha": (3, "N"),
    "dense_count": (3,), "thrust_scale": (2,),
    "check_v": ("K", 3), "check_thrust": ("K",), "check_mean": ("K", 3), "check_var": ("K", 3),
}
CHECK_TOL = 1e-9


def _content_hash(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(name.encode())
        h.update(str(a.dtype).encode() + str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()


def check_points(model: GPResidual, n: int = 16) -> np.ndarray:
    """Deterministic check inputs spanning the inducing range of each axis (and a bit beyond)."""
    lo = np.array([model.Z[i, : model.count[i]].min() for i in range(3)])
    hi = np.array([model.Z[i, : model.count[i]].max() for i in range(3)])
    s = np.linspace(-0.1, 1.1, n)[:, None]
    return lo + s * (hi - lo)


def check_thrusts(model: GPResidual, n: int = 16) -> np.ndarray:
    """Check thrusts from below zero to beyond the maximum (the clip), hover-based; arbitrary
    but deterministic for an unscaled model (ignored there)."""
    hover = float(model.thrust_scale[0]) if model.scaled else 1.0
    top = float(model.thrust_scale[1]) if model.scaled else 2.0
    return np.linspace(-0.1 * hover, 1.1 * top, n)


def save_model(model: GPResidual, path: str | Path) -> Path:
    path = Path(path)
    arrays = dict(model.arrays())
    cv, ct = check_points(model), check_thrusts(model)
    arrays.update(check_v=cv, check_thrust=ct, check_mean=model.predict_batch(cv, ct),
                  check_var=model.variance_batch(cv, thrust=ct))
    arrays = {k: np.asarray(v) for k, v in arrays.items()}
    meta = asdict(model.info) | {"content_sha256": _content_hash(arrays)}
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as f:
        np.savez(f, format=np.array(MODEL_FORMAT), version=np.array(MODEL_VERSION),
                 metadata=np.array(json.dumps(meta)), **arrays)
    return path


def load_model(path: str | Path) -> GPResidual:
    """Load and verify a model file. Any problem raises GPModelError saying what to do."""
    path = Path(path)
    redo = "retrain it with `quadgp train DATASET -o MODEL`"
    if not path.is_file():
        raise GPModelError(f"GP model file {str(path)!r} does not exist; {redo}")
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as exc:
        raise GPModelError(f"{path}: not a readable npz GP model file ({exc}); {redo}") from exc
    fmt = str(data.pop("format", ""))
    if fmt != MODEL_FORMAT:
        raise GPModelError(f"{path}: not a quadgp GP model (format {fmt!r}, expected {MODEL_FORMAT!r})")
    try:
        version = int(data.pop("version", -1))
    except (TypeError, ValueError):
        version = -1
    if version != MODEL_VERSION:
        old = {1: " (version 1: a constant prior mean, which does not extrapolate like drag)",
               2: " (version 2: no rotor-speed output scaling, its residual ignores the thrust)"}.get(version, "")
        raise GPModelError(f"{path}: GP model file version {version}{old}, this quadgp reads version "
                           f"{MODEL_VERSION}; regenerate it: `quadgp gp-default` for the shipped model, "
                           f"`quadgp train DATASET -o MODEL` for your own")
    try:
        meta = json.loads(str(data.pop("metadata")))
    except (KeyError, json.JSONDecodeError) as exc:
        raise GPModelError(f"{path}: metadata missing or not JSON ({exc}); {redo}") from exc
    _check_shapes(path, data)
    scaling = str(data.get("output_scaling", ""))
    if scaling not in SCALINGS:
        raise GPModelError(f"{path}: output_scaling {scaling!r} missing or unknown (one of {SCALINGS}); {redo}")
    if _content_hash(data) != meta.get("content_sha256"):
        raise GPModelError(f"{path}: arrays do not match the file's content hash (corrupted or edited); {redo}")
    stored_hash = meta.pop("content_sha256")
    known = {f for f in TrainInfo.__dataclass_fields__}
    info = TrainInfo(**{k: v for k, v in meta.items() if k in known})
    model = GPResidual.from_arrays(data, info, stored_hash)
    cv, ct = data["check_v"], data["check_thrust"]
    err_m = np.max(np.abs(model.predict_batch(cv, ct) - data["check_mean"]))
    err_v = np.max(np.abs(model.variance_batch(cv, thrust=ct) - data["check_var"]))
    if not (err_m <= CHECK_TOL and err_v <= CHECK_TOL):
        raise GPModelError(f"{path}: predictions differ from the stored checks by {max(err_m, err_v):.3g} "
                           f"(> {CHECK_TOL}); the file or this code is inconsistent; {redo}")
    return model


def _check_shapes(path: Path, data: dict[str, np.ndarray]) -> None:
    missing = sorted(set(_SHAPES) - set(data))
    if missing:
        raise GPModelError(f"{path}: missing arrays {missing}: not a complete version-{MODEL_VERSION} GP model")
    sym: dict[str, int] = {}
    for name, pattern in _SHAPES.items():
        a = data[name]
        ok = a.ndim == len(pattern) and a.dtype.kind in "fi"
        for dim, p in zip(a.shape, pattern) if ok else ():
            if isinstance(p, int):
                ok &= dim == p
            else:
                ok &= sym.setdefault(p, dim) == dim
        if not ok:
            raise GPModelError(f"{path}: array {name!r} has shape {a.shape} dtype {a.dtype}, "
                               f"expected {pattern} numeric (inconsistent or foreign model file)")
        if not np.all(np.isfinite(a)):
            raise GPModelError(f"{path}: array {name!r} contains NaN or inf")
    M, N = sym["M"], sym["N"]
    if np.any(data["count"] < 1) or np.any(data["count"] > M) or np.any(data["dense_count"] > N):
        raise GPModelError(f"{path}: point counts out of range")
    if np.any(data["lengthscale"] <= 0) or np.any(data["signal_var"] <= 0) or np.any(data["noise_var"] < 0):
        raise GPModelError(f"{path}: non-positive hyperparameters")


def default_model_path() -> Path:
    return DATA_DIR / DEFAULT_MODEL


def describe(model: GPResidual) -> str:
    """A short human-readable summary (for `quadgp train` and logs)."""
    lines = [f"  output: {'s(T) g(v), s = sqrt(T / %.4g N)' % model.thrust_scale[0] if model.scaled else 'g(v)'}"
             f" (output_scaling {model.output_scaling!r})"]
    for i, ax in enumerate(AXES):
        c = model.mean_coef[i]
        lines.append(f"  {ax}: l={model.lengthscale[i]:.3g} m/s  sf={math.sqrt(model.signal_var[i]):.3g}  "
                     f"sn={math.sqrt(model.noise_var[i]):.3g} m/s^2  "
                     f"m(v)={c[0]:+.3g}{c[1]:+.3g}v{c[2]:+.3g}v|v|  "
                     f"inducing={model.count[i]}  dense={model.dense_count[i]}")
    return "\n".join(lines)
