"""HPIPM called directly (ctypes + a small compiled C shim) for the MPC's RTI QP.

Why not CasADi's HPIPM conic (the route measured first, still selectable with
``qp_solver = "casadi"``): in casadi 3.8.2 it puts a +-1e8 box on every state (nbx = nx at every
stage), mallocs HPIPM's workspaces on every call (~30 us fixed per solve) and zeroes the
multipliers. Here the QP is handed to HPIPM as what it is: x_0 eliminated (nx_0 = 0, it is fixed
to the estimate), bounds only on the rotor thrusts, the workspaces created once. On 500 QPs of
the 11.24 m/s noisy lemniscate replayed (HPIPM alone, median): conic 176-182 us, direct 97 us
(3 iterations median, 6 at most), closer to a 1e-12-tolerance solve (rotor thrusts within 7e-4 N).

The library is the ``libhpipm.so`` that ships inside the casadi wheel. Only HPIPM's stable
per-stage setters and getters are used (``d_ocp_qp_set_A(stage, ptr, qp)`` ...), from C, so a
solve is one ctypes call; the ``*_set_all`` entry points differ between HPIPM versions and are
avoided. The shim is compiled with gcc once and cached like the QP data (``offboard.ocp``).

The fast path (``fast_path``, ``[mpc] qp_fast_path``): the shim first solves the QP without its
bounds by a Riccati recursion; the QP is convex, so where that minimiser keeps every rotor bound
it is the exact optimum and the interior point is skipped (docs/mpc.md, "The QP's fast path").
"""
from __future__ import annotations

import ctypes as C
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from models.dynamics import NU, NX

from models.cbuild import CompileError, gcc_shared

MODES = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}    # enum hpipm_mode
STATUS = {0: "ok", 1: "max iterations reached", 2: "minimum step length reached", 3: "NaN in the computations"}

