"""The offboard Kalman filter's arithmetic in C: one ctypes call per stage of a measurement.

offboard.estimator's numpy arithmetic (``NumpyFilter``, the reference) spends about 0.6 ms per
100 Hz measurement, nearly all of it in the overhead of some 150 small numpy calls on 3-vectors,
4-vectors and 10x10 matrices (docs/performance.md, "The offboard tick"). The same formulas here
run as plain C loops on one state buffer: the same model, the same order of the steps, but not
the same rounding (numpy's products go through BLAS, its inverse through LAPACK), so the two
agree to about 1e-13, not bit for bit; tests/test_estimator.py replays flights through both and
demands 1e-9. Each path is deterministic by itself: the library is built with -O2
-ffp-contract=off (no fused multiply-adds, whatever the compiler's default) and nothing else.

State buffer (float64, see the offsets below): x [p v b c] (10), P (10x10 row-major), the rate
filter's x [w d_w] (6) and P (6x6; without the rate disturbance d_w stays 0 with no variance, which
is the 3-state filter: every added term is an exact zero), the attitude q (4), the wind (3), the thrust the motors have reached,
the commanded thrust, the commanded rates (3), known, on_ground (the input: one slice, one store). Settings buffer: see ``_config``.
"""
from __future__ import annotations

import ctypes as C

import numpy as np

from models.cbuild import load_c

FLAGS = ("-O2", "-ffp-contract=off")

# offsets in the state buffer (must match the enum in _SOURCE)
X, P, XW, PW, Q, WIND, THR_EFF, THR, RATES, KNOWN, GROUND, NST = 0, 10, 110, 116, 152, 156, 159, 160, 161, 164, 165, 166

