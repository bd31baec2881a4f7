"""The MPC's optimal control problem (paper eq. 4 / 10) as an SQP-RTI QP, and its compiled form.

Multiple shooting over N nodes, w = [x_0, u_0, x_1, u_1, ..., u_{N-1}, x_N]. The dynamics are
the RK4 step of ``models.dynamics.NominalModel`` with the correction d_k held over the interval:
x_{k+1} = f_RK4(x_k, u_k, dt) with R(q) d_k added to v_dot. d_k is a parameter per node (nominal
and gp-ref fill it; nominal with zeros) or, for gp-full, the residual model's symbolic expression
at the predicted node state and the node's own thrust decision variable sum(u_k) for k >= 1
(node 0 stays a parameter: the measured-state trigger of Torrente et al.). gp-ref with a residual
d = s(T) g(v) (the rotor-speed scaled GP, ``thrust_factor``): the parameter at k >= 1 is g_k, the
GP part from its precomputed table, and d_k = s(sum(u_k)) g_k, the node's own thrust again; s is
a square root of the node's collective thrust, no GP evaluation. gp-ref's first-order table
(``gp_ref_table = "linear"``): the table also holds the diagonal Jacobian J_k = dg/dv_body and the
body velocity vb_ref,k it was taken at (a per-node parameter block after e), and node k's
correction is s(sum(u_k)) (g_k + J_k (R(q_k)^T (v_k - w) - vb_ref,k)): the GP linearised around
the reference, still no GP evaluation inside the OCP.

Two more parameters, the same for every node: the estimated wind w (world, m/s), so gp-full's
residual is evaluated at the air-relative body velocity R(q)^T (v - w), and the offset-free
correction e (world, m/s^2), a constant acceleration over the horizon, added to v_dot at every
node as R(q_k)^T e in the body-frame correction (zero when offset-free is off).

The cost is exactly quadratic, so the Gauss-Newton Hessian is the constant weight matrix and one
RTI step is the QP in dw:  min 1/2 dw'H dw + g'dw  s.t.  A dw = -G(w),  lbx <= dw <= ubx,
with g = H (w - w_ref), A = dG/dw, x_0 fixed (dw_x0 = 0, the iterate's x_0 is the measurement)
and the rotor-thrust bounds shifted by the iterate. ``qp_data(w, p)`` returns exactly the
arrays the HPIPM conic takes, so one call builds the QP and one call solves it.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
import numpy as np

from models import quaternion as quat
from models.cbuild import CompileError, gcc_shared
from models.dynamics import NU, NX, NominalModel

log = logging.getLogger(__name__)
ND = 3


# gp-ref's tables (``[mpc] gp_ref_table``): the parameters per node after g_k (docs/mpc.md)
TABLE_COLUMNS = {"value": 0, "linear": 6, "linear-gaps": 6}


@dataclass
class OCPLayout:
    """Index arithmetic of w and p (``nlin``: gp-ref's table columns per node after g_k, a block
    of N x nlin after the offset e; 0 for the value table and the other controllers)."""
    N: int
    nlin: int = 0
    ntheta: int = 0      # gp-full: the residual model's numbers (residual_numbers) at the end of p

    @property
    def lin(self) -> bool:
        return self.nlin > 0

    @property
    def nw(self) -> int:
        return (NX + NU) * self.N + NX

    @property
    def nc(self) -> int:
        return NX * self.N

    @property
    def np_(self) -> int:
        # x_ref nodes 0..N, u_ref nodes 0..N-1, d nodes 0..N-1, wind (3), offset e (3)
        return NX * (self.N + 1) + NU * self.N + ND * self.N + 6 + self.nlin * self.N + self.ntheta

    @property
    def o_wind(self) -> int:
        """Offset of the wind (3) in p; the offset-free correction e follows it."""
        return NX * (self.N + 1) + (NU + ND) * self.N

    @property
    def o_lin(self) -> int:
        """Offset of the table's extra rows (N x nlin), after the offset e."""
        return self.o_wind + 6

    @property
    def o_theta(self) -> int:
        """Offset of gp-full's residual numbers (ntheta), the last part of p."""
        return self.np_ - self.ntheta

    def x_idx(self) -> np.ndarray:
        """(N+1, 13) indices of the states in w."""
        return np.array([[k * (NX + NU) + i for i in range(NX)] for k in range(self.N + 1)])

    def u_idx(self) -> np.ndarray:
        return np.array([[k * (NX + NU) + NX + i for i in range(NU)] for k in range(self.N)])