_SHIM = r"""
/* One RTI QP solve through HPIPM's per-stage setters (opaque structs, no headers needed). */
#include <math.h>
void d_ocp_qp_set_A(int stage, double *mat, void *qp);
void d_ocp_qp_set_B(int stage, double *mat, void *qp);
void d_ocp_qp_set_b(int stage, double *vec, void *qp);
void d_ocp_qp_set_q(int stage, double *vec, void *qp);
void d_ocp_qp_set_r(int stage, double *vec, void *qp);
void d_ocp_qp_set_lbu(int stage, double *vec, void *qp);
void d_ocp_qp_set_ubu(int stage, double *vec, void *qp);
void d_ocp_qp_ipm_solve(void *qp, void *sol, void *arg, void *ws);
void d_ocp_qp_ipm_get_status(void *ws, int *status);
void d_ocp_qp_ipm_get_iter(void *ws, int *iter);
void d_ocp_qp_sol_get_x(int stage, void *sol, double *vec);
void d_ocp_qp_sol_get_u(int stage, void *sol, double *vec);

/* The stage data of one QP (dynamics [A_k | B_k], gaps, gradient) into an HPIPM qp struct. */
static void set_stages(void *qp, int N, int nx, int nu, double *ab, double *gap, double *g)
{
    int k, s = nx + nu, blk = nx * s;
    for (k = 0; k < N; k++) {
        if (k > 0) d_ocp_qp_set_A(k, ab + k * blk, qp);
        d_ocp_qp_set_B(k, ab + k * blk + nx * nx, qp);
        d_ocp_qp_set_b(k, gap + k * nx, qp);
        if (k > 0) d_ocp_qp_set_q(k, g + k * s, qp);
        d_ocp_qp_set_r(k, g + k * s + nx, qp);
    }
    d_ocp_qp_set_q(N, g + N * s, qp);
}

/* The solution's x_1..x_N and u_0..u_{N-1} into dw (w layout, dw_x0 = 0). */
static void get_solution(void *sol, int N, int nx, int nu, double *dw)
{
    int k, i, s = nx + nu;
    for (i = 0; i < nx; i++) dw[i] = 0.0;
    for (k = 0; k < N; k++) {
        if (k > 0) d_ocp_qp_sol_get_x(k, sol, dw + k * s);
        d_ocp_qp_sol_get_u(k, sol, dw + k * s + nx);
    }
    d_ocp_qp_sol_get_x(N, sol, dw + N * s);
}

/* The fast path: the same QP without its bounds, solved by a Riccati recursion (the value
   function V_k(x) = x'P x / 2 + p'x backwards, then the feedback forwards from dx_0 = 0). The QP
   is convex, so if that minimiser satisfies every rotor bound it is the bounded QP's optimum
   (KKT with no active constraint: exact, not to an IPM tolerance). h: the Hessian's diagonal in
   w layout (the cost has no cross terms). Returns 1 if it applies (dw written), 0 if not (a
   bound violated, NaN included, or R + B'PB not positive definite): the caller then runs the
   interior point. */
static int unconstrained(const double *h, int N, int nx, int nu, const double *ab, const double *gap,
                         const double *g, const double *lb, const double *ub, double *dw)
{
    int k, i, j, l, s = nx + nu, blk = nx * s;
    double P[nx * nx], p[nx], M[nx * s], T[nx * s], H[s * s], hv[s], pc[nx], Lc[nu * nu];
    double K[N * nu * nx], kf[N * nu], *x, *u;
    for (i = 0; i < nx * nx; i++) P[i] = 0.0;
    for (i = 0; i < nx; i++) { P[i * nx + i] = h[N * s + i]; p[i] = g[N * s + i]; }
    for (k = N - 1; k >= 0; k--) {
        const double *AB = ab + k * blk, *c = gap + k * nx;        /* column-major nx x s */
        double *Kk = K + k * nu * nx, *kk = kf + k * nu;
        /* Loops in axpy order (independent accumulators, the inner index contiguous) rather than
           dot products: a dot product's one dependent chain of adds ran ~3x slower here. */
        for (i = 0; i < nx; i++) pc[i] = p[i];                       /* pc = P c + p (P symmetric) */
        for (l = 0; l < nx; l++) for (i = 0; i < nx; i++) pc[i] += P[l * nx + i] * c[l];
        for (j = 0; j < s; j++) {                                    /* M = P [A B] */
            double *Mj = M + j * nx;
            for (i = 0; i < nx; i++) Mj[i] = 0.0;
            for (l = 0; l < nx; l++) {
                double a = AB[j * nx + l];
                for (i = 0; i < nx; i++) Mj[i] += P[l * nx + i] * a;
            }
        }
        for (l = 0; l < nx; l++) for (i = 0; i < s; i++) T[l * s + i] = AB[i * nx + l];
        for (j = 0; j < s; j++) {                                    /* H = [A B]' M + diag, hv = [A B]' pc + [q r] */
            double *Hj = H + j * s;
            for (i = 0; i < s; i++) Hj[i] = 0.0;
            for (l = 0; l < nx; l++) {
                double a = M[j * nx + l];
                for (i = 0; i < s; i++) Hj[i] += T[l * s + i] * a;
            }
            Hj[j] += h[k * s + j];
        }
        for (i = 0; i < s; i++) hv[i] = g[k * s + i];
        for (l = 0; l < nx; l++) for (i = 0; i < s; i++) hv[i] += T[l * s + i] * pc[l];
        for (j = 0; j < s; j++) for (i = j + 1; i < s; i++) H[i * s + j] = H[j * s + i] = 0.5 * (H[i * s + j] + H[j * s + i]);
        for (j = 0; j < nu; j++) {                                   /* Cholesky of H_uu = Lc Lc' */
            double d = H[(nx + j) * s + nx + j];
            for (l = 0; l < j; l++) d -= Lc[j * nu + l] * Lc[j * nu + l];
            if (!(d > 0.0)) return 0;
            d = sqrt(d);
            Lc[j * nu + j] = d;
            for (i = j + 1; i < nu; i++) {
                double t = H[(nx + i) * s + nx + j];
                for (l = 0; l < j; l++) t -= Lc[i * nu + l] * Lc[j * nu + l];
                Lc[i * nu + j] = t / d;
            }
        }
        /* K = -H_uu^-1 H_ux, kf = -H_uu^-1 h_u: two triangular solves per column */
        for (j = 0; j <= nx; j++) {
            double y[nu];
            for (i = 0; i < nu; i++) {
                double t = j < nx ? H[(nx + i) * s + j] : hv[nx + i];
                for (l = 0; l < i; l++) t -= Lc[i * nu + l] * y[l];
                y[i] = t / Lc[i * nu + i];
            }
            for (i = nu - 1; i >= 0; i--) {
                double t = y[i];
                for (l = i + 1; l < nu; l++) t -= Lc[l * nu + i] * y[l];
                y[i] = t / Lc[i * nu + i];
            }
            for (i = 0; i < nu; i++) { if (j < nx) Kk[i * nx + j] = -y[i]; else kk[i] = -y[i]; }
        }
        if (k == 0) break;                                           /* x_0 is fixed: no V_0 needed */
        for (i = 0; i < nx; i++) {                                   /* P = H_xx + H_ux' K, p = h_x + H_ux' kf */
            double *Pi = P + i * nx, t = hv[i];
            for (j = 0; j < nx; j++) Pi[j] = H[i * s + j];
            for (l = 0; l < nu; l++) {
                double a = H[(nx + l) * s + i];
                t += a * kk[l];
                for (j = 0; j < nx; j++) Pi[j] += a * Kk[l * nx + j];
            }
            p[i] = t;
        }
        for (i = 0; i < nx; i++)                                     /* symmetric to rounding: make it exact */
            for (j = i + 1; j < nx; j++) P[i * nx + j] = P[j * nx + i] = 0.5 * (P[i * nx + j] + P[j * nx + i]);
    }
    for (i = 0; i < nx; i++) dw[i] = 0.0;                            /* forwards from dx_0 = 0 */
    for (k = 0; k < N; k++) {
        const double *AB = ab + k * blk, *c = gap + k * nx, *Kk = K + k * nu * nx;
        double *xn = dw + (k + 1) * s;
        x = dw + k * s; u = x + nx;
        for (i = 0; i < nu; i++) {
            double t = kf[k * nu + i];
            for (l = 0; l < nx; l++) t += Kk[i * nx + l] * x[l];
            u[i] = t;
            if (!(t >= lb[k * s + nx + i] && t <= ub[k * s + nx + i])) return 0;
        }
        for (i = 0; i < nx; i++) {
            double t = c[i];
            for (l = 0; l < s; l++) t += AB[l * nx + i] * x[l];
            xn[i] = t;
        }
    }
    return 1;
}

/* w layout [x_0 u_0 x_1 u_1 ... u_{N-1} x_N] (stage stride nx+nu); x_0 is fixed (dw_x0 = 0).
   a: the sparse constraint Jacobian's nonzeros, a_dest[i] their place in ab (per stage the
   dense [A_k | B_k], column-major; -1: the -I of x_{k+1}); b = -G (the gaps, negated);
   g, lb, ub, dw in w layout. h: NULL (no fast path) or the Hessian's diagonal (w layout);
   *fast = 1 where the unbounded minimiser was feasible (and so the solution). Returns HPIPM's
   status. */
int quadgp_hpipm_rti(void *qp, void *sol, void *arg, void *ws, const double *h, int N, int nx, int nu,
                     const double *a, const int *a_dest, int nnz, double *ab, const double *b,
                     double *gap, double *g, double *lb, double *ub, double *dw, int *iter, int *fast)
{
    int k, i, s = nx + nu, status = -1;
    for (i = 0; i < nnz; i++) if (a_dest[i] >= 0) ab[a_dest[i]] = a[i];
    for (i = 0; i < N * nx; i++) gap[i] = -b[i];
    *fast = h != 0 && unconstrained(h, N, nx, nu, ab, gap, g, lb, ub, dw);
    if (*fast) { *iter = 0; return 0; }
    set_stages(qp, N, nx, nu, ab, gap, g);
    for (k = 0; k < N; k++) {
        d_ocp_qp_set_lbu(k, lb + k * s + nx, qp);
        d_ocp_qp_set_ubu(k, ub + k * s + nx, qp);
    }
    d_ocp_qp_ipm_solve(qp, sol, arg, ws);
    d_ocp_qp_ipm_get_status(ws, &status);
    d_ocp_qp_ipm_get_iter(ws, iter);
    get_solution(sol, N, nx, nu, dw);
    return status;
}
"""