_SOURCE = r"""
#include <math.h>
#include <string.h>

enum { X = 0, P = 10, XW = 110, PW = 116, Q = 152, WIND = 156, THR_EFF = 159, THR = 160, RATES = 161,
       KNOWN = 164, GROUND = 165 };
enum { C_MASS = 0, C_G = 1, C_LIN = 2, C_QUAD = 5, C_RESID = 8, C_WIND_ON = 9, C_SP2 = 10, C_SV2 = 11,
       C_SW2 = 12, C_QA = 13, C_QA_UNK = 14, C_QB = 15, C_QC = 16, C_RATE_TAU = 17, C_THRUST_TAU = 18,
       C_RATE_Q = 19, C_ATT_GAIN = 20, C_GATE = 21, C_ATT_GATE = 22, C_WTC = 23, C_MAX_WIND = 24, C_RATE_QD = 25,
       C_THRUST_TAU_DOWN = 26 };

static void rot(const double *q, double *R)   /* body-to-world, models.quaternion.rot_matrix */
{
    double w = q[0], x = q[1], y = q[2], z = q[3];
    R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z);     R[2] = 2 * (x * z + w * y);
    R[3] = 2 * (x * y + w * z);     R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
    R[6] = 2 * (x * z - w * y);     R[7] = 2 * (y * z + w * x);     R[8] = 1 - 2 * (x * x + y * y);
}

static void q_dot(const double *q, const double *w, double *out)   /* 0.5 q * (0, w) */
{
    double pw = q[0], px = q[1], py = q[2], pz = q[3];
    out[0] = 0.5 * (pw * 0.0 - px * w[0] - py * w[1] - pz * w[2]);
    out[1] = 0.5 * (pw * w[0] + px * 0.0 + py * w[2] - pz * w[1]);
    out[2] = 0.5 * (pw * w[1] - px * w[2] + py * 0.0 + pz * w[0]);
    out[3] = 0.5 * (pw * w[2] + px * w[1] - py * w[0] + pz * 0.0);
}

static void normalize4(double *q)
{
    double n = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
    for (int i = 0; i < 4; i++) q[i] /= n;
}

/* q <- normalize(q + h q_dot(q, w)) */
static void propagate(double *q, const double *w, double h)
{
    double d[4];
    q_dot(q, w, d);
    for (int i = 0; i < 4; i++) q[i] = q[i] + h * d[i];
    normalize4(q);
}

/* A (n x n, row-major) inverted in place: Gauss-Jordan with partial pivoting. */
static void invert(int n, double *A)
{
    double M[10 * 20];
    int i, j, k;
    for (i = 0; i < n; i++)
        for (j = 0; j < 2 * n; j++) M[i * 2 * n + j] = j < n ? A[i * n + j] : (j - n == i ? 1.0 : 0.0);
    for (k = 0; k < n; k++) {
        int p = k;
        for (i = k + 1; i < n; i++) if (fabs(M[i * 2 * n + k]) > fabs(M[p * 2 * n + k])) p = i;
        if (p != k) for (j = 0; j < 2 * n; j++) { double t = M[k * 2 * n + j]; M[k * 2 * n + j] = M[p * 2 * n + j]; M[p * 2 * n + j] = t; }
        double piv = M[k * 2 * n + k];
        for (j = 0; j < 2 * n; j++) M[k * 2 * n + j] /= piv;
        for (i = 0; i < n; i++) {
            if (i == k) continue;
            double f = M[i * 2 * n + k];
            if (f != 0.0) for (j = 0; j < 2 * n; j++) M[i * 2 * n + j] -= f * M[k * 2 * n + j];
        }
    }
    for (i = 0; i < n; i++) for (j = 0; j < n; j++) A[i * n + j] = M[i * 2 * n + n + j];
}

/* out = A B (A: n x n, B: n x c, row-major), A mostly zeros. The zero terms are skipped: each
   sum still runs over k in order and adding an exact zero changes no bit, so this is the dense
   product's result (finite data), at the cost of the nonzeros only. */
static void mul_sparse_left(int n, int c, const double *A, const double *B, double *out)
{
    int i, j, k;
    for (i = 0; i < n * c; i++) out[i] = 0.0;
    for (i = 0; i < n; i++) for (k = 0; k < n; k++) {
        double a = A[i * n + k];
        if (a != 0.0) for (j = 0; j < c; j++) out[i * c + j] += a * B[k * c + j];
    }
}

/* out = A M' (A: r x n, M: n x n mostly zeros), zeros of M skipped as above */
static void mul_sparse_right_t(int r, int n, const double *A, const double *M, double *out)
{
    int i, j, k;
    for (i = 0; i < r * n; i++) out[i] = 0.0;
    for (j = 0; j < n; j++) for (k = 0; k < n; k++) {
        double mv = M[j * n + k];
        if (mv != 0.0) for (i = 0; i < r; i++) out[i * n + j] += A[i * n + k] * mv;
    }
}

/* F (10x10), B (10x3), Q (10x10) of StateEstimator's model over dt, body z of q held
   (offboard.estimator: _axis_matrices, _base_matrices, _matrices). */
static void matrices(const double *st, const double *cfg, double dt, const double *q, double *F, double *B, double *Qm)
{
    double qa = st[KNOWN] != 0.0 ? cfg[C_QA] : cfg[C_QA_UNK], qb = cfg[C_QB], qc = cfg[C_QC];
    double d2 = dt * dt, d3 = d2 * dt, d4 = d3 * dt, d5 = d4 * dt;
    double Fa[9] = {1.0, dt, 0.5 * dt * dt, 0.0, 1.0, dt, 0.0, 0.0, 1.0};
    double Ba[3] = {0.5 * dt * dt, dt, 0.0};
    double Qa[9] = {qa * (d3 / 3) + qb * (d5 / 20), qa * (d2 / 2) + qb * (d4 / 8), qb * (d3 / 6),
                    qa * (d2 / 2) + qb * (d4 / 8), qa * dt + qb * (d3 / 3), qb * (d2 / 2),
                    qb * (d3 / 6), qb * (d2 / 2), qb * dt};
    double R[9], zb[3];
    int i, j, k;
    memset(F, 0, 100 * sizeof(double)); memset(B, 0, 30 * sizeof(double)); memset(Qm, 0, 100 * sizeof(double));
    for (i = 0; i < 3; i++) for (j = 0; j < 3; j++) for (k = 0; k < 3; k++) {
        F[(3 * i + k) * 10 + 3 * j + k] = Fa[3 * i + j];
        Qm[(3 * i + k) * 10 + 3 * j + k] = Qa[3 * i + j];
    }
    for (i = 0; i < 3; i++) for (k = 0; k < 3; k++) B[(3 * i + k) * 3 + k] = Ba[i];
    F[99] = 1.0;
    rot(q, R);
    zb[0] = R[2]; zb[1] = R[5]; zb[2] = R[8];
    for (k = 0; k < 3; k++) { F[k * 10 + 9] = 0.5 * dt * dt * zb[k]; F[(3 + k) * 10 + 9] = dt * zb[k]; }
    for (i = 0; i < 3; i++) for (j = 0; j < 3; j++) {
        double D = zb[i] * zb[j];
        Qm[i * 10 + j] += qc * d5 / 20 * D;
        Qm[i * 10 + 3 + j] += qc * d4 / 8 * D;
        Qm[(3 + i) * 10 + j] += qc * d4 / 8 * D;
        Qm[(3 + i) * 10 + 3 + j] += qc * d3 / 3 * D;
    }
    for (k = 0; k < 3; k++) {
        Qm[k * 10 + 9] = Qm[90 + k] = qc * d3 / 6 * zb[k];
        Qm[(3 + k) * 10 + 9] = Qm[93 + k] = qc * d2 / 2 * zb[k];
    }
    Qm[99] = qc * dt;
}

/* the drag law on the air-relative velocity, body frame (models.residual.AnalyticDragResidual) */
static void drag_body(const double *st, const double *cfg, const double *R, double *out)
{
    double vw[3], vb[3];
    int i;
    for (i = 0; i < 3; i++) vw[i] = st[X + 3 + i] - st[WIND + i];
    for (i = 0; i < 3; i++) vb[i] = R[i] * vw[0] + R[3 + i] * vw[1] + R[6 + i] * vw[2];
    for (i = 0; i < 3; i++) out[i] = -cfg[C_LIN + i] * vb[i] - cfg[C_QUAD + i] * vb[i] * fabs(vb[i]);
}

/* StateEstimator._accel_cmd: thrust along body z of q (+ the drag law), minus gravity */
static void accel_cmd(const double *st, const double *cfg, const double *q, double *a)
{
    double R[9], acc[3] = {0.0, 0.0, st[THR_EFF] / cfg[C_MASS]};
    int i;
    if (st[GROUND] != 0.0) { a[0] = a[1] = a[2] = 0.0; return; }
    rot(q, R);
    if (cfg[C_RESID] != 0.0) {
        double d[3];
        drag_body(st, cfg, R, d);
        for (i = 0; i < 3; i++) acc[i] = acc[i] + d[i];
    }
    for (i = 0; i < 3; i++) a[i] = R[3 * i] * acc[0] + R[3 * i + 1] * acc[1] + R[3 * i + 2] * acc[2];
    a[2] -= cfg[C_G];
}

/* x <- F x + B u for the 10-state */
static void transition(const double *F, const double *B, const double *x, const double *u, double *out)
{
    for (int i = 0; i < 10; i++) {
        double s = 0.0, t = 0.0;
        for (int j = 0; j < 10; j++) s += F[i * 10 + j] * x[j];
        for (int j = 0; j < 3; j++) t += B[i * 3 + j] * u[j];
        out[i] = s + t;
    }
}

/* the rate filter [w d_w] per axis: w_dot = (w_cmd - w)/tau + d_w, d_w a random walk
   (NumpyFilter._rate_matrices) */
static void rate_predict(double *st, const double *cfg, double dt)
{
    double tau = cfg[C_RATE_TAU], a = exp(-dt / tau), g = tau * (1 - a), qd = cfg[C_RATE_QD];
    double F[36], T[36], xn[3];
    int i;
    for (i = 0; i < 36; i++) F[i] = 0.0;
    for (i = 0; i < 3; i++) {
        F[i * 6 + i] = a;
        F[i * 6 + 3 + i] = g;
        F[(3 + i) * 6 + 3 + i] = 1.0;
    }
    for (i = 0; i < 3; i++) xn[i] = a * st[XW + i] + g * st[XW + 3 + i] + (1 - a) * st[RATES + i];
    memcpy(st + XW, xn, sizeof xn);
    mul_sparse_left(6, 6, F, st + PW, T);
    mul_sparse_right_t(6, 6, T, F, st + PW);
    for (i = 0; i < 3; i++) {
        st[PW + i * 6 + i] += cfg[C_RATE_Q] * dt + qd * dt * dt * dt / 3;
        st[PW + i * 6 + 3 + i] += qd * dt * dt / 2;
        st[PW + (3 + i) * 6 + i] += qd * dt * dt / 2;
        st[PW + (3 + i) * 6 + 3 + i] += qd * dt;
    }
}

static void est_predict(double *st, const double *cfg, double dt)
{
    double qm[4], F[100], B[30], Qm[100], u[3], xn[10], FP[100];
    int i, j, k;
    memcpy(qm, st + Q, sizeof qm);
    propagate(qm, st + XW, 0.5 * dt);            /* thrust direction at the middle of the step */
    matrices(st, cfg, dt, qm, F, B, Qm);
    accel_cmd(st, cfg, qm, u);
    transition(F, B, st + X, u, xn);
    memcpy(st + X, xn, sizeof xn);
    mul_sparse_left(10, 10, F, st + P, FP);
    mul_sparse_right_t(10, 10, FP, F, st + P);
    for (i = 0; i < 100; i++) st[P + i] = st[P + i] + Qm[i];
    double tau = st[THR] > st[THR_EFF] ? cfg[C_THRUST_TAU] : cfg[C_THRUST_TAU_DOWN];   /* rising, falling */
    if (tau > 0) st[THR_EFF] += (1.0 - exp(-dt / tau)) * (st[THR] - st[THR_EFF]);
    else st[THR_EFF] = st[THR];
    rate_predict(st, cfg, dt);
    propagate(st + Q, st + XW, dt);
}

/* the chi-square gate on [p v] and the attitude gate: 1 passes */
static int est_gate(const double *st, const double *cfg, const double *z, const double *q_meas)
{
    double S[36], y[6], d2 = 0.0, c = 0.0;
    int i, j;
    for (i = 0; i < 6; i++) y[i] = z[i] - st[X + i];
    for (i = 0; i < 6; i++) for (j = 0; j < 6; j++)
        S[i * 6 + j] = st[P + i * 10 + j] + (i == j ? (i < 3 ? cfg[C_SP2] : cfg[C_SV2]) : 0.0);
    invert(6, S);
    for (i = 0; i < 6; i++) {
        double s = 0.0;
        for (j = 0; j < 6; j++) s += S[i * 6 + j] * y[j];
        d2 += y[i] * s;
    }
    for (i = 0; i < 4; i++) c += st[Q + i] * q_meas[i];
    c = fabs(c);
    return d2 <= cfg[C_GATE] && 2.0 * acos(c < 1.0 ? c : 1.0) <= cfg[C_ATT_GATE];
}

/* Joseph-form update of an n-state with H = [I_m 0], R = diag(r): x, P in place */
static void kf_update(int n, int m, double *x, double *Pm, const double *z, const double *r)
{
    double S[36], K[60], y[6], IKH[100], T[100];
    int i, j, k;
    for (i = 0; i < m; i++) y[i] = z[i] - x[i];
    for (i = 0; i < m; i++) for (j = 0; j < m; j++) S[i * m + j] = Pm[i * n + j] + (i == j ? r[i] : 0.0);
    invert(m, S);
    for (i = 0; i < n; i++) for (j = 0; j < m; j++) {    /* K = P H' S^-1 */
        double s = 0.0;
        for (k = 0; k < m; k++) s += Pm[i * n + k] * S[k * m + j];
        K[i * m + j] = s;
    }
    for (i = 0; i < n; i++) {
        double s = 0.0;
        for (j = 0; j < m; j++) s += K[i * m + j] * y[j];
        x[i] = x[i] + s;
    }
    for (i = 0; i < n; i++) for (j = 0; j < n; j++)
        IKH[i * n + j] = (i == j ? 1.0 : 0.0) - (j < m ? K[i * m + j] : 0.0);
    mul_sparse_left(n, n, IKH, Pm, T);
    mul_sparse_right_t(n, n, T, IKH, Pm);
    for (i = 0; i < n; i++) for (j = 0; j < n; j++) {
        double t = 0.0;
        for (k = 0; k < m; k++) t += K[i * m + k] * r[k] * K[j * m + k];
        Pm[i * n + j] = Pm[i * n + j] + t;
    }
}

/* the accepted measurement z = [p v] (6), w (3), q (4): both filters and the attitude blend */
static void est_correct(double *st, const double *cfg, const double *z, const double *w, const double *q_meas)
{
    double r6[6] = {cfg[C_SP2], cfg[C_SP2], cfg[C_SP2], cfg[C_SV2], cfg[C_SV2], cfg[C_SV2]};
    double r3[3] = {cfg[C_SW2], cfg[C_SW2], cfg[C_SW2]};
    double qm[4], *q = st + Q, k = cfg[C_ATT_GAIN], dot = 0.0;
    int i;
    kf_update(10, 6, st + X, st + P, z, r6);
    kf_update(6, 3, st + XW, st + PW, w, r3);
    memcpy(qm, q_meas, sizeof qm);
    normalize4(qm);
    for (i = 0; i < 4; i++) dot += q[i] * qm[i];
    if (dot < 0) for (i = 0; i < 4; i++) qm[i] = -qm[i];
    for (i = 0; i < 4; i++) q[i] = (1 - k) * q[i] + k * qm[i];
    normalize4(q);
    if (!(q[0] >= 0)) for (i = 0; i < 4; i++) q[i] = -q[i];
}

/* StateEstimator._wind_transfer: the share dt/tau of b's horizontal part into the wind */
static void est_wind(double *st, const double *cfg, double dt)
{
    double R[9], vw[3], vb[3], g[3], K[9], dw[3] = {0.0, 0.0, 0.0}, wn[3];
    int i, j;
    if (cfg[C_WIND_ON] == 0.0 || st[GROUND] != 0.0) return;
    rot(st + Q, R);
    for (i = 0; i < 3; i++) vw[i] = st[X + 3 + i] - st[WIND + i];
    for (i = 0; i < 3; i++) vb[i] = R[i] * vw[0] + R[3 + i] * vw[1] + R[6 + i] * vw[2];
    for (i = 0; i < 3; i++) g[i] = cfg[C_LIN + i] + 2.0 * cfg[C_QUAD + i] * fabs(vb[i]);
    for (i = 0; i < 3; i++) for (j = 0; j < 3; j++)
        K[i * 3 + j] = R[i * 3] * g[0] * R[j * 3] + R[i * 3 + 1] * g[1] * R[j * 3 + 1] + R[i * 3 + 2] * g[2] * R[j * 3 + 2];
    double a = K[0], d = K[4], b = 0.5 * (K[1] + K[3]);
    double lo = 0.5 * (a + d) - sqrt(0.25 * (a - d) * (a - d) + b * b);   /* smaller eigenvalue */
    if (lo < 0.02) return;                       /* (almost) no horizontal drag: wind not observable */
    double alpha = dt / cfg[C_WTC] < 1.0 ? dt / cfg[C_WTC] : 1.0;
    double r0 = alpha * st[X + 6], r1 = alpha * st[X + 7];
    if (fabs(K[3]) > fabs(K[0])) {               /* 2x2 solve, partial pivoting */
        double f = K[0] / K[3];
        dw[1] = (r0 - f * r1) / (K[1] - f * K[4]);
        dw[0] = (r1 - K[4] * dw[1]) / K[3];
    } else {
        double f = K[3] / K[0];
        dw[1] = (r1 - f * r0) / (K[4] - f * K[1]);
        dw[0] = (r0 - K[1] * dw[1]) / K[0];
    }
    for (i = 0; i < 3; i++) wn[i] = st[WIND + i] + dw[i];
    double n = hypot(wn[0], wn[1]);
    if (n > cfg[C_MAX_WIND]) { wn[0] *= cfg[C_MAX_WIND] / n; wn[1] *= cfg[C_MAX_WIND] / n; }
    for (i = 0; i < 3; i++) { dw[i] = wn[i] - st[WIND + i]; st[WIND + i] = wn[i]; }
    for (i = 0; i < 3; i++) st[X + 6 + i] -= K[i * 3] * dw[0] + K[i * 3 + 1] * dw[1] + K[i * 3 + 2] * dw[2];
}

/* one measurement zm = [p v w q] (13) dt after the last: predict, gate; if it passes (1), the
   correction and the wind transfer (offboard.estimator.NumpyFilter.step) */
int est_step(double *st, const double *cfg, const double *zm, double dt)
{
    est_predict(st, cfg, dt);
    if (!est_gate(st, cfg, zm, zm + 9)) return 0;
    est_correct(st, cfg, zm, zm + 6, zm + 9);
    est_wind(st, cfg, dt);
    return 1;
}

/* StateEstimator.estimate: x13 predicted dt ahead without changing the state */
void est_estimate(const double *st, const double *cfg, double dt, double *out)
{
    double x[10], q[4];
    memcpy(x, st + X, sizeof x);
    memcpy(q, st + Q, sizeof q);
    if (dt > 0.0) {
        double F[100], B[30], Qm[100], u[3];
        matrices(st, cfg, dt, q, F, B, Qm);
        accel_cmd(st, cfg, q, u);
        transition(F, B, st + X, u, x);
        propagate(q, st + XW, dt);
    }
    memcpy(out, x, 3 * sizeof(double));
    memcpy(out + 3, q, 4 * sizeof(double));
    memcpy(out + 7, x + 3, 3 * sizeof(double));
    memcpy(out + 10, st + XW, 3 * sizeof(double));
}

/* StateEstimator.unmodelled_acceleration: b + c along body z (+ the drag law at v - w) */
void est_unmodelled(const double *st, const double *cfg, double *a)
{
    double R[9];
    int i;
    rot(st + Q, R);
    for (i = 0; i < 3; i++) a[i] = st[X + 6 + i] + st[X + 9] * R[3 * i + 2];
    if (cfg[C_RESID] != 0.0 && st[GROUND] == 0.0) {
        double d[3];
        drag_body(st, cfg, R, d);
        for (i = 0; i < 3; i++) a[i] += R[3 * i] * d[0] + R[3 * i + 1] * d[1] + R[3 * i + 2] * d[2];
    }
}
"""

