"""The MPC of the paper: one formulation, three controllers (nominal, gp-full, gp-ref).

SQP real-time iteration: each control step solves one QP (HPIPM) around the previous solution
shifted by the elapsed time, then takes the full step. The QP data (gradient, constraint
Jacobian, gaps, bounds) come from one compiled CasADi function (``offboard.ocp``), called through
``Function.buffer()`` on preallocated numpy arrays that HPIPM reads in place (called directly,
``offboard.hpipm_direct``; or CasADi's HPIPM conic), so a step costs no conversions.

The three controllers differ only in the per-node corrections d_k (body-frame accelerations):
- ``nominal``: d = 0;
- ``gp-ref`` (paper eq. 10): d_0 = mu(measured v_body), d_1..d_{N-1} from a table computed
  before flight by one batched prediction along the whole reference. For a residual
  d = s(T) g(v) (models.gp's rotor-speed scaling) the table holds the GP part g(v_ref) and each
  node multiplies it by s(sum(u_k)) of its own thrust decision variable inside the OCP (a square
  root, no GP evaluation: ``offboard.ocp.thrust_factor``). ``gp_ref_table = "linear"``: each
  table row also holds the GP's (diagonal) Jacobian J = dg/dv_body and the body velocity vb_ref
  it was taken at, and node k's g is g_k + J_k (R(q_k)^T (v_k - w) - vb_ref,k): the GP
  linearised around the reference, so the QP sees the correction change as the plan leaves the
  reference (``offboard.ocp.table_correction``; no GP evaluation online). ``"linear-gaps"``: the
  same dynamics, but the QP's Jacobian is the value table's (the linear term's derivatives left
  out: an inexact RTI Jacobian, ~5 us a step less; ``offboard.ocp.table_node``). Extension the paper
  proposed but never tested: when the position is further than ``gp_ref_deviation`` from the
  reference, the table's part comes from the previous solution's predicted trajectory instead
  (counted in ``MPC.deviation_steps``);
- ``gp-full`` (Torrente et al.): the residual's symbolic mean inside the dynamics at nodes
  1..N-1, at every RK4 stage (``gp_full_in_stages``; its own compiled QP data), node 0 at the
  measured state as a parameter.

Wind and offset-free (``MPC.step(x, t, wind, accel)``, given by the companion from the filter):
every residual is evaluated at the *air-relative* body velocity R(q)^T (v - wind): node 0 online,
gp-full inside the horizon, the gp-ref table along v_ref - wind (the table is rebuilt when the
wind estimate has moved more than ``wind_table_tolerance`` from the wind it was built with).
``offset_free``: the part of the filter's unmodelled acceleration ``accel`` (world: its drag law
at v - w plus its disturbance b) that the controller's own node-0 correction does not predict,
e = accel - R(q_0) d_0, is held constant over the horizon (an OCP parameter). At node 0 the
correction is then exactly the filter's, so the GP and b are never counted twice; for nominal
d_0 = 0 and e is all of it.

A failed QP, or a non-finite result, gives ``Command.ok = False`` with the reason in
``Command.status``; the caller decides the fallback. Nothing is hidden.
"""
from __future__ import annotations

import ctypes as C
import logging
import math
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from models.dynamics import NU, NX, NominalModel
from models.residual import ResidualModel

from .hpipm_direct import STATUS as HPIPM_STATUS
from . import mpc_step
from .hpipm_direct import DirectHPIPM, DirectHPIPMError
from .ocp import (ND, TABLE_COLUMNS, OCPLayout, build_qp_blocks, build_qp_data, compile_function, has_node_corrections,
                  hpipm_solver, qp_hessian, residual_at, residual_numbers, thrust_factor)
from .reference.trajectory import Reference

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

log = logging.getLogger(__name__)
SETTINGS_DIR = Path(__file__).parent / "settings"
CONTROLLERS = ("nominal", "gp-full", "gp-ref")


class MPCError(RuntimeError):
    """The MPC cannot be set up (bad settings, missing residual model, no reference)."""