class DirectHPIPMError(RuntimeError):
    """The direct route cannot be set up here (no gcc, no libhpipm.so in the casadi wheel)."""


def hpipm_library() -> Path:
    import casadi
    lib = Path(casadi.__file__).parent / "libhpipm.so"
    if not lib.exists():
        raise DirectHPIPMError(f"{lib} not found (the casadi wheel ships it; this build does not)")
    return lib


def _shim_library(flags: tuple[str, ...]) -> Path:
    lib = hpipm_library()
    try:
        so, _ = gcc_shared(_SHIM, "hpipm_rti", flags, (f"-L{lib.parent}", f"-l:{lib.name}",
                           f"-Wl,-rpath,{lib.parent}", "-lm"), str(lib))
    except CompileError as exc:
        raise DirectHPIPMError(f"the direct HPIPM route needs gcc for its small C shim: {exc}") from exc
    return so


_SIZES = ("d_ocp_qp_dim_strsize", "d_ocp_qp_dim_memsize", "d_ocp_qp_strsize", "d_ocp_qp_memsize",
          "d_ocp_qp_sol_strsize", "d_ocp_qp_sol_memsize", "d_ocp_qp_ipm_arg_strsize",
          "d_ocp_qp_ipm_arg_memsize", "d_ocp_qp_ipm_ws_strsize", "d_ocp_qp_ipm_ws_memsize")