_LIB: C.CDLL | None = None


def library() -> C.CDLL:
    """The compiled routines (built on first use, then from the cache). models.cbuild.CompileError without gcc."""
    global _LIB
    if _LIB is None:
        lib = load_c("quadgp_estimator", _SOURCE, FLAGS)
        vp, d = C.c_void_p, C.c_double
        for name, args, res in (("est_step", (vp, vp, vp, d), C.c_int), ("est_estimate", (vp, vp, d, vp), None),
                                ("est_unmodelled", (vp, vp, vp), None)):
            fn = getattr(lib, name)
            fn.argtypes, fn.restype = args, res
        _LIB = lib
    return _LIB


def _config(params, s, residual, thrust_lag) -> np.ndarray:
    """The settings buffer (the C enum's order); noise densities squared as the numpy path squares
    them; ``thrust_lag`` (rising, falling) s as offboard.estimator.thrust_lags resolves it."""
    lin = residual.linear if residual is not None else np.zeros(3)
    up, down = thrust_lag
    quad = residual.quadratic if residual is not None else np.zeros(3)
    wind_on = s.wind_time_constant > 0 and residual is not None
    return np.array([params.mass, params.gravity, *lin, *quad, float(residual is not None), float(wind_on),
                     s.sigma_p**2, s.sigma_v**2, s.sigma_w**2, s.accel_noise**2, s.accel_noise_unknown**2,
                     s.disturbance_noise**2, s.thrust_error_noise**2, s.rate_tau, up, s.rate_noise**2,
                     s.attitude_gain, s.gate_chi2, s.attitude_gate, s.wind_time_constant or 1.0, s.max_wind,
                     s.rate_disturbance_noise**2, down],
                    dtype=float)