@dataclass(frozen=True)
class MPCSettings:
    nodes: int = 10
    horizon: float = 1.0
    rate: float = 50.0
    Q: tuple = (10.0,) * 3 + (0.1,) * 4 + (0.05,) * 6
    Q_T: tuple = (10.0,) * 3 + (0.1,) * 4 + (0.05,) * 6
    R: tuple = (0.01,) * 4
    gp_ref_deviation: float = 0.5
    rate_lead: float = 0.045           # s: the body rates sent are the prediction at t + rate_lead
    thrust_lead: float = 1.0           # motor time constants: the planned thrust profile read that far ahead
    gp_full_in_stages: bool = True
    offset_free: bool = False          # the filter's unexplained acceleration held over the horizon
    wind_table_tolerance: float = 0.5  # m/s: gp-ref rebuilds its table when the wind moved this much
    gp_ref_table: str = "linear-gaps"  # "linear" (g + J (vb - vb_ref), each RK4 stage) | "linear-gaps" (its
                                       # dynamics, the value table's Jacobian) | "value" (g at the reference)
    compile: str = "gcc"
    gcc_flags: tuple = ("-O2",)
    qp_solver: str = "direct"          # "direct" (offboard.hpipm_direct) | "casadi" (the HPIPM conic)
    step: str = "compiled"             # "compiled" (offboard.mpc_step, one C call) | "python" (numpy)
    hpipm: dict = field(default_factory=lambda: {"mode": "speed_abs", "mu0": 0.01, "iter_max": 50})
    qp_fast_path: bool = True          # direct route: the active set first, the IPM if it does not settle

    @property
    def dt(self) -> float:
        return self.horizon / self.nodes

    @classmethod
    def load(cls, path: str | Path | None = None, **overrides) -> "MPCSettings":
        """Read the [mpc] section of a settings TOML (default: offboard/settings/default.toml)."""
        path = Path(path) if path else SETTINGS_DIR / "default.toml"
        if not path.is_file():
            raise MPCError(f"no settings file {path}; the bundled one is {SETTINGS_DIR / 'default.toml'}")
        try:
            data = tomllib.loads(path.read_text()).get("mpc")
        except tomllib.TOMLDecodeError as exc:
            raise MPCError(f"{path}: not valid TOML: {exc}") from exc
        if data is None:
            raise MPCError(f"{path}: no [mpc] section")
        known = {f for f in cls.__dataclass_fields__}
        unknown = set(data) - known
        if unknown:
            raise MPCError(f"{path}: unknown [mpc] keys {sorted(unknown)}; known: {sorted(known)}")
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in data.items()}
        s = cls(**kw)
        s = replace(s, **overrides) if overrides else s
        s.validate(str(path))
        return s

    def validate(self, where: str = "settings") -> None:
        if self.nodes < 2 or self.horizon <= 0 or self.rate <= 0:
            raise MPCError(f"{where}: nodes >= 2, horizon > 0 and rate > 0 needed")
        if len(self.Q) != NX or len(self.Q_T) != NX or len(self.R) != NU:
            raise MPCError(f"{where}: Q and Q_T need {NX} weights, R needs {NU}")
        if min(self.Q) < 0 or min(self.Q_T) < 0 or min(self.R) <= 0:
            raise MPCError(f"{where}: weights must be >= 0 (R > 0)")
        if not 0.0 < self.rate_lead <= self.dt:
            raise MPCError(f"{where}: rate_lead must be in (0, {self.dt:g}] s (0 < lead <= horizon/nodes), "
                           f"got {self.rate_lead}")
        if isinstance(self.thrust_lead, bool) or not (isinstance(self.thrust_lead, (int, float))
                                                       and 0.0 <= self.thrust_lead <= 4.0):
            raise MPCError(f"{where}: thrust_lead must be a number of motor time constants in [0, 4], "
                           f"got {self.thrust_lead!r}")
        if self.qp_solver not in ("direct", "casadi"):
            raise MPCError(f"{where}: qp_solver must be 'direct' or 'casadi', got {self.qp_solver!r}")
        if not isinstance(self.qp_fast_path, bool):
            raise MPCError(f"{where}: qp_fast_path must be true or false, got {self.qp_fast_path!r}")
        if not isinstance(self.offset_free, bool):
            raise MPCError(f"{where}: offset_free must be true or false, got {self.offset_free!r}")
        if not (self.wind_table_tolerance > 0 and math.isfinite(self.wind_table_tolerance)):
            raise MPCError(f"{where}: wind_table_tolerance must be a positive number of m/s, "
                           f"got {self.wind_table_tolerance!r}")
        if self.gp_ref_table not in TABLE_COLUMNS:
            raise MPCError(f"{where}: gp_ref_table must be one of {', '.join(map(repr, TABLE_COLUMNS))}, "
                           f"got {self.gp_ref_table!r}")
        if self.step not in ("compiled", "python"):
            raise MPCError(f"{where}: step must be 'compiled' or 'python', got {self.step!r}")
        if self.compile not in ("gcc", "vm"):
            raise MPCError(f"{where}: compile must be 'gcc' or 'vm', got {self.compile!r}")


@dataclass
class Command:
    """One control step's output, for the rate controller (thrust + body rates) or the rotors."""
    t: float
    thrust_collective: float         # N: the plan's thrust profile at t + thrust_lead x motor time constant
    body_rates: np.ndarray           # FLU rad/s: the predicted rates at t + rate_lead
    rotor_thrusts: np.ndarray        # (4,) N, node 0
    ok: bool
    status: str                      # "ok" or what failed
    solve_time: float                # s, the whole step: parameters, QP data, QP, unpacking
    d: np.ndarray                    # (N,3) the corrections used (body frame, m/s^2)
    d_source: str = "none"           # "none" | "reference" | "prediction" | "symbolic"
    offset: np.ndarray | None = None # (3,) world m/s^2: the offset-free correction e used


def _shift_matrix(N: int, s: float) -> np.ndarray:
    """(N+1, N+1) linear interpolation of node rows at k + s, held at node N."""
    M = np.zeros((N + 1, N + 1))
    for k in range(N + 1):
        f = min(k + s, float(N))
        i = min(int(f), N - 1)
        a = f - i
        M[k, i] += 1.0 - a
        M[k, i + 1] += a
    return M


def _rotate_inv_batch(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q)^T v for rows of q (n,4) and v (n,3): v - 2w (r x v) + 2 r x (r x v)."""
    w, r = q[:, :1], q[:, 1:]
    c = np.cross(r, v)
    return v - 2.0 * w * c + 2.0 * np.cross(r, c)


def _rotate_batch(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q) v for rows of q (n,4) and v (n,3): v + 2w (r x v) + 2 r x (r x v)."""
    w, r = q[:, :1], q[:, 1:]
    c = np.cross(r, v)
    return v + 2.0 * w * c + 2.0 * np.cross(r, c)


@dataclass
class QPFastPath:
    """The QP solves of a flight (direct route): ``solves``, ``fast`` (the fast path's active
    set met the KKT conditions, so it was the solution and no interior point ran) and the interior
    point's iterations over the others; all visible, nothing folded into another count."""
    solves: int = 0
    fast: int = 0
    ipm_iterations: int = 0

    def count(self, fast: bool, iterations: int) -> None:
        self.solves += 1
        self.fast += fast
        self.ipm_iterations += 0 if fast else iterations

    @property
    def share(self) -> float:
        return self.fast / self.solves if self.solves else 0.0