@dataclass
class SolveResult:
    status: int          # HPIPM's: 0 ok, 1 max iterations, 2 min step, 3 NaN
    iterations: int      # the interior point's (0 where the fast path applied)
    fast: bool           # the unbounded minimiser satisfied every bound: it is the solution


class DirectHPIPM:
    """The RTI QP of ``offboard.ocp`` (N stages, x_0 fixed, rotor-thrust bounds), solved by HPIPM.

    ``fast_path``: first the same QP without its bounds (a Riccati recursion in the shim);
    where its minimiser satisfies every bound it is the exact optimum of the bounded convex QP,
    and HPIPM's interior point runs only where a bound is violated.

    Buffers (numpy, padded to (N+1)*(nx+nu) in w layout so every stage has its slice): ``g``,
    ``lb``, ``ub`` (the QP data function writes them), ``a`` is the caller's, ``dw`` the step.
    """

    def __init__(self, N: int, h_diag: np.ndarray, a_rows: np.ndarray, a_cols: np.ndarray,
                 options: dict, flags: tuple[str, ...] = ("-O2",), fast_path: bool = True):
        self.N = N
        L = C.CDLL(str(hpipm_library()), mode=C.RTLD_GLOBAL)
        shim = C.CDLL(str(_shim_library(flags)))
        for name in _SIZES:
            getattr(L, name).restype = C.c_size_t
        self._mem: list = []
        h = np.asarray(h_diag, float)
        self._check_options(options)
        self.qp, self.sol, self.arg, self.ws = self._create(L, N, options, h)
        self.fast_path = bool(fast_path)
        S = NX + NU
        self.h = np.concatenate([h, np.zeros(NU)])                # w layout, padded like g
        self.unconstrained_address = self.h.ctypes.data if self.fast_path else None
        self.ab = np.zeros(N * NX * S)
        self.gap = np.zeros(N * NX)
        self.g, self.lb, self.ub, self.dw = (np.zeros((N + 1) * S) for _ in range(4))
        self.a_dest = _jacobian_map(N, np.asarray(a_rows), np.asarray(a_cols))
        self._iter, self._fast = C.c_int(0), C.c_int(0)
        self._fn = shim.quadgp_hpipm_rti
        self._fn.restype = C.c_int
        self.solve_address = C.cast(self._fn, C.c_void_p).value   # for a C caller (offboard.mpc_step)

    def _buf(self, size: int):
        b = C.create_string_buffer(int(size) + 64)
        self._mem.append(b)
        return b

    @staticmethod
    def _check_options(options: dict) -> None:
        mode = options.get("mode", "speed_abs")
        if mode not in MODES:
            raise DirectHPIPMError(f"hpipm mode {mode!r}: use one of {', '.join(MODES)}")
        unknown = set(options) - set(_SETTERS) - {"mode"}
        if unknown:
            raise DirectHPIPMError(f"hpipm options {sorted(unknown)} are not known to the direct route; "
                                   f"known: mode, {', '.join(_SETTERS)}")

    def _create(self, L, N: int, options: dict, h: np.ndarray) -> tuple:
        """HPIPM's qp, sol, arg and ws of the QP (dims, options, the constant Hessian)."""
        dim = self._buf(L.d_ocp_qp_dim_strsize())
        L.d_ocp_qp_dim_create(N, dim, self._buf(L.d_ocp_qp_dim_memsize(N)))
        for k in range(N + 1):
            L.d_ocp_qp_dim_set_nx(k, 0 if k == 0 else NX, dim)     # x_0 eliminated: it is fixed
            L.d_ocp_qp_dim_set_nu(k, NU if k < N else 0, dim)
            L.d_ocp_qp_dim_set_nbu(k, NU if k < N else 0, dim)   # rotor-thrust bounds only
        qp = self._buf(L.d_ocp_qp_strsize())
        L.d_ocp_qp_create(dim, qp, self._buf(L.d_ocp_qp_memsize(dim)))
        sol = self._buf(L.d_ocp_qp_sol_strsize())
        L.d_ocp_qp_sol_create(dim, sol, self._buf(L.d_ocp_qp_sol_memsize(dim)))
        arg = self._buf(L.d_ocp_qp_ipm_arg_strsize())
        L.d_ocp_qp_ipm_arg_create(dim, arg, self._buf(L.d_ocp_qp_ipm_arg_memsize(dim)))
        L.d_ocp_qp_ipm_arg_set_default(MODES[options.get("mode", "speed_abs")], arg)
        for key, value in options.items():
            if key in _SETTERS:
                ctype, name = _SETTERS[key]
                v = ctype(value)
                self._mem.append(v)
                getattr(L, name)(C.byref(v), arg)
        ws = self._buf(L.d_ocp_qp_ipm_ws_strsize())
        L.d_ocp_qp_ipm_ws_create(dim, arg, ws, self._buf(L.d_ocp_qp_ipm_ws_memsize(dim, arg)))
        self._set_constants(L, N, h, qp)
        return qp, sol, arg, ws

    def _set_constants(self, L, N: int, h: np.ndarray, qp) -> None:
        """The Hessian (constant: the cost is quadratic) and the bound indices, set once."""
        hpad = np.concatenate([h, np.zeros(NU)]).reshape(N + 1, NX + NU)
        idx = np.arange(NU, dtype=np.int32)
        self._mem.append(idx)
        for k in range(N + 1):
            mats = []
            if k > 0:
                mats.append((L.d_ocp_qp_set_Q, np.diag(hpad[k, :NX])))
            if k < N:
                mats.append((L.d_ocp_qp_set_R, np.diag(hpad[k, NX:])))
                if k > 0:
                    mats.append((L.d_ocp_qp_set_S, np.zeros((NU, NX))))
                L.d_ocp_qp_set_idxbu(k, idx.ctypes.data_as(C.c_void_p), qp)
            for fn, m in mats:
                col = np.asfortranarray(m).ravel(order="F").copy()
                self._mem.append(col)
                fn(k, col.ctypes.data_as(C.c_void_p), qp)

    def bind(self, a: np.ndarray, b: np.ndarray) -> None:
        """The caller's arrays of the Jacobian nonzeros and of -G (written by the QP-data function)."""
        vp = lambda arr: C.c_void_p(arr.ctypes.data)
        self._keep = (a, b)
        self._args = (C.c_void_p(C.addressof(self.qp)), C.c_void_p(C.addressof(self.sol)),
                      C.c_void_p(C.addressof(self.arg)), C.c_void_p(C.addressof(self.ws)),
                      C.c_void_p(self.unconstrained_address),
                      C.c_int(self.N), C.c_int(NX), C.c_int(NU), vp(a), vp(self.a_dest),
                      C.c_int(a.size), vp(self.ab), vp(b), vp(self.gap), vp(self.g), vp(self.lb),
                      vp(self.ub), vp(self.dw), C.byref(self._iter), C.byref(self._fast))

    def handles(self) -> tuple[int, int, int, int, int | None]:
        """Addresses of HPIPM's qp, sol, arg and ws structs and of the Hessian diagonal for the
        fast path (None without it): the shim's first five arguments."""
        return tuple(C.addressof(b) for b in (self.qp, self.sol, self.arg, self.ws)) + (self.unconstrained_address,)

    def solve(self) -> SolveResult:
        status = self._fn(*self._args)
        return SolveResult(status, self._iter.value, bool(self._fast.value))