class CFilter:
    """The filter's state in one buffer and its arithmetic in C (the interface of
    offboard.estimator.NumpyFilter). ``residual``: None or a drag law with ``linear`` and
    ``quadratic`` coefficients (models.residual.AnalyticDragResidual); ValueError for others.
    ``thrust_lag``: (rising, falling) s, offboard.estimator.thrust_lags(params, settings)."""

    def __init__(self, params, settings, residual, thrust_lag):
        if residual is not None and not (hasattr(residual, "linear") and hasattr(residual, "quadratic")):
            raise ValueError(f"the compiled estimator knows the analytic drag law only, not {type(residual).__name__}: "
                             "use [estimator] implementation = \"numpy\"")
        self._lib = library()
        self.st = np.zeros(NST)
        self.cfg = _config(params, settings, residual, thrust_lag)
        self._z = np.zeros(13)            # a measurement: p v w q
        self._out = np.zeros(13)
        self._a = np.zeros(3)
        ptr = lambda a: C.c_void_p(a.ctypes.data)
        self._st_p, self._cfg_p = ptr(self.st), ptr(self.cfg)
        self._z_p, self._out_p, self._a_p = ptr(self._z), ptr(self._out), ptr(self._a)
        self._step, self._estimate, self._unmodelled = self._lib.est_step, self._lib.est_estimate, self._lib.est_unmodelled
        # views: what StateEstimator reads and resets
        self.x = self.st[X:X + 10].reshape(10, 1)
        self.P = self.st[P:P + 100].reshape(10, 10)
        self.q = self.st[Q:Q + 4]
        self.wind = self.st[WIND:WIND + 3]
        self.x_w = self.st[XW:XW + 3]
        self._rs = settings
        self._rate_dist = settings.rate_disturbance_noise > 0

    @property
    def rate_disturbance(self) -> np.ndarray:
        """(3,) rad/s^2 body: the rate loop's unmodelled angular acceleration d_w (zeros without it)."""
        return self.st[XW + 3:XW + 6].copy()

    def reset_rate_disturbance(self, var: float, value=None) -> None:
        """d_w afresh: ``value`` (default zero), variance var, uncorrelated (lift-off, touch-down:
        zero; a restart: the value carried)."""
        Pw = self.st[PW:PW + 36].reshape(6, 6)
        self.st[XW + 3:XW + 6] = 0.0 if value is None or not self._rate_dist else value
        Pw[3:6, :] = 0.0
        Pw[:, 3:6] = 0.0
        if self._rate_dist:
            Pw[3:6, 3:6] = np.eye(3) * var

    def __reduce_ex__(self, protocol):
        # the C calls hold raw addresses of this object's buffers: a copy would update the original
        raise TypeError("a CFilter cannot be copied or pickled (it holds pointers to its own buffers)")

    def reset(self, p, v, w, q, P0: np.ndarray, Pw0: np.ndarray) -> None:
        st = self.st
        st[X:X + 10] = 0.0
        st[X:X + 3], st[X + 3:X + 6] = p, v
        st[P:P + 100] = P0.ravel()
        st[XW:XW + 6] = 0.0
        st[XW:XW + 3] = w
        st[PW:PW + 36] = 0.0
        st[PW:PW + 36].reshape(6, 6)[0:3, 0:3] = Pw0
        self.reset_rate_disturbance(self._rs.rate_disturbance_init**2)
        st[Q:Q + 4] = q

    def set_input(self, thrust: float, rates, known: bool, on_ground: bool) -> None:
        self.st[THR:GROUND + 1] = (thrust, rates[0], rates[1], rates[2], known, on_ground)   # one store

    @property
    def thrust_eff(self) -> float:
        return float(self.st[THR_EFF])

    @thrust_eff.setter
    def thrust_eff(self, value: float) -> None:
        self.st[THR_EFF] = value

    def step(self, dt: float, zm: np.ndarray) -> bool:
        """One measurement zm = [p v w q] dt after the last: True if it passed the gate and was used."""
        self._z[:] = zm
        return self._step(self._st_p, self._cfg_p, self._z_p, dt) != 0

    def estimate(self, dt: float) -> np.ndarray:
        self._estimate(self._st_p, self._cfg_p, dt, self._out_p)
        return self._out.copy()

    def unmodelled(self) -> np.ndarray:
        self._unmodelled(self._st_p, self._cfg_p, self._a_p)
        return self._a.copy()
