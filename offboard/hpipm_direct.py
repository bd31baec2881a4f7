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

The fast path (``fast_path``, ``[mpc] qp_fast_path``): the shim first solves the QP by a small
primal-dual active-set method on the rotor-thrust boxes, each pass one Riccati recursion with the
inputs of the working set fixed at their bounds (started from the previous QP's set, shifted one
node); where it settles, the KKT conditions are checked and hold, so (the QP is convex) it is the
exact optimum and the interior point is skipped; else, after ``max_passes``, the IPM solves the
QP as before (docs/mpc.md, "The QP's fast path").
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

/* The fast path: a primal-dual active-set method on the rotor-thrust boxes, each iterate one
   Riccati recursion (the value function V_k(x) = x'P x / 2 + p'x backwards, then the feedback
   forwards from dx_0 = 0) with the inputs of the working set fixed at their bounds and
   eliminated. fix[k nu + i]: 0 free, -1 at its lower bound, +1 at its upper. Stage k of the
   backward pass depends only on the stages >= k, so an iterate recomputes only from the last
   stage whose set changed down to 0 (bitwise what a full pass gives). */

/* One backward stage k: H = [A B]' P_{k+1} [A B] + diag(h_k), hv = [A B]'(P c + p) + [q r],
   the feedback of the free inputs (fixed rows: K = 0, kf = the bound), then P_k, p_k
   (P = H_xx + H_xu K and p = h_x + H_xu kf hold with fixed inputs too: the free rows of
   H_uu K + H_ux and of H_uu kf + h_u are zero, the fixed rows of K are). Returns 0 if the free
   block of H_uu is not positive definite. */