class MPC:
    def __init__(self, model: NominalModel, settings: MPCSettings | str | Path | None = None,
                 controller: str = "nominal", residual: ResidualModel | None = None):
        if controller not in CONTROLLERS:
            raise MPCError(f"unknown controller {controller!r}: use one of {', '.join(CONTROLLERS)}")
        if controller != "nominal" and residual is None:
            raise MPCError(f"controller {controller!r} needs a residual model: pass residual=GPResidual "
                           f"(models.gp) or AnalyticDragResidual(params) (models.residual)")
        if not isinstance(settings, MPCSettings):
            settings = MPCSettings.load(settings)
        self.model, self.settings, self.controller, self.residual = model, settings, controller, residual
        s = settings
        self.N, self.dt = s.nodes, s.dt
        t0 = time.perf_counter()
        # gp-ref with a scaled residual: s(T) of each node's thrust applied to the table's g
        self.table_scaling = thrust_factor(residual) if controller == "gp-ref" else None
        # gp-ref's linear table: dg/dv_body along the reference too (None: the value table)
        self.table = s.gp_ref_table if controller == "gp-ref" else "value"
        self._table_jac = (_table_jacobian(residual, self.table_scaling is None)
                           if TABLE_COLUMNS[self.table] else None)
        self.layout = OCPLayout(self.N, TABLE_COLUMNS[self.table],
                                residual_numbers(residual).size if controller == "gp-full" else 0)
        H = qp_hessian(self.N, s.Q, s.R, s.Q_T)
        # the whole-horizon QP data: built on first use (qp_function), by the Python step only
        self._qp_function, self.compiled = None, None
        # d_0 = residual(R(q_0)^T v_0) of the current state, compiled like the QP data: a call
        # costs ~0.4 us, the same in numpy ~5 us (a tenth of the Python side of a step)
        self._node0 = (compile_function(_node0_function(residual), s.compile, tuple(s.gcc_flags))
                       if controller != "nominal" else None)
        self._direct = _direct_solver(self.N, H, s) if s.qp_solver == "direct" else None
        self.qp_route = "hpipm-direct" if self._direct is not None else "casadi-conic"
        self.solver = (None if self._direct is not None else
                       hpipm_solver(H, self.qp_function.sparsity_out("a"), self.N, s.hpipm))
        self.qp_iterations = -1            # HPIPM iterations of the last solve (direct route)
        self.qp_fast = QPFastPath()        # how often the unbounded minimiser was the solution
        self._bind(H)
        self._cstep = _CompiledStep.build(self) if s.step == "compiled" else None
        self.route = "gcc" if self._cstep is not None else _python_step(self)
        self.step_route = "compiled" if self._cstep is not None else "python"
        self.build_time = time.perf_counter() - t0
        self.reference: Reference | None = None
        self.d_table: np.ndarray | None = None
        self.table_wind = np.zeros(3)      # the wind the gp-ref table was computed for
        self.table_rebuilds = 0            # in-flight rebuilds for a changed wind estimate
        self.precompute_time = 0.0
        self.deviation_steps = 0
        self.steps = 0
        self.failures = 0
        self._t_last: float | None = None

    @property
    def qp_function(self):
        """The whole-horizon QP data (offboard.ocp.build_qp_data), the Python step's, built on
        first use: the compiled step runs build_qp_blocks' node functions instead, and this SX
        graph was ~0.5 s of gp-ref's MPC build (gp-full's C, 2.3 MB, took gcc 85 s)."""
        if self._qp_function is None:
            self._qp_function = _whole_horizon(self)
        return self._qp_function

    # Buffers ------------------------------------------------------------------------------
    def _bind(self, H) -> None:
        """Bind numpy arrays to the QP-data function and the conic once (Function.buffer()).

        The QP data are written straight into the arrays the conic reads. casadi 3.8.2's HPIPM
        conic drops its result pointers after a buffered call (later calls return the first
        solution again), so they are re-bound before every solve (_solve). Fusing both into one
        MX function, the other fast route, segfaults with this build.
        """
        L, N = self.layout, self.N
        # w lives in a padded buffer of N+1 rows [x_k, u_k] (the last u is padding): the
        # shifted warm start is then one matrix product on a view, with no stacking per step
        self._wpad = np.zeros((N + 1) * (NX + NU))
        self.w = self._wpad[:L.nw]
        self.p = np.zeros(L.np_)
        D = self._direct
        # the direct route's padded arrays are written by the QP-data function in place
        self.g = D.g[:L.nw] if D else np.zeros(L.nw)
        # the Jacobian's nonzeros, the Python step's (the compiled step writes HPIPM's blocks):
        # sized by _python_step on the direct route
        self.a = np.zeros(0 if D else self.qp_function.nnz_out(1))
        self.b = np.zeros(L.nc)
        self.lbx = D.lb[:L.nw] if D else np.zeros(L.nw)
        self.ubx = D.ub[:L.nw] if D else np.zeros(L.nw)
        # gp-full's function (and gp-ref's with a scaled residual) also returns the correction at
        # the nodes 1..N-1 of the iterate (the values its dynamics use, shared subexpressions):
        # the reported corrections cost nothing
        self._d_sym = (np.zeros(ND * (N - 1)) if has_node_corrections(
            N, self.residual if self.controller == "gp-full" else None, self.table_scaling, self.table) else None)
        self.h = np.asarray(H.nonzeros(), float)
        self.dw = D.dw[:L.nw] if D else np.zeros(L.nw)
        if D:
            D.bind(self.a, self.b)
        else:
            _bind_conic(self)
        o_u = NX * (N + 1)
        o_d = o_u + NU * N
        o_w = L.o_wind
        self._p_wind = self.p[o_w:o_w + 3]      # the wind estimate (world), for every residual
        self._p_e = self.p[o_w + 3:o_w + 6]     # the offset-free correction (world accel)
        # views of p and w written in place each step
        self._p_xr = self.p[:o_u].reshape(N + 1, NX)
        self._p_ur = self.p[o_u:o_d].reshape(N, NU)
        self._p_dr = self.p[o_d:o_d + ND * N].reshape(N, ND)
        self._p_lin = self.p[L.o_lin:L.o_lin + L.nlin * N].reshape(N, L.nlin) if L.lin else None   # gp-ref's extra
        self.p[L.o_theta:] = residual_numbers(self.residual) if L.ntheta else 0.0   # gp-full's model, once
        self._Z = self._wpad.reshape(N + 1, NX + NU)
        self._W = self._Z[:N]
        self._XN = self.w[(NX + NU) * N:]
        self._Zs = np.empty_like(self._Z)
        self._rows = np.empty((N + 1, NX + NU + ND + L.nlin))
        self._shift: dict[float, np.ndarray] = {}
        self._dev2 = self.settings.gp_ref_deviation ** 2
        self._lead_frac = self.settings.rate_lead / self.settings.dt
        self._thrust_frac = thrust_lead_fractions(self.model.params, self.settings)
        self._thrust_max = float(self.model.params.max_collective_thrust)
        if self._node0 is not None:
            self._n0_buf, self._n0_run = _bind_node0(self._node0.function, self._W, self._p_wind, self._p_dr)

    def _solve(self) -> None:
        """QP data, then the QP; a failed QP raises RuntimeError (the step reports it)."""
        self._qp_run()
        if self._direct is not None:
            r = self._direct.solve()
            self.qp_iterations = r.iterations
            self.qp_fast.count(r.fast, r.iterations)
            if r.status != 0:
                raise RuntimeError(_hpipm_failure(r.status, r.iterations))
            return
        set_res = self._sv_buf.set_res
        for i, mv in enumerate(self._sv_out):
            set_res(i, mv)
        self._sv_run()

    # Before flight ------------------------------------------------------------------------
    def prepare(self, reference: Reference, wind=None) -> None:
        """Take the reference; for gp-ref precompute the correction table along all of it, at the
        air-relative velocity v_ref - wind (``wind``: the estimate known before flight, default
        still air; a later estimate further than wind_table_tolerance rebuilds the table)."""
        self.reference = reference
        if self.controller == "gp-ref":
            t0 = time.perf_counter()
            self.table_wind = np.zeros(3) if wind is None else np.asarray(wind, float).reshape(3).copy()
            self.d_table = _table_corrections(self.residual, reference, self.table_wind,
                                              self.table_scaling is None, self._table_jac)
            self.precompute_time = time.perf_counter() - t0
        ref = reference
        d_tab = self.d_table if self.d_table is not None else np.zeros((ref.t.size, ND))
        self._table = np.hstack([ref.x_ref, ref.u_ref, d_tab])
        self._t0, self._inv_dt = float(ref.t[0]), 1.0 / ref.dt
        self._node_offsets = self.dt * np.arange(self.N + 1) * self._inv_dt
        self._f_max, self._i_max = float(ref.t.size - 1), ref.t.size - 2
        # node spacing a whole number of grid steps (0.1 s on 0.01 s): the node rows are strided
        # views of the table and one blend weight serves all of them
        stride = self.dt * self._inv_dt
        self._stride = int(round(stride)) if abs(stride - round(stride)) < 1e-9 and stride >= 1 else 0
        self.reset()

    def reset(self) -> None:
        self._t_last = None
        if self._cstep is not None:
            self._cstep.restart(self)
        self.deviation_steps = self.steps = self.failures = self.table_rebuilds = 0
        self.qp_fast = QPFastPath()

    def _follow_wind(self, wind: np.ndarray) -> None:
        """gp-ref: rebuild the table when the wind estimate left the table's wind by more than
        wind_table_tolerance (one batched prediction, a few ms; counted in table_rebuilds)."""
        dw = wind - self.table_wind
        if dw[0] * dw[0] + dw[1] * dw[1] + dw[2] * dw[2] <= self.settings.wind_table_tolerance ** 2:
            return
        self.table_wind[:] = wind           # in place: the compiled step reads this array
        self.d_table = _table_corrections(self.residual, self.reference, self.table_wind,
                                          self.table_scaling is None, self._table_jac)
        self._table[:, NX + NU:] = self.d_table
        self.table_rebuilds += 1

    # The control step -----------------------------------------------------------------------
    def step(self, x_est: np.ndarray, t: float, wind=None, accel=None) -> Command:
        """One control step from the estimate x_est at reference time t. ``wind``: the estimated
        wind (world m/s, default still air); ``accel``: the estimator's unmodelled world
        acceleration (offboard.estimator.StateEstimator.unmodelled_acceleration), used when
        ``offset_free`` is on (None: no correction)."""
        if self.reference is None:
            raise MPCError("call MPC.prepare(reference) before step()")
        if self._cstep is not None:
            return self._cstep.step(self, x_est, t, wind, accel)
        t_start = time.perf_counter()
        N = self.N
        if wind is None:
            self._p_wind[:] = 0.0
        else:
            self._p_wind[:] = wind
            if self.controller == "gp-ref":
                self._follow_wind(self._p_wind)
        rows = self._sample(t)                   # (N+1, 20): x_ref | u_ref | d_ref at the nodes
        self._warm_start(t, rows)
        x0 = self._W[0, :NX]                     # the iterate's x_0 is the estimate (a view of w)
        x0[:] = x_est
        q0, qr = x0[3:7], rows[0, 3:7]
        if q0[0] * qr[0] + q0[1] * qr[1] + q0[2] * qr[2] + q0[3] * qr[3] < 0:
            q0 *= -1.0                           # q and -q are one attitude: take the reference's sign
        self._p_xr[:] = rows[:, :NX]
        self._p_ur[:] = rows[:N, NX:NX + NU]
        source = self._corrections(x0, rows)
        _offset(self._p_e, x0, self._p_dr[0], accel, self.settings.offset_free, self.controller != "nominal")
        status = "ok"
        try:
            self._solve()
        except RuntimeError as exc:
            status = f"QP failed: {str(exc).splitlines()[-1][:120]}"
        if status == "ok" and not np.isfinite(self.dw).all():
            status = "QP returned non-finite values"
        ok = status == "ok"
        if ok:
            self.w += self.dw
        else:
            self.failures += 1
            self._t_last = None                    # next step restarts from the reference
        u0 = self._W[0, NX:].copy()
        w0, w1 = self._W[0, 10:13], (self._W[1, 10:13] if N > 1 else self._XN[10:13])
        rates = w0 + self._lead_frac * (w1 - w0)     # linear between nodes 0 and 1 (see rate_lead)
        thrust = _led_thrust(float(u0.sum()), float(self._W[1, NX:].sum()), self._thrust_frac, self._thrust_max)
        if not math.isfinite(thrust + float(rates.sum())):   # NaN and inf propagate through sums
            ok, status = False, status if status != "ok" else "non-finite command"
        d = self._p_dr.copy()
        if self._d_sym is not None:              # gp-full, scaled gp-ref: the corrections its dynamics used
            d[1:] = self._d_sym.reshape(N - 1, ND)
        self.steps += 1
        return Command(t=t, thrust_collective=thrust, body_rates=rates, rotor_thrusts=u0, ok=ok,
                       status=status, solve_time=time.perf_counter() - t_start, d=d, d_source=source,
                       offset=self._p_e.copy())


    def _sample(self, t: float) -> np.ndarray:
        """Reference rows (x, u, d) at the node times t + k dt, linear on the uniform grid."""
        T, R = self._table, self._rows
        f0 = (t - self._t0) * self._inv_dt
        i0 = int(f0)
        span = self._stride * self.N
        if self._stride and f0 >= 0.0 and i0 + span + 1 <= self._f_max:
            a = f0 - i0
            lo = T[i0:i0 + span + 1:self._stride]
            np.subtract(T[i0 + 1:i0 + span + 2:self._stride], lo, out=R)
            R *= a
            R += lo
        else:                                    # the ends of the reference: clipped, held
            f = f0 + self._node_offsets
            np.clip(f, 0.0, self._f_max, out=f)
            i = f.astype(int)
            np.minimum(i, self._i_max, out=i)
            a = (f - i)[:, None]
            np.multiply(T[i], 1.0 - a, out=R)
            R += T[i + 1] * a
        q = R[:, 3:7]
        q /= np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
        return R

    def _warm_start(self, t: float, rows: np.ndarray) -> None:
        """Shift the previous solution by the elapsed time; start from the reference if there is none.

        Node k of the new guess is the old solution interpolated at k + elapsed/dt (held at the
        last node); the interpolation matrix is cached per elapsed time (50 Hz: always the same).
        """
        N, Z = self.N, self._Z
        if self._t_last is None or not (0.0 <= t - self._t_last < self.settings.horizon):
            Z[:] = rows[:, :NX + NU]
        else:
            key = round((t - self._t_last) / self.dt, 9)
            M = self._shift.get(key)
            if M is None:
                M = self._shift[key] = _shift_matrix(N, key)
            Z[N, NX:] = Z[N - 1, NX:]              # the padding row holds the last input
            np.matmul(M, Z, out=self._Zs)
            q = self._Zs[:, 3:7]
            q /= np.sqrt(np.einsum("ij,ij->i", q, q))[:, None]
            Z[:] = self._Zs
        self._t_last = t

    def _corrections(self, x0: np.ndarray, rows: np.ndarray) -> str:
        """Write d_0..d_{N-1} into p (nominal: left at zero; gp-full: only d_0 is a parameter)."""
        if self.controller == "nominal":
            return "none"
        d = self._p_dr
        self._n0_run()                            # d[0] = residual(R(q_0)^T (v_0 - wind))
        if self.controller == "gp-full":
            return "symbolic"                     # d_1.. are the residual inside the dynamics
        e0, e1, e2 = x0[0] - rows[0, 0], x0[1] - rows[0, 1], x0[2] - rows[0, 2]
        if e0 * e0 + e1 * e1 + e2 * e2 > self._dev2:
            # off the reference: the table no longer describes where the vehicle will be
            self.deviation_steps += 1
            _off_reference(self)
            return "prediction"
        _from_table(d, self._p_lin, rows)
        return "reference"

    # Introspection --------------------------------------------------------------------------
    def predicted(self) -> tuple[np.ndarray, np.ndarray]:
        """The current solution: states (N+1,13) and rotor thrusts (N,4)."""
        return np.vstack([self._W[:, :NX], self._XN[None]]), self._W[:, NX:].copy()