def residual_at(residual, x, wind=None, u=None, numbers=None):
    """The residual model's correction at a state: d(R(q)^T (v - wind), T), body frame (the
    air-relative body velocity; ``wind`` None: still air) with T = sum(u) the node's collective
    thrust (``u`` its rotor thrusts: the decision variable; None: no thrust given, hover).
    ``numbers``: the model's numbers as a symbolic vector (residual_numbers; None: constants)."""
    v = x[7:10] if wind is None else x[7:10] - wind
    vb, T = quat.rotate_inv(x[3:7], v), None if u is None else ca.sum1(u)
    return residual.casadi(vb, T) if numbers is None else residual.casadi(vb, T, numbers)


def residual_numbers(residual) -> np.ndarray:
    """gp-full's residual model's numbers (its ``casadi_numbers``; none for a model without it),
    inputs of the QP data in p rather than constants in their C: the compiled functions are then
    the same for every model of one shape (a new GP once cost gp-full's gcc 13-85 s)."""
    get = getattr(residual, "casadi_numbers", None)
    return np.zeros(0) if residual is None or get is None else np.asarray(get(), float).ravel()


def thrust_factor(residual):
    """The symbolic rotor-speed factor s(T) of a residual d = s(T) g(v) (models.gp.GPResidual with
    ``output_scaling = "rotor_speed"``: its ``scaled`` and ``thrust_scale``), for gp-ref's nodes;
    None for a residual without one (unscaled GP, the analytic law): its table is d itself."""
    if not getattr(residual, "scaled", False):
        return None
    from models.gp import rotor_speed_factor
    hover, tmax = (float(v) for v in residual.thrust_scale)
    return lambda T: rotor_speed_factor(T, hover, tmax, ca.fmin, ca.fmax, ca.sqrt)


def table_correction(x, u, g, lin, wind, scaling):
    """gp-ref's correction at a node k >= 1 from its table row: g, or with ``lin`` = [J, vb_ref]
    (the linear table) g + J (R(q)^T (v - wind) - vb_ref), times s(sum(u)) (``scaling``, a scaled
    residual; None: no factor). J is the diagonal of dg/dv_body: the GP is per axis."""
    if lin is not None:
        g = g + lin[:3] * (quat.rotate_inv(x[3:7], x[7:10] - wind) - lin[3:])
    return g if scaling is None else scaling(ca.sum1(u)) * g


def rk4_with_residual(model: NominalModel, residual, x, u, dt: float, d_x=None, wind=None, e=None, numbers=None):
    """One RK4 step of the nominal model with d = residual(R(q)^T (v - wind)) re-evaluated at every
    stage: the GP inside the dynamics, as Torrente et al.'s ERK integrator has it; the thrust
    sum(u) is held over the interval as u is. ``d_x``: the
    residual at x already built (the same expression, so it is evaluated once). ``e``: a world
    acceleration added at every stage (the offset-free correction)."""
    return rk4_with_correction(model, lambda xs: residual_at(residual, xs, wind, u, numbers), x, u, dt, d_x, e)