static int stage(int k, const double *h, int nx, int nu, const double *ab, const double *gap,
                 const double *g, const double *lb, const double *ub, const signed char *fix,
                 const double *Pn, const double *pn, double *Pk, double *pk, double *Kk, double *kk)
{
    int i, j, l, s = nx + nu, blk = nx * s, nf = 0, f[nu];
    double M[nx * s], T[nx * s], H[s * s], hv[s], pc[nx], Lc[nu * nu], v[nu];
    const double *AB = ab + k * blk, *c = gap + k * nx;        /* column-major nx x s */
    /* Loops in axpy order (independent accumulators, the inner index contiguous) rather than
       dot products: a dot product's one dependent chain of adds ran ~3x slower here. */
    for (i = 0; i < nx; i++) pc[i] = pn[i];                      /* pc = P c + p (P symmetric) */
    for (l = 0; l < nx; l++) for (i = 0; i < nx; i++) pc[i] += Pn[l * nx + i] * c[l];
    for (j = 0; j < s; j++) {                                    /* M = P [A B] */
        double *Mj = M + j * nx;
        for (i = 0; i < nx; i++) Mj[i] = 0.0;
        for (l = 0; l < nx; l++) {
            double a = AB[j * nx + l];
            for (i = 0; i < nx; i++) Mj[i] += Pn[l * nx + i] * a;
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
    for (i = 0; i < nu; i++) {
        int fx = fix[k * nu + i];
        v[i] = fx < 0 ? lb[k * s + nx + i] : fx > 0 ? ub[k * s + nx + i] : 0.0;
        if (!fx) f[nf++] = i;
    }
    for (j = 0; j < nf; j++) {                                   /* Cholesky of the free H_uu = Lc Lc' */
        double d = H[(nx + f[j]) * s + nx + f[j]];
        for (l = 0; l < j; l++) d -= Lc[j * nu + l] * Lc[j * nu + l];
        if (!(d > 0.0)) return 0;
        d = sqrt(d);
        Lc[j * nu + j] = d;
        for (i = j + 1; i < nf; i++) {
            double t = H[(nx + f[i]) * s + nx + f[j]];
            for (l = 0; l < j; l++) t -= Lc[i * nu + l] * Lc[j * nu + l];
            Lc[i * nu + j] = t / d;
        }
    }
    for (i = 0; i < nu; i++) {                                   /* the fixed rows */
        if (!fix[k * nu + i]) continue;
        for (j = 0; j < nx; j++) Kk[i * nx + j] = 0.0;
        kk[i] = v[i];
    }
    /* free rows: K = -H_FF^-1 H_Fx, kf = -H_FF^-1 (h_F + H_FX v): two triangular solves per column */
    for (j = 0; j <= nx; j++) {
        double y[nu];
        for (i = 0; i < nf; i++) {
            double t;
            if (j < nx) t = H[(nx + f[i]) * s + j];
            else {
                t = hv[nx + f[i]];
                for (l = 0; l < nu; l++) if (fix[k * nu + l]) t += H[(nx + l) * s + nx + f[i]] * v[l];
            }
            for (l = 0; l < i; l++) t -= Lc[i * nu + l] * y[l];
            y[i] = t / Lc[i * nu + i];
        }
        for (i = nf - 1; i >= 0; i--) {
            double t = y[i];
            for (l = i + 1; l < nf; l++) t -= Lc[l * nu + i] * y[l];
            y[i] = t / Lc[i * nu + i];
        }
        for (i = 0; i < nf; i++) { if (j < nx) Kk[f[i] * nx + j] = -y[i]; else kk[f[i]] = -y[i]; }
    }
    if (k == 0) return 1;                                        /* x_0 is fixed: no V_0 needed */
    for (i = 0; i < nx; i++) {                                   /* P = H_xx + H_ux' K, p = h_x + H_ux' kf */
        double *Pi = Pk + i * nx, t = hv[i];
        for (j = 0; j < nx; j++) Pi[j] = H[i * s + j];
        for (l = 0; l < nu; l++) {
            double a = H[(nx + l) * s + i];
            t += a * kk[l];
            for (j = 0; j < nx; j++) Pi[j] += a * Kk[l * nx + j];
        }
        pk[i] = t;
    }
    for (i = 0; i < nx; i++)                                     /* symmetric to rounding: make it exact */
        for (j = i + 1; j < nx; j++) Pk[i * nx + j] = Pk[j * nx + i] = 0.5 * (Pk[i * nx + j] + Pk[j * nx + i]);
    return 1;
}

/* Forwards from dx_0 = 0: u_k = K_k x_k + kf_k, x_{k+1} = [A B][x u] + c, into dw. */
static void forward(int N, int nx, int nu, const double *ab, const double *gap, const double *K,
                    const double *kf, double *dw)
{
    int k, i, l, s = nx + nu, blk = nx * s;
    for (i = 0; i < nx; i++) dw[i] = 0.0;
    for (k = 0; k < N; k++) {
        const double *AB = ab + k * blk, *c = gap + k * nx, *Kk = K + k * nu * nx;
        double *x = dw + k * s, *u = x + nx, *xn = dw + (k + 1) * s;
        for (i = 0; i < nu; i++) {
            double t = kf[k * nu + i];
            for (l = 0; l < nx; l++) t += Kk[i * nx + l] * x[l];
            u[i] = t;
        }
        for (i = 0; i < nx; i++) {
            double t = c[i];
            for (l = 0; l < s; l++) t += AB[l * nx + i] * x[l];
            xn[i] = t;
        }
    }
}

/* The cost's gradient in each input along the dynamics (the adjoint: lambda_N = h_N x_N + q_N,
   lambda_k = h_x x_k + q_k + A_k' lambda_{k+1}; gu_k = h_u u_k + r_k + B_k' lambda_{k+1}), the
   KKT conditions' own terms: gu = 0 on a free input, gu = the bound's multiplier on a fixed one
   (>= 0 at a lower bound, <= 0 at an upper). sc: the size of gu's terms (for its rounding). */
static void adjoint(const double *h, int N, int nx, int nu, const double *ab, const double *g,
                    const double *dw, double *gu, double *sc)
{
    int k, i, l, s = nx + nu, blk = nx * s;
    double lam[nx], nl[nx];
    for (i = 0; i < nx; i++) lam[i] = h[N * s + i] * dw[N * s + i] + g[N * s + i];
    for (k = N - 1; k >= 0; k--) {
        const double *AB = ab + k * blk, *z = dw + k * s;
        for (i = 0; i < nu; i++) {
            int j = nx + i;
            double t = h[k * s + j] * z[j] + g[k * s + j], a = fabs(t);
            for (l = 0; l < nx; l++) { double b = AB[j * nx + l] * lam[l]; t += b; a += fabs(b); }
            gu[k * nu + i] = t;
            sc[k * nu + i] = a;
        }
        if (k == 0) break;
        for (i = 0; i < nx; i++) {
            double t = h[k * s + i] * z[i] + g[k * s + i];
            for (l = 0; l < nx; l++) t += AB[i * nx + l] * lam[l];
            nl[i] = t;
        }
        for (i = 0; i < nx; i++) lam[i] = nl[i];
    }
}

#define KKT_TOL 1e-9      /* relative rounding allowed in gu (stationarity, a multiplier's sign) */

/* The active-set iteration from the working set in fix (the previous QP's, shifted by the
   caller). Each pass: solve with fix, then the changes: a free input outside its box is fixed at
   the bound it crossed, a fixed one whose multiplier has the wrong sign is freed. No change: the
   KKT conditions hold (checked: every free input inside its box by exact comparison, |gu| within
   rounding on a free input, each multiplier's sign), and as the QP is convex this is its optimum.
   Returns the passes used (dw written), or 0 if it did not settle within max_pass passes (or a NaN,
   or a free H_uu not positive definite): the caller then runs the interior point. */
static int active_set(const double *h, int N, int nx, int nu, const double *ab, const double *gap,
                      const double *g, const double *lb, const double *ub, signed char *fix,
                      int max_pass, double *dw)
{
    int k, i, pass, s = nx + nu, top = N - 1;
    double P[(N + 1) * nx * nx], p[(N + 1) * nx], K[N * nu * nx], kf[N * nu], gu[N * nu], sc[N * nu];
    double *PN = P + N * nx * nx, *pN = p + N * nx;
    for (i = 0; i < nx * nx; i++) PN[i] = 0.0;
    for (i = 0; i < nx; i++) { PN[i * nx + i] = h[N * s + i]; pN[i] = g[N * s + i]; }
    for (pass = 1; pass <= max_pass; pass++) {
        int changed = -1, bad = 0;
        for (k = top; k >= 0; k--)
            if (!stage(k, h, nx, nu, ab, gap, g, lb, ub, fix, P + (k + 1) * nx * nx, p + (k + 1) * nx,
                       P + k * nx * nx, p + k * nx, K + k * nu * nx, kf + k * nu)) return 0;
        forward(N, nx, nu, ab, gap, K, kf, dw);
        adjoint(h, N, nx, nu, ab, g, dw, gu, sc);
        for (k = 0; k < N; k++)
            for (i = 0; i < nu; i++) {
                int j = k * nu + i, fx = fix[j];
                double u = dw[k * s + nx + i], lo = lb[k * s + nx + i], hi = ub[k * s + nx + i];
                double tol = KKT_TOL * (1.0 + sc[j]);
                if (!(gu[j] == gu[j]) || !(u == u)) return 0;             /* NaN */
                if (fx == 0 && u < lo) fix[j] = -1;
                else if (fx == 0 && u > hi) fix[j] = 1;
                else if (fx < 0 && gu[j] < -tol) fix[j] = 0;
                else if (fx > 0 && gu[j] > tol) fix[j] = 0;
                else { if (fx == 0 && fabs(gu[j]) > tol) bad = 1; continue; }
                changed = k;
            }
        if (changed < 0) return bad ? 0 : pass;
        top = changed;
    }
    return 0;
}

/* The working set of the previous QP for this one: node k takes node k+1's (the horizon moved
   one node), the last node keeps its own. */
static void shift_set(signed char *fix, int N, int nu)
{
    int i;
    for (i = 0; i < (N - 1) * nu; i++) fix[i] = fix[i + nu];
}

/* w layout [x_0 u_0 x_1 u_1 ... u_{N-1} x_N] (stage stride nx+nu); x_0 is fixed (dw_x0 = 0).
   a: the sparse constraint Jacobian's nonzeros, a_dest[i] their place in ab (per stage the
   dense [A_k | B_k], column-major; -1: the -I of x_{k+1}); b = -G (the gaps, negated);
   g, lb, ub, dw in w layout. h: NULL (no fast path) or the fast path's block: the Hessian's
   diagonal (w layout, (N+1)(nx+nu) doubles), then max_pass (a double), then the working set
   (N nu signed chars, the previous QP's; written here: the block is the caller's writable
   memory, const only in the type the step's C caller declares). *fast = the active-set passes
   where it solved the QP (1: no bound moved from the previous set), 0 where the IPM ran.
   Returns HPIPM's status. */
int quadgp_hpipm_rti(void *qp, void *sol, void *arg, void *ws, const double *h, int N, int nx, int nu,
                     const double *a, const int *a_dest, int nnz, double *ab, const double *b,
                     double *gap, double *g, double *lb, double *ub, double *dw, int *iter, int *fast)
{
    int k, i, s = nx + nu, status = -1;
    for (i = 0; i < nnz; i++) if (a_dest[i] >= 0) ab[a_dest[i]] = a[i];
    for (i = 0; i < N * nx; i++) gap[i] = -b[i];
    *fast = 0;
    if (h != 0) {
        signed char *fix = (signed char *)(h + (N + 1) * s + 1);
        shift_set(fix, N, nu);
        *fast = active_set(h, N, nx, nu, ab, gap, g, lb, ub, fix, (int)h[(N + 1) * s], dw);
        if (*fast) { *iter = 0; return 0; }
    }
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


MAX_PASSES = 6    # active-set passes before the IPM (docs/mpc.md, "The QP's fast path")

_SIZES = ("d_ocp_qp_dim_strsize", "d_ocp_qp_dim_memsize", "d_ocp_qp_strsize", "d_ocp_qp_memsize",
          "d_ocp_qp_sol_strsize", "d_ocp_qp_sol_memsize", "d_ocp_qp_ipm_arg_strsize",
          "d_ocp_qp_ipm_arg_memsize", "d_ocp_qp_ipm_ws_strsize", "d_ocp_qp_ipm_ws_memsize")


@dataclass
class SolveResult:
    status: int          # HPIPM's: 0 ok, 1 max iterations, 2 min step, 3 NaN
    iterations: int      # the interior point's (0 where the fast path solved it)
    fast: bool           # the active-set method's KKT point: it is the solution (no IPM)
    passes: int = 0      # its Riccati passes (1: the previous QP's working set was this one's)


class DirectHPIPM:
    """The RTI QP of ``offboard.ocp`` (N stages, x_0 fixed, rotor-thrust bounds), solved by HPIPM.

    ``fast_path``: first the active-set method (Riccati passes in the shim, at most
    ``max_passes``); where it settles on a working set whose KKT conditions hold, that is the
    exact optimum of the bounded convex QP, and HPIPM's interior point runs only where it does not.
    The working set is kept between solves (``working_set``); the solution does not depend on it
    beyond the passes it takes (the same final set gives the same bits).

    Buffers (numpy, padded to (N+1)*(nx+nu) in w layout so every stage has its slice): ``g``,
    ``lb``, ``ub`` (the QP data function writes them), ``a`` is the caller's, ``dw`` the step.
    """

    def __init__(self, N: int, h_diag: np.ndarray, a_rows: np.ndarray | None, a_cols: np.ndarray | None,
                 options: dict, flags: tuple[str, ...] = ("-O2",), fast_path: bool = True,
                 max_passes: int = MAX_PASSES):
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
        # the shim's fast-path block: the Hessian diagonal (w layout, padded like g), the passes
        # allowed, then the working set (N*NU signed chars, zero: every input free)
        self.h = np.concatenate([h, np.zeros(NU), [float(max_passes)], np.zeros(-(-N * NU // 8))])
        self.fast_path_address = self.h.ctypes.data if self.fast_path else None
        self.ab = np.zeros(N * NX * S)
        self.gap = np.zeros(N * NX)
        self.g, self.lb, self.ub, self.dw = (np.zeros((N + 1) * S) for _ in range(4))
        self.a_dest = np.zeros(0, np.int32)    # nothing to scatter until map_jacobian
        if a_rows is not None:
            self.map_jacobian(a_rows, a_cols)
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

    def map_jacobian(self, a_rows: np.ndarray, a_cols: np.ndarray) -> None:
        """Where the caller's Jacobian nonzeros (the triplets of A = dG/dw) go in HPIPM's blocks:
        needed by a caller that writes A sparse (the Python step), not by one that writes the
        blocks themselves (the compiled step); before ``bind``."""
        self.a_dest = _jacobian_map(self.N, np.asarray(a_rows), np.asarray(a_cols))

    def bind(self, a: np.ndarray, b: np.ndarray) -> None:
        """The caller's arrays of the Jacobian nonzeros and of -G (written by the QP-data function)."""
        vp = lambda arr: C.c_void_p(arr.ctypes.data)
        self._keep = (a, b)
        self._args = (C.c_void_p(C.addressof(self.qp)), C.c_void_p(C.addressof(self.sol)),
                      C.c_void_p(C.addressof(self.arg)), C.c_void_p(C.addressof(self.ws)),
                      C.c_void_p(self.fast_path_address),
                      C.c_int(self.N), C.c_int(NX), C.c_int(NU), vp(a), vp(self.a_dest),
                      C.c_int(a.size), vp(self.ab), vp(b), vp(self.gap), vp(self.g), vp(self.lb),
                      vp(self.ub), vp(self.dw), C.byref(self._iter), C.byref(self._fast))

    def handles(self) -> tuple[int, int, int, int, int | None]:
        """Addresses of HPIPM's qp, sol, arg and ws structs and of the Hessian diagonal for the
        fast path (None without it): the shim's first five arguments."""
        return tuple(C.addressof(b) for b in (self.qp, self.sol, self.arg, self.ws)) + (self.fast_path_address,)

    def solve(self) -> SolveResult:
        status = self._fn(*self._args)
        return SolveResult(status, self._iter.value, bool(self._fast.value), self._fast.value)

    @property
    def working_set(self) -> np.ndarray:
        """The fast path's working set after the last solve, (N, NU): 0 free, -1 at the lower
        bound, +1 at the upper (the next solve starts from it, shifted one node)."""
        S = NX + NU
        raw = self.h[(self.N + 1) * S + 1:].view(np.int8)[:self.N * NU]
        return raw.reshape(self.N, NU).copy()

    def clear_working_set(self) -> None:
        """Every input free for the next solve (a new flight's first QP)."""
        self.h[(self.N + 1) * (NX + NU) + 1:] = 0.0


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