class _CompiledStep:
    """MPC.step with its work around the QP in C (offboard.mpc_step): the same operations on the
    MPC's own buffers, one ctypes call a step. Python keeps the residual model's rare numpy
    branches (gp-ref's table rebuild, corrections off the reference) and builds the Command."""

    @classmethod
    def build(cls, m: "MPC") -> "_CompiledStep | None":
        """None, with a warning, where it cannot run: the Python step then runs (``step_route``)."""
        why = ("the QP is solved by CasADi's conic (qp_solver = 'casadi')" if m._direct is None else
               "the QP data run in CasADi's VM" if m.settings.compile != "gcc" or
               (m._node0 is not None and m._node0.path is None) else None)
        if why is None:
            try:
                return cls(m, mpc_step.step_library(tuple(m.settings.gcc_flags)))
            except mpc_step.CompileError as exc:
                why = str(exc)
        log.warning("compiled MPC step unavailable (%s): using the Python step (slower)", why)
        return None

    def __init__(self, m: "MPC", lib):
        self.lib, D, s = lib, m._direct, m.settings
        self.x_in, self.accel, self.out = np.zeros(NX), np.zeros(3), np.zeros(4 + NU + 3 + ND * m.N)
        blocks = compile_function(build_qp_blocks(m.model, m.N, m.dt, np.asarray(s.Q), np.asarray(s.R),
                                                  np.asarray(s.Q_T), m.residual if m.controller == "gp-full" else None,
                                                  s.gp_full_in_stages, m.table_scaling, m.table),
                                  "gcc", tuple(s.gcc_flags))
        if blocks.path is None:
            raise mpc_step.CompileError("the node-wise QP data did not compile")
        outs = [m.g, D.ab, m.b, m.lbx, m.ubx] + ([m._d_sym] if m._d_sym is not None else [])
        self._qp = mpc_step.CasadiEntry(blocks.function, blocks.path, (m.w, m.p), outs)
        self._qp_function = blocks.function       # callable from Python too (tests)
        self._n0 = mpc_step.CasadiEntry(m._node0.function, m._node0.path) if m._node0 is not None else None
        d = self.data = mpc_step.StepData()
        d.N, d.nx, d.nu, d.nd, d.nnz = m.N, NX, NU, ND, 0     # ab is written whole: nothing to scatter
        d.nlin = m.layout.nlin                                  # gp-ref's table columns after g
        d.controller, d.offset_free = mpc_step.CONTROLLER_CODES[m.controller], int(s.offset_free)
        d.dt, d.horizon, d.dev2, d.lead_frac = m.dt, s.horizon, m._dev2, m._lead_frac
        d.thrust_frac_up, d.thrust_frac_down = m._thrust_frac
        d.thrust_max = m._thrust_max
        d.tol2 = s.wind_table_tolerance ** 2
        self._keep = [m._direct, m._d_sym]
        for name, arr in (("rows", m._rows), ("Z", m._wpad), ("Zs", m._Zs), ("dw", D.dw), ("p_xr", m._p_xr),
                          ("p_ur", m._p_ur), ("p_dr", m._p_dr), ("p_wind", m._p_wind), ("p_e", m._p_e),
                          ("x_in", self.x_in), ("accel_in", self.accel), ("out", self.out),
                          ("ab", D.ab), ("gap", D.gap), ("g", D.g), ("lb", D.lb), ("ub", D.ub), ("a", m.a),
                          ("b", m.b), ("a_dest", D.a_dest), ("d_sym", m._d_sym), ("p_lin", m._p_lin)):
            setattr(d, name, None if arr is None else arr.ctypes.data)
        d.qp_data, d.qp_arg, d.qp_res, d.qp_iw, d.qp_w = self._entry(self._qp)
        if self._n0 is not None:
            d.node0, d.n0_arg, d.n0_res, d.n0_iw, d.n0_w = self._entry(self._n0)
        d.rti = D.solve_address
        d.hqp, d.hsol, d.harg, d.hws, d.hfast = D.handles()
        self._ref = C.byref(d)
        self._run, self._finish = lib.quadgp_mpc_step, lib.quadgp_mpc_finish
        self._offset_free = s.offset_free
        self._source = {"nominal": "none", "gp-full": "symbolic", "gp-ref": "reference"}[m.controller]

    @staticmethod
    def _entry(e: "mpc_step.CasadiEntry") -> tuple:
        return (e.address, C.addressof(e.arg), C.addressof(e.res), C.addressof(e.iw), C.addressof(e.w))

    def restart(self, m: "MPC") -> None:
        """A new reference (prepare) or reset: bind the table, forget the previous solution."""
        d = self.data
        d.has_last = 0
        if m.reference is None:
            return
        self._keep[2:] = [m._table, m._node_offsets, m.table_wind]
        d.table, d.node_offsets, d.table_wind = (a.ctypes.data for a in self._keep[2:])
        d.t0, d.inv_dt, d.f_max, d.i_max, d.stride = m._t0, m._inv_dt, m._f_max, m._i_max, m._stride

    def step(self, m: "MPC", x_est, t: float, wind, accel) -> Command:
        t_start = time.perf_counter()
        self.x_in[:] = x_est
        flags = 0
        if wind is None:
            m._p_wind[:] = 0.0
        else:
            m._p_wind[:] = wind
            flags = 1
        if self._offset_free and accel is not None:
            self.accel[:] = accel
            flags |= 2
        code = self._run(self._ref, t, flags)
        if code == mpc_step.NEED_TABLE:
            m._follow_wind(m._p_wind)
            code = self._run(self._ref, t, flags)
        source = self._source
        if code == mpc_step.NEED_PREDICTION:
            m.deviation_steps += 1
            _off_reference(m)
            source = "prediction"
            code = self._finish(self._ref, flags)
        d = self.data
        m.qp_iterations = d.iterations
        if code != mpc_step.QP_DATA_FAILED:
            m.qp_fast.count(bool(d.qp_fast), d.iterations)
        status = _STEP_STATUS.get(code) or f"QP failed: {_hpipm_failure(d.status, d.iterations)[:120]}"
        if code in (mpc_step.QP_FAILED, mpc_step.QP_NON_FINITE, mpc_step.QP_DATA_FAILED):
            m.failures += 1
        m.steps += 1
        o = self.out.copy()                       # one copy; the Command's arrays are views of it
        return Command(t=t, thrust_collective=float(o[0]), body_rates=o[1:4], rotor_thrusts=o[4:4 + NU],
                       ok=code == mpc_step.OK, status=status, solve_time=time.perf_counter() - t_start,
                       d=o[7 + NU:].reshape(m.N, ND), d_source=source, offset=o[4 + NU:7 + NU])