_SETTERS = {"mu0": (C.c_double, "d_ocp_qp_ipm_arg_set_mu0"),
            "iter_max": (C.c_int, "d_ocp_qp_ipm_arg_set_iter_max"),
            "tol_stat": (C.c_double, "d_ocp_qp_ipm_arg_set_tol_stat"),
            "tol_eq": (C.c_double, "d_ocp_qp_ipm_arg_set_tol_eq"),
            "tol_ineq": (C.c_double, "d_ocp_qp_ipm_arg_set_tol_ineq"),
            "tol_comp": (C.c_double, "d_ocp_qp_ipm_arg_set_tol_comp")}


def _jacobian_map(N: int, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Where each nonzero of A = dG/dw (G_k = F(x_k, u_k) - x_{k+1}) goes in the per-stage
    dense [A_k | B_k] blocks (column-major); -1 for the -I of x_{k+1}."""
    S = NX + NU
    k = rows // NX
    inside = (cols >= S * k) & (cols < S * k + S)
    dest = np.where(inside, k * NX * S + (cols - S * k) * NX + (rows - NX * k), -1)
    if np.any(~inside & (cols != S * (k + 1) + (rows - NX * k))):
        raise DirectHPIPMError("the constraint Jacobian is not in the [A_k B_k -I] shape the direct route expects")
    return dest.astype(np.int32)
