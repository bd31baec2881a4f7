"""The MPC's per-step work around the QP in one C call (``step = "compiled"``, the default).

``offboard.mpc.MPC.step`` in Python (``step = "python"``, kept selectable so the before stays
measurable) spends about two thirds of a nominal step outside HPIPM: some forty small numpy calls
(reference sampling, the shifted warm start, copies into the parameter vector, the node-0
residual, the offset, unpacking) at 1-5 us each, and two calls through CasADi's buffer and
ctypes (docs/performance.md, "The MPC step"). Here the same operations, in the same order on the
same buffers, are one C function compiled with gcc once and cached (``models.cbuild.gcc_shared``).
It calls the compiled CasADi functions (QP data, node-0 residual) and the HPIPM shim of
``offboard.hpipm_direct`` through their C entry points, so a step is one ctypes call.

What stays in Python: the rare branches that call the residual model's numpy code (gp-ref's
table rebuild for a new wind, and the corrections from the predicted trajectory off the
reference): the C function returns and says so, Python does them and calls ``finish``. The result
equals the Python path's to rounding (1e-12 on the rotor thrusts over a replayed flight,
tests/test_mpc.py): the two shifts differ in the order of two products only.

The struct the C function reads is declared once, in ``FIELDS``: its C text and its ctypes
Structure are both generated from that list, so they cannot disagree.
"""
from __future__ import annotations

import ctypes as C
from pathlib import Path

from models.cbuild import CompileError, gcc_shared

# return codes of quadgp_mpc_step / quadgp_mpc_finish
OK, QP_FAILED, QP_NON_FINITE, COMMAND_NON_FINITE, QP_DATA_FAILED = 0, 1, 2, 3, 4
NEED_TABLE, NEED_PREDICTION = 10, 11
CONTROLLER_CODES = {"nominal": 0, "gp-full": 1, "gp-ref": 2}

# (name, C type): ints, doubles, then pointers (ctypes passes every pointer as c_void_p)
FIELDS = (
    [(n, "int") for n in ("N", "nx", "nu", "nd", "controller", "stride", "i_max", "has_last",
                          "offset_free", "nnz", "status", "iterations", "qp_fast", "nlin")]
    + [(n, "double") for n in ("t0", "inv_dt", "f_max", "dt", "horizon", "t_last", "tol2", "dev2",
                               "lead_frac", "thrust_frac_up", "thrust_frac_down", "thrust_max")]
    + [(n, "double *") for n in ("table", "node_offsets", "rows", "Z", "Zs", "dw", "p_xr", "p_ur",
                                 "p_dr", "p_wind", "p_e", "x_in", "accel_in", "table_wind",
                                 "d_sym", "out", "ab", "gap", "g", "lb", "ub", "a", "b", "p_lin")]
    + [("a_dest", "int *")]
    + [(n, "void *") for n in ("qp_data", "qp_arg", "qp_res", "qp_iw", "qp_w", "node0", "n0_arg",
                               "n0_res", "n0_iw", "n0_w", "rti", "hqp", "hsol", "harg", "hws", "hfast")]
)
_CTYPES = {"int": C.c_int, "double": C.c_double}


class StepData(C.Structure):
    _fields_ = [(n, _CTYPES.get(t, C.c_void_p)) for n, t in FIELDS]


_STRUCT = "typedef struct {\n" + "".join(f"    {t} {n};\n" for n, t in FIELDS) + "} step_data;\n"