_STEP_STATUS = {mpc_step.OK: "ok", mpc_step.QP_NON_FINITE: "QP returned non-finite values",
                mpc_step.COMMAND_NON_FINITE: "non-finite command",
                mpc_step.QP_DATA_FAILED: "QP data evaluation failed"}


def _whole_horizon(m: MPC):
    """m's whole-horizon QP-data function (offboard.ocp.build_qp_data), named for its controller."""
    s = m.settings
    f, _ = build_qp_data(m.model, m.N, m.dt, np.asarray(s.Q), np.asarray(s.R), np.asarray(s.Q_T),
                         m.residual if m.controller == "gp-full" else None, s.gp_full_in_stages,
                         m.table_scaling, m.table)
    if m.controller == "gp-full":     # its own name: its own compiled library in the cache
        return _renamed(f, "qp_data_gpfull")
    if m.table_scaling is not None or m.layout.lin:
        return _renamed(f, "qp_data_gpref")
    return f


def _python_step(m: MPC) -> str:
    """The Python step's QP data: the whole-horizon function compiled (offboard.ocp.compile_function)
    and bound; on the direct route its Jacobian's nonzeros sized and mapped to HPIPM's blocks."""
    f, D = m.qp_function, m._direct
    if D is not None and m.a.size != f.nnz_out(1):
        m.a = np.zeros(f.nnz_out(1))
        D.map_jacobian(*(np.array(i) for i in f.sparsity_out("a").get_triplet()))
        D.bind(m.a, m.b)
    return _bind_qp(m, compile_function(f, m.settings.compile, tuple(m.settings.gcc_flags)))