def rk4_with_correction(model: NominalModel, correction, x, u, dt: float, d_x=None, e=None):
    """One RK4 step with the body correction ``correction(x_stage)`` re-evaluated at every stage
    (gp-full's residual, gp-ref's linear table); ``d_x`` and ``e`` as in ``rk4_with_residual``."""
    def f(xs, d=None):
        d = correction(xs) if d is None else d
        if e is not None:
            d = d + quat.rotate_inv(xs[3:7], e)
        return model.f(xs, u, d)
    k1 = f(x, d_x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def build_qp_data(model: NominalModel, N: int, dt: float, Q, R, Q_T, residual=None,
                  residual_in_stages: bool = True, table_scaling=None,
                  table: str = "value") -> tuple[ca.Function, ca.DM]:
    """SX function qp_data(w, p) -> (g, A, b, lbx, ubx) and the constant Hessian H.

    ``residual`` given: gp-full, for k >= 1 the residual of the predicted state inside the
    dynamics: at every RK4 stage (``residual_in_stages``, Torrente et al.) or once at the node
    and held over the interval (eq. 3's d(x_k)). Its function has a sixth output ``d``: the
    residual at the iterate's nodes 1..N-1 (the node value the dynamics use, the same
    expression, so reporting it costs no second evaluation).

    ``table_scaling`` given (gp-ref, ``thrust_factor``): for k >= 1 the node's parameter is g_k
    and its correction s(sum(u_k)) g_k, held over the interval; the sixth output ``d`` is that
    product at the iterate's nodes 1..N-1, as gp-full's. ``table`` (gp-ref's table kind other than
    "value", ``table_node``): node k's dynamics with the table's extra columns, scaled or not.
    """
    L = OCPLayout(N, TABLE_COLUMNS[table], residual_numbers(residual).size)
    w = ca.SX.sym("w", L.nw)
    p = ca.SX.sym("p", L.np_)
    xs, us, xr, ur, ds, wind, e, ls = _split(L, N, w, p)
    th = p[L.o_theta:] if L.ntheta else None
    F = model.casadi_rk4(dt)
    gaps, d_nodes, jgaps = [], [], []      # jgaps: the gaps the Jacobian is taken of, where they differ
    for k in range(N):
        if residual is not None and k >= 1:
            d_nodes.append(residual_at(residual, xs[k], wind, us[k], th))
            if residual_in_stages:
                gaps.append(rk4_with_residual(model, residual, xs[k], us[k], dt, d_nodes[-1], wind, e, th)
                            - xs[k + 1])
                jgaps.append(gaps[-1])
                continue
        elif (table_scaling is not None or table != "value") and k >= 1:
            xn, dk, xj = table_node(model, F, xs[k], us[k], ds[k], ls[k], wind, e, dt, table_scaling, table)
            d_nodes.append(dk)
            gaps.append(xn - xs[k + 1])
            jgaps.append(xj - xs[k + 1])
            continue
        d = d_nodes[-1] if d_nodes and k >= 1 else ds[k]
        gaps.append(F(xs[k], us[k], d + quat.rotate_inv(xs[k][3:7], e)) - xs[k + 1])
        jgaps.append(gaps[-1])
    G = ca.vertcat(*gaps)
    wref = ca.vertcat(*[ca.vertcat(xr[k], ur[k]) for k in range(N)], xr[N])
    hdiag = hessian_diagonal(N, Q, R, Q_T)
    H = qp_hessian(N, Q, R, Q_T)
    g = ca.DM(hdiag) * (w - wref)
    A = ca.jacobian(ca.vertcat(*jgaps), w)
    lo, hi = _bounds(model, N, us)
    outs, names = [g, A, -G, lo, hi], ["g", "a", "b", "lbx", "ubx"]
    if d_nodes:
        outs.append(ca.vertcat(*d_nodes))
        names.append("d")
    f = ca.Function("qp_data", [w, p], outs, ["w", "p"], names)
    return f, H


def hessian_diagonal(N: int, Q, R, Q_T) -> np.ndarray:
    """The diagonal of the QP's constant Hessian, (Q, R, ..., Q, R, Q_T) in w layout."""
    return np.concatenate([np.concatenate([np.asarray(Q), np.asarray(R)])] * N + [np.asarray(Q_T)]).astype(float)


def qp_hessian(N: int, Q, R, Q_T) -> ca.DM:
    """The QP's constant Hessian, diagonal (the cost is quadratic in w)."""
    hdiag = hessian_diagonal(N, Q, R, Q_T)
    return ca.DM(ca.Sparsity.diag(hdiag.size), hdiag)


def has_node_corrections(N: int, residual=None, table_scaling=None, table: str = "value") -> bool:
    """Whether ``build_qp_data`` (and ``build_qp_blocks``) with these arguments have the sixth
    output ``d``: the corrections at the iterate's nodes 1..N-1 (gp-full; gp-ref scaled or with a
    table other than "value")."""
    return N >= 2 and (residual is not None or table_scaling is not None or table != "value")


def table_node(model, F, x, u, g, lin, wind, e, dt, scaling, table: str):
    """gp-ref's node k >= 1: (x_{k+1}, the body correction at the node, the x_{k+1} whose
    derivatives the QP takes: x_{k+1} itself but for "linear-gaps") from its table row g_k
    and the table's extra columns ``lin`` (``TABLE_COLUMNS[table]``), s(sum(u_k)) held over the
    interval (``scaling`` None: no factor), the offset e held at the node's attitude, as nominal's
    node holds it. ``F``: the nominal RK4 with d held (``NominalModel.casadi_rk4``).

    - "value": d = s g_k held (the paper's table);
    - "linear": d = s (g_k + J_k (R(q)^T (v - w) - vb_ref,k)) at every RK4 stage's state
      (``_rk4_linear_table``);
    - "linear-gaps": the linear table's x_{k+1} (the gaps, the prediction) with the value table's
      derivatives (the QP's A_k, B_k: the linear term's are left out, an inexact RTI Jacobian)."""
    e_b = quat.rotate_inv(x[3:7], e)
    if table == "value":
        d = table_correction(x, u, g, None, wind, scaling)
        xn = F(x, u, d + e_b)
        return xn, d, xn
    if table in ("linear", "linear-gaps"):
        d = table_correction(x, u, g, lin, wind, scaling)
        xn = _rk4_linear_table(model, x, u, g, lin, wind, e, dt, scaling, d)
        if table == "linear":
            return xn, d, xn
        return xn, d, F(x, u, table_correction(x, u, g, None, wind, scaling) + e_b)
    raise ValueError(f"unknown gp-ref table {table!r}: one of {', '.join(TABLE_COLUMNS)}")


def _rk4_linear_table(model, x, u, g, lin, wind, e, dt, scaling, d_x):
    """gp-ref's linear table inside the dynamics: node k's row (g_k, J_k, vb_ref,k) and s(sum(u_k))
    held over the interval, the linearised GP evaluated at every RK4 stage's body velocity (held
    at the node instead, it flew worse than the value table: docs/mpc.md); the offset e held at
    the node's attitude, as nominal's node holds it (one rotation a stage fewer)."""
    s = 1.0 if scaling is None else scaling(ca.sum1(u))
    sg, sj, e_b = s * (g - lin[:3] * lin[3:]), s * lin[:3], quat.rotate_inv(x[3:7], e)
    corr = lambda xs: sg + sj * quat.rotate_inv(xs[3:7], xs[7:10] - wind) + e_b     # noqa: E731
    return rk4_with_correction(model, corr, x, u, dt, None if d_x is None else d_x + e_b)


def _bounds(model: NominalModel, N: int, us):
    """The step's bounds in w layout: dx_0 fixed (the estimate), the rotor thrusts within the
    vehicle's range, every other state free."""
    inf = np.inf
    lo, hi = [], []
    for k in range(N):
        lo += [ca.DM.zeros(NX) if k == 0 else -inf * ca.DM.ones(NX), model.u_min - us[k]]
        hi += [ca.DM.zeros(NX) if k == 0 else inf * ca.DM.ones(NX), model.u_max - us[k]]
    lo.append(-inf * ca.DM.ones(NX))
    hi.append(inf * ca.DM.ones(NX))
    return ca.vertcat(*lo), ca.vertcat(*hi)


def _split(L: "OCPLayout", N: int, w, p):
    """w and p (SX or MX) cut into their parts: states, inputs, reference states and inputs, the
    held residuals, the wind estimate, the offset and the linear table's rows (None per node
    without it) (the layout of OCPLayout)."""
    xs = [w[k * (NX + NU): k * (NX + NU) + NX] for k in range(N + 1)]
    us = [w[k * (NX + NU) + NX: (k + 1) * (NX + NU)] for k in range(N)]
    o_u, o_d = NX * (N + 1), NX * (N + 1) + NU * N
    xr = [p[k * NX:(k + 1) * NX] for k in range(N + 1)]
    ur = [p[o_u + k * NU: o_u + (k + 1) * NU] for k in range(N)]
    ds = [p[o_d + k * ND: o_d + (k + 1) * ND] for k in range(N)]
    ls = [p[L.o_lin + k * L.nlin: L.o_lin + (k + 1) * L.nlin] if L.lin else None for k in range(N)]
    return xs, us, xr, ur, ds, p[L.o_wind:L.o_wind + 3], p[L.o_wind + 3:L.o_wind + 6], ls


def build_qp_blocks(model: NominalModel, N: int, dt: float, Q, R, Q_T, residual=None,
                    residual_in_stages: bool = True, table_scaling=None, table: str = "value") -> ca.Function:
    """The QP data of ``build_qp_data`` for the compiled step, with the Jacobian as HPIPM takes it:
    ``ab`` = the N dense blocks [A_k | B_k] = d x_{k+1} / d(x_k, u_k), column-major, one after
    the other (the shim scatters nothing). Built as an MX function calling one SX function per
    node kind N times, so its compiled code is one node's: the whole-horizon SX function of
    ``build_qp_data`` is 560 kB of straight-line code for nominal (2.3 MB for gp-full with a GP),
    more than this machine's 512 kB L2 per core, and ran from L3 on every step. The same
    expressions node by node (the Jacobian's entries may sum in another order: rounding)."""
    L = OCPLayout(N, TABLE_COLUMNS[table], residual_numbers(residual).size)
    x, u, d = ca.SX.sym("x", NX), ca.SX.sym("u", NU), ca.SX.sym("d", ND)
    sw, se = ca.SX.sym("wind", 3), ca.SX.sym("e", 3)
    F = model.casadi_rk4(dt)
    z = ca.vertcat(x, u)
    xn = F(x, u, d + quat.rotate_inv(x[3:7], se))
    param = ca.Function("node_param", [x, u, d, sw, se], [xn, ca.densify(ca.jacobian(xn, z))])
    gp = None
    if residual is not None:
        th = ca.SX.sym("theta", L.ntheta)
        dx = residual_at(residual, x, sw, u, th if L.ntheta else None)
        xn = (rk4_with_residual(model, residual, x, u, dt, dx, sw, se, th if L.ntheta else None)
              if residual_in_stages else F(x, u, dx + quat.rotate_inv(x[3:7], se)))
        gp = ca.Function("node_gp", [x, u, sw, se, th], [xn, ca.densify(ca.jacobian(xn, z)), dx])
    scaled = None
    if table_scaling is not None or table != "value":   # gp-ref, nodes 1..N-1: the table's row (+ extra columns)
        lin = [ca.SX.sym("lin", L.nlin)] if L.lin else []
        xn, dx, xj = table_node(model, F, x, u, d, lin[0] if lin else None, sw, se, dt, table_scaling, table)
        outs = [xn, ca.densify(ca.jacobian(xj, z)), dx]
        # the linear table's stages repeat subexpressions (s(T), the rotations) that SX keeps apart:
        # shared, its node is 6.7k operations instead of 10.0k (the value node's 5.9k)
        shared = ca.cse(outs) if L.lin else outs
        scaled = ca.Function("node_scaled", [x, u, d, sw, se] + lin, shared)
    w = ca.MX.sym("w", L.nw)
    p = ca.MX.sym("p", L.np_)
    xs, us, xr, ur, ds, wind, e, ls = _split(L, N, w, p)
    gaps, blocks, d_nodes = [], [], []
    for k in range(N):
        if gp is not None and k >= 1:
            xk_next, J, dk = gp(xs[k], us[k], wind, e, p[L.o_theta:L.np_])
            d_nodes.append(dk)
        elif scaled is not None and k >= 1:
            xk_next, J, dk = scaled(xs[k], us[k], ds[k], wind, e, *([ls[k]] if L.lin else []))
            d_nodes.append(dk)
        else:
            xk_next, J = param(xs[k], us[k], ds[k], wind, e)
        gaps.append(xk_next - xs[k + 1])
        blocks.append(ca.vec(J))
    wref = ca.vertcat(*[ca.vertcat(xr[k], ur[k]) for k in range(N)], xr[N])
    g = ca.DM(hessian_diagonal(N, Q, R, Q_T)) * (w - wref)
    lo, hi = _bounds(model, N, us)
    outs = [g, ca.vertcat(*blocks), -ca.vertcat(*gaps), lo, hi]
    names = ["g", "ab", "b", "lbx", "ubx"]
    if d_nodes:
        outs.append(ca.vertcat(*d_nodes))
        names.append("d")
    name = ("qp_blocks_gpfull" if residual is not None else
            "qp_blocks_gpref_" + {"linear": "lin", "linear-gaps": "lingaps"}[table] if L.lin
            else "qp_blocks_gpref" if scaled is not None else "qp_blocks")
    return ca.Function(name, [w, p], outs, ["w", "p"], names)


def hpipm_solver(H: ca.DM, A_sp: ca.Sparsity, N: int, hpipm_opts: dict) -> ca.Function:
    opts = {
        "N": N, "nx": [NX] * (N + 1), "nu": [NU] * N + [0], "ng": [0] * (N + 1),
        # a failed QP raises; the MPC catches it and reports Command.ok = False
        "error_on_fail": True,
        "hpipm": dict(hpipm_opts),
    }
    return ca.conic("rti_qp", "hpipm", {"h": H.sparsity(), "a": A_sp}, opts)


# Compilation with a disk cache -----------------------------------------------------------------
@dataclass
class Compiled:
    function: ca.Function
    route: str           # "gcc" (compiled shared library) or "vm" (CasADi's SX virtual machine)
    path: Path | None
    compile_time: float  # s spent in gcc now (0 on a cache hit)


def compile_function(f: ca.Function, mode: str = "gcc", flags: tuple[str, ...] = ("-O2",)) -> Compiled:
    """Compile f to C with gcc, cached under cache_dir() by a hash of f's serialisation (its whole
    expression graph, which determines the generated C for a casadi version: the C is generated
    only on a cache miss).

    mode "vm" uses CasADi's virtual machine. If gcc is absent or fails, fall back to the VM and
    say so (a logged warning; the route is reported in ``Compiled.route`` and by the bench).
    """
    import time
    if mode == "vm":
        return Compiled(f, "vm", None, 0.0)
    name = f.name()

    def source() -> str:
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": False})
        cg.add(f)
        return cg.dump()

    t0 = time.perf_counter()
    try:
        so, now = gcc_shared(source, name, flags, ("-lm",), f"casadi {ca.__version__} codegen with_header=0",
                             key_source=f.serialize())
    except CompileError as exc:
        log.warning("%s: the MPC's QP data run in CasADi's VM (slower). Install gcc for the compiled route.", exc)
        return Compiled(f, "vm", None, 0.0)
    compiled_now = time.perf_counter() - t0 if now else 0.0
    if now:
        log.info("compiled %s in %.1f s -> %s", name, compiled_now, so)
    return Compiled(ca.external(name, str(so)), "gcc", so, compiled_now)