_SOURCE = r"""
#include <math.h>
#include <string.h>
typedef int (*casadi_fn)(const double **arg, double **res, void *iw, double *w, int mem);
typedef int (*rti_fn)(void *qp, void *sol, void *arg, void *ws, const double *h, int N, int nx, int nu,
                      const double *a, const int *a_dest, int nnz, double *ab, const double *b,
                      double *gap, double *g, double *lb, double *ub, double *dw, int *iter, int *fast);
""" + _STRUCT + r"""
/* Every formula below is the numpy one of offboard/mpc.py, operation for operation. */
static void unit_q(double *q)
{
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    q[0] /= n; q[1] /= n; q[2] /= n; q[3] /= n;
}

/* MPC._sample: reference rows (x, u, d) at the node times, linear on the uniform grid */
static void sample(step_data *s, double t)
{
    int N = s->N, nc = s->nx + s->nu + s->nd + s->nlin, k, j, span = s->stride * N;
    const double *T = s->table;
    double *R = s->rows, f0 = (t - s->t0) * s->inv_dt;
    long i0 = (long)f0;
    if (s->stride && f0 >= 0.0 && (double)(i0 + span + 1) <= s->f_max) {
        double a = f0 - (double)i0;
        for (k = 0; k <= N; k++) {
            const double *lo = T + (i0 + (long)k * s->stride) * nc, *hi = lo + nc;
            for (j = 0; j < nc; j++) R[k * nc + j] = (hi[j] - lo[j]) * a + lo[j];
        }
    } else {                                  /* the ends of the reference: clipped, held */
        for (k = 0; k <= N; k++) {
            double f = f0 + s->node_offsets[k], a;
            long i;
            f = f < 0.0 ? 0.0 : (f > s->f_max ? s->f_max : f);
            i = (long)f;
            if (i > s->i_max) i = s->i_max;
            a = f - (double)i;
            for (j = 0; j < nc; j++) R[k * nc + j] = T[i * nc + j] * (1.0 - a) + T[(i + 1) * nc + j] * a;
        }
    }
    for (k = 0; k <= N; k++) unit_q(R + k * nc + 3);
}

/* MPC._warm_start: the previous solution shifted by the elapsed time, or the reference */
static void warm_start(step_data *s, double t)
{
    int N = s->N, nz = s->nx + s->nu, nc = nz + s->nd + s->nlin, k, j;
    double *Z = s->Z, *Zs = s->Zs, el = t - s->t_last;
    if (!s->has_last || !(0.0 <= el && el < s->horizon)) {
        for (k = 0; k <= N; k++) memcpy(Z + k * nz, s->rows + k * nc, nz * sizeof(double));
    } else {
        double key = nearbyint(el / s->dt * 1e9) / 1e9;       /* round(elapsed / dt, 9) */
        for (j = s->nx; j < nz; j++) Z[N * nz + j] = Z[(N - 1) * nz + j];
        for (k = 0; k <= N; k++) {                             /* _shift_matrix(N, key) @ Z */
            double f = (double)k + key, a;
            int i;
            if (f > (double)N) f = (double)N;
            i = (int)f;
            if (i > N - 1) i = N - 1;
            a = f - (double)i;
            for (j = 0; j < nz; j++) Zs[k * nz + j] = (1.0 - a) * Z[i * nz + j] + a * Z[(i + 1) * nz + j];
            unit_q(Zs + k * nz + 3);
        }
        memcpy(Z, Zs, (N + 1) * nz * sizeof(double));
    }
    s->t_last = t;
    s->has_last = 1;
}

/* The step up to the corrections. flags: 1 a wind was given, 2 an acceleration (offset-free on).
   Returns NEED_TABLE before touching anything (gp-ref, the wind moved: rebuild, call again),
   NEED_PREDICTION with d_0 written (gp-ref off the reference: d_1.. from the prediction, then
   quadgp_mpc_finish), else quadgp_mpc_finish's code. */
int quadgp_mpc_step(step_data *s, double t, int flags)
{
    int N = s->N, nz = s->nx + s->nu, nc = nz + s->nd + s->nlin, k, j;
    double *x0 = s->Z, *R = s->rows, *q0 = x0 + 3, *qr = R + 3;
    if (s->controller == 2 && (flags & 1)) {
        double d0 = s->p_wind[0] - s->table_wind[0], d1 = s->p_wind[1] - s->table_wind[1],
               d2 = s->p_wind[2] - s->table_wind[2];
        if (d0 * d0 + d1 * d1 + d2 * d2 > s->tol2) return 10;
    }
    sample(s, t);
    warm_start(s, t);
    memcpy(x0, s->x_in, s->nx * sizeof(double));
    if (q0[0] * qr[0] + q0[1] * qr[1] + q0[2] * qr[2] + q0[3] * qr[3] < 0)
        for (j = 0; j < 4; j++) q0[j] *= -1.0;
    for (k = 0; k <= N; k++) memcpy(s->p_xr + k * s->nx, R + k * nc, s->nx * sizeof(double));
    for (k = 0; k < N; k++) memcpy(s->p_ur + k * s->nu, R + k * nc + s->nx, s->nu * sizeof(double));
    if (s->controller != 0) {
        const double **arg = (const double **)s->n0_arg;
        arg[0] = x0;                          /* [x_0, u_0]: the iterate, contiguous */
        arg[1] = s->p_wind;
        ((double **)s->n0_res)[0] = s->p_dr;
        if (((casadi_fn)s->node0)(arg, (double **)s->n0_res, s->n0_iw, s->n0_w, 0)) return 4;
    }
    if (s->controller == 2) {
        double e0 = x0[0] - R[0], e1 = x0[1] - R[1], e2 = x0[2] - R[2];
        if (e0 * e0 + e1 * e1 + e2 * e2 > s->dev2) return 11;
        for (k = 1; k < N; k++) memcpy(s->p_dr + k * s->nd, R + k * nc + nz, s->nd * sizeof(double));
        for (k = 1; k < N && s->nlin; k++)    /* _from_table: the table's columns after g */
            memcpy(s->p_lin + k * s->nlin, R + k * nc + nz + s->nd, s->nlin * sizeof(double));
    }
    return quadgp_mpc_finish(s, flags);
}

/* _offset: e = accel - R(q_0) d_0 (zero when off, not given or not finite) */
static void offset(step_data *s, int flags)
{
    double *e = s->p_e, v[3];
    int j;
    if (!s->offset_free || !(flags & 2)) { e[0] = e[1] = e[2] = 0.0; return; }
    for (j = 0; j < 3; j++) v[j] = s->accel_in[j];
    if (s->controller != 0) {                 /* _rotate_batch(q_0, d_0) */
        const double *q = s->Z + 3, *r = q + 1, *d = s->p_dr;
        double w2 = 2.0 * q[0], c[3], cc[3];
        c[0] = r[1] * d[2] - r[2] * d[1]; c[1] = r[2] * d[0] - r[0] * d[2]; c[2] = r[0] * d[1] - r[1] * d[0];
        cc[0] = r[1] * c[2] - r[2] * c[1]; cc[1] = r[2] * c[0] - r[0] * c[2]; cc[2] = r[0] * c[1] - r[1] * c[0];
        for (j = 0; j < 3; j++) v[j] = v[j] - ((d[j] + w2 * c[j]) + 2.0 * cc[j]);
    }
    if (isfinite(v[0]) && isfinite(v[1]) && isfinite(v[2])) for (j = 0; j < 3; j++) e[j] = v[j];
    else e[0] = e[1] = e[2] = 0.0;
}

/* The rest: offset, QP data, HPIPM, the full step, the command:
   out = [thrust, rates (3), rotor thrusts (nu), offset e (3), d (N x nd)], one array to copy. */
int quadgp_mpc_finish(step_data *s, int flags)
{
    int N = s->N, nz = s->nx + s->nu, nw = nz * N + s->nx, nd = s->nd, i, code = 0;
    double *Z = s->Z, *w0, *w1, thrust, t1, r0, r1, r2;
    offset(s, flags);
    s->qp_fast = 0;
    if (((casadi_fn)s->qp_data)((const double **)s->qp_arg, (double **)s->qp_res, s->qp_iw, s->qp_w, 0)) {
        code = 4;
    } else {
        s->status = ((rti_fn)s->rti)(s->hqp, s->hsol, s->harg, s->hws, s->hfast, N, s->nx, s->nu, s->a,
                                     s->a_dest, s->nnz, s->ab, s->b, s->gap, s->g, s->lb, s->ub, s->dw,
                                     &s->iterations, &s->qp_fast);
        if (s->status != 0) code = 1;
        else for (i = 0; i < nw; i++) if (!isfinite(s->dw[i])) { code = 2; break; }
    }
    if (code == 0) for (i = 0; i < nw; i++) Z[i] += s->dw[i];
    else s->has_last = 0;                     /* the next step restarts from the reference */
    w0 = Z + 10; w1 = Z + nz + 10;
    r0 = w0[0] + s->lead_frac * (w1[0] - w0[0]);
    r1 = w0[1] + s->lead_frac * (w1[1] - w0[1]);
    r2 = w0[2] + s->lead_frac * (w1[2] - w0[2]);
    thrust = ((Z[s->nx] + Z[s->nx + 1]) + Z[s->nx + 2]) + Z[s->nx + 3];
    t1 = ((Z[nz + s->nx] + Z[nz + s->nx + 1]) + Z[nz + s->nx + 2]) + Z[nz + s->nx + 3];
    thrust = thrust + (t1 > thrust ? s->thrust_frac_up : s->thrust_frac_down) * (t1 - thrust);  /* _led_thrust */
    if (thrust < 0.0) thrust = 0.0; else if (thrust > s->thrust_max) thrust = s->thrust_max;
    s->out[0] = thrust; s->out[1] = r0; s->out[2] = r1; s->out[3] = r2;
    if (code == 0 && !isfinite(thrust + ((r0 + r1) + r2))) code = 3;
    memcpy(s->out + 4, Z + s->nx, s->nu * sizeof(double));
    memcpy(s->out + 4 + s->nu, s->p_e, 3 * sizeof(double));
    memcpy(s->out + 7 + s->nu, s->p_dr, N * nd * sizeof(double));
    if (s->d_sym) memcpy(s->out + 7 + s->nu + nd, s->d_sym, (N - 1) * nd * sizeof(double));
    return code;
}
"""