def _bind_qp(m: MPC, compiled) -> str:
    """The Python step's QP data: ``compiled`` (offboard.ocp.compile_function of m.qp_function)
    bound to m's arrays once (Function.buffer()); its route ("gcc" or "vm")."""
    m.compiled = compiled
    m._qp_buf, m._qp_run = compiled.function.buffer()
    for i, arr in enumerate((m.w, m.p)):
        m._qp_buf.set_arg(i, memoryview(arr))
    outs = (m.g, m.a, m.b, m.lbx, m.ubx) + ((m._d_sym,) if m._d_sym is not None else ())
    for i, arr in enumerate(outs):
        m._qp_buf.set_res(i, memoryview(arr))
    return compiled.route


def thrust_lead_fractions(params, settings: MPCSettings) -> tuple[float, float]:
    """(rising, falling): where on the plan's thrust profile the collective thrust sent is read,
    in node spacings from node 0's thrust (see _led_thrust). The plan holds u_k over
    [t_k, t_k + dt], so u_0 is the plan's thrust at the interval's middle, dt/2 ahead: the profile
    through the midpoints, read at t + lead, is u_0 + (lead - dt/2)/dt (u_1 - u_0). lead =
    thrust_lead x the motors' time constant (the parameter set's time_constant_up while the
    planned thrust rises, time_constant_down while it falls: what the companion knows of its
    rotors), which a first-order lag of that constant cancels to first order (docs/mpc.md,
    "The thrust sent: thrust_lead")."""
    taus = (params.time_constant_up, params.time_constant_down)
    if settings.thrust_lead * max(taus) > settings.dt:
        raise MPCError(f"thrust_lead {settings.thrust_lead:g} x the motor time constants "
                       f"({taus[0]:g}, {taus[1]:g} s) is beyond the node spacing {settings.dt:g} s")
    return tuple((settings.thrust_lead * tau - 0.5 * settings.dt) / settings.dt for tau in taus)


def _led_thrust(t0: float, t1: float, frac: tuple[float, float], t_max: float) -> float:
    """The collective thrust sent: node 0's planned thrust t0 moved along the line to node 1's t1
    by the rising or falling fraction of thrust_lead_fractions (negative: back towards now), kept
    in the vehicle's [0, t_max]: the line leaves it where the plan's thrust jumps near a bound
    (a negative fraction read from t0 = 0 towards a rising t1), and the vehicle would get the
    clipped value while the filter was told the unclipped one (rotorpy at 12 m/s: -2.2 N sent,
    four filter restarts). NaN stays NaN (the caller's finiteness check)."""
    t = t0 + (frac[0] if t1 > t0 else frac[1]) * (t1 - t0)
    if t < 0.0:
        t = 0.0
    elif t > t_max:
        t = t_max
    return t


def _bind_node0(function, W: np.ndarray, p_wind: np.ndarray, p_dr: np.ndarray):
    """The node-0 residual bound once: it reads [x_0, u_0] of the iterate (contiguous, as the
    compiled step passes Z) and the wind, and writes d_0 into the parameter vector."""
    buf, run = function.buffer()
    buf.set_arg(0, memoryview(W[0, :NX + NU]))
    buf.set_arg(1, memoryview(p_wind))
    buf.set_res(0, memoryview(p_dr[0]))
    return buf, run


def _direct_solver(N: int, H, settings: MPCSettings) -> "DirectHPIPM | None":
    """HPIPM called directly (offboard.hpipm_direct); None, with a warning, if it cannot be
    set up here (no gcc, or a casadi wheel without libhpipm.so): the conic route then runs."""
    try:
        return DirectHPIPM(N, np.asarray(H.nonzeros(), float), None, None,
                           dict(settings.hpipm), tuple(settings.gcc_flags), settings.qp_fast_path)
    except DirectHPIPMError as exc:
        log.warning("direct HPIPM route unavailable (%s): using CasADi's HPIPM conic (slower)", exc)
        return None


def _hpipm_failure(status: int, iterations: int) -> str:
    return f"HPIPM status {status}: {HPIPM_STATUS.get(status, 'unknown')} after {iterations} iterations"