def step_library(flags: tuple[str, ...] = ("-O2",)) -> C.CDLL:
    """The compiled step (built once per source and flags, cached). Raises CompileError."""
    so, _ = gcc_shared(_SOURCE, "mpc_step", tuple(flags), ("-lm",))
    lib = C.CDLL(str(so))
    for name in ("quadgp_mpc_step", "quadgp_mpc_finish"):
        fn = getattr(lib, name)
        fn.restype = C.c_int
    lib.quadgp_mpc_step.argtypes = (C.POINTER(StepData), C.c_double, C.c_int)
    lib.quadgp_mpc_finish.argtypes = (C.POINTER(StepData), C.c_int)
    return lib


class CasadiEntry:
    """A compiled CasADi function's C entry point and the work arrays it needs (sizes from the
    Function), for a C caller: ``address``, ``arg``, ``res`` (pointer arrays), ``iw``, ``w``."""

    def __init__(self, function, path: Path, inputs=(), outputs=()):
        self.lib = C.CDLL(str(path))                  # the library casadi.external loaded too
        self.address = C.cast(getattr(self.lib, function.name()), C.c_void_p).value
        self.arg = (C.c_void_p * max(1, function.sz_arg()))(*[a.ctypes.data for a in inputs])
        self.res = (C.c_void_p * max(1, function.sz_res()))(*[r.ctypes.data for r in outputs])
        self.iw = (C.c_longlong * max(1, function.sz_iw()))()      # casadi_int
        self.w = (C.c_double * max(1, function.sz_w()))()


__all__ = ["StepData", "step_library", "CasadiEntry", "CompileError", "CONTROLLER_CODES", "OK", "QP_FAILED",
           "QP_NON_FINITE", "COMMAND_NON_FINITE", "QP_DATA_FAILED", "NEED_TABLE", "NEED_PREDICTION"]