def _bind_conic(m: "MPC") -> None:
    """The CasADi HPIPM conic's arguments bound once (the route without the direct solver)."""
    bind_in = {"h": m.h, "g": m.g, "a": m.a, "lba": m.b, "uba": m.b, "lbx": m.lbx, "ubx": m.ubx}
    names_in, names_out = m.solver.name_in(), m.solver.name_out()
    m._sv_in = [bind_in.get(n, np.zeros(m.solver.nnz_in(n))) for n in names_in]
    m._sv_out = [memoryview(m.dw if n == "x" else np.zeros(m.solver.nnz_out(n))) for n in names_out]
    m._sv_buf, m._sv_run = m.solver.buffer()
    for i, arr in enumerate(m._sv_in):
        m._sv_buf.set_arg(i, memoryview(arr))


def _from_table(p_dr: np.ndarray, p_lin, rows: np.ndarray) -> None:
    """gp-ref on the reference: nodes 1..N-1 take their sampled table rows, g (and with the linear
    table its [J, vb_ref] columns); node 0 stays d_0 (and no linear part)."""
    N = p_dr.shape[0]
    p_dr[1:] = rows[1:N, NX + NU:NX + NU + ND]
    if p_lin is not None:
        p_lin[1:] = rows[1:N, NX + NU + ND:]


def _off_reference(m: "MPC") -> None:
    """gp-ref off the reference: the corrections from the prediction (``_predicted_corrections``),
    and no linear part: that g is already at the predicted state."""
    m._p_dr[1:] = _predicted_corrections(m.residual, m._W, m.N, m._p_wind, m.table_scaling is None)
    if m._p_lin is not None:
        m._p_lin[:] = 0.0


def _predicted_corrections(residual, W: np.ndarray, N: int, wind: np.ndarray, with_thrust: bool) -> np.ndarray:
    """gp-ref off the reference: the table's part at the iterate's (shifted prediction's) nodes
    1..N-1, at their thrusts (``with_thrust``) or without (g: the OCP applies s(sum(u_k)))."""
    Xn = W[1:N, :NX]
    return residual.predict_batch(_rotate_inv_batch(Xn[:, 3:7], Xn[:, 7:10] - wind),
                                  W[1:N, NX:].sum(axis=1) if with_thrust else None)


def _offset(out: np.ndarray, x0: np.ndarray, d0: np.ndarray, accel, on: bool, has_d0: bool) -> None:
    """out = e = accel - R(q_0) d_0: what the estimator sees beyond the controller's own node-0
    correction (zero when offset-free is off, no accel is given, or it is not finite)."""
    if not on or accel is None:
        out[:] = 0.0
        return
    e = np.asarray(accel, dtype=float)
    if has_d0:
        e = e - _rotate_batch(x0[None, 3:7], d0[None])[0]
    out[:] = e if np.all(np.isfinite(e)) else 0.0


def _table_corrections(residual, reference: Reference, wind: np.ndarray, with_thrust: bool,
                       jacobian=None) -> np.ndarray:
    """gp-ref's table: the residual along the reference at the air-relative v_ref - wind, at the
    reference's feed-forward thrust sum(u_ref) (``with_thrust``: a residual that does not factor)
    or without (the GP part g(v) of d = s(T) g(v): the OCP applies each node's s(sum(u_k))).
    ``jacobian`` (``_table_jacobian``; the "linear" and "linear-gaps" tables,
    ``offboard.ocp.table_node``): the columns [g, J, vb_ref], J the diagonal of dg/dv_body at
    vb_ref = R(q_ref)^T (v_ref - wind); else g alone."""
    vb = _rotate_inv_batch(reference.x_ref[:, 3:7], reference.x_ref[:, 7:10] - wind)
    thrust = reference.u_ref.sum(axis=1)
    d = residual.predict_batch(vb, thrust if with_thrust else None)
    if jacobian is not None:
        d = np.hstack([d, np.asarray(jacobian.map(len(vb))(vb.T, thrust[None]).full()).T, vb])
    if not np.all(np.isfinite(d)):
        raise MPCError("the residual model gave non-finite corrections along the reference")
    return d


def _table_jacobian(residual, with_thrust: bool):
    """CasADi function (vb (3), T) -> diag(dg/dvb) (3) of the residual's own symbolic expression
    (the one gp-full flies), at thrust T (``with_thrust``) or without. A GP per axis, g_i(v_i),
    has a diagonal Jacobian: checked on the expression's structure, refused otherwise (the table
    stores the diagonal only)."""
    import casadi as ca
    v, T = ca.SX.sym("vb", 3), ca.SX.sym("T")
    J = ca.jacobian(residual.casadi(v, T if with_thrust else None), v)
    rows, cols = J.sparsity().get_triplet()
    if any(r != c for r, c in zip(rows, cols)):
        raise MPCError("gp_ref_table = 'linear' needs a residual per axis (g_i of v_i alone): "
                       f"{type(residual).__name__}'s Jacobian has off-diagonal entries")
    return ca.Function("table_jacobian", [v, T], [ca.diag(J)], ["vb", "T"], ["J"])


def _node0_function(residual):
    """[x_0, u_0] (13 + 4), wind (3) -> d_0 (3): the residual at the air-relative body velocity of
    the current state and the thrust sum(u_0) of the iterate's node 0, i.e. the previous
    solution's plan for now (the reference's after a restart). Not the node-0 decision variable:
    d_0 stays a parameter, so the measured-state trigger and the QP's node-0 structure stay."""
    import casadi as ca
    xu0, wind = ca.SX.sym("xu0", NX + NU), ca.SX.sym("wind", 3)
    d0 = residual_at(residual, xu0[:NX], wind, xu0[NX:])
    return ca.Function("node0_residual", [xu0, wind], [d0], ["xu0", "wind"], ["d0"])


def _renamed(f, name: str):
    import casadi as ca
    return ca.Function(name, f.sx_in(), f.call(f.sx_in()), f.name_in(), f.name_out())
