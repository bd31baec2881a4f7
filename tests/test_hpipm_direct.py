"""The direct HPIPM route's fast path: the active-set method on the rotor-thrust boxes, on the QPs
of an 11.24 m/s noisy lemniscate (recorded in the harness, replayed through stand-alone solvers):
the KKT point of its working set (a dense numpy KKT solve, to 1e-9), the KKT conditions checked
here independently of the shim, HPIPM's interior point to its tolerance, the fallback."""
import numpy as np
import pytest

from models.dynamics import NU, NX, NominalModel
from models.params import load_params
from offboard.hpipm_direct import DirectHPIPM
from offboard.mpc import MPC, MPCSettings
from offboard.reference.trajectory import lemniscate
from sitl.simulator import Simulator
from tools.harness import fly

P = load_params("hummingbird")
S = NX + NU
FIELDS = ("ab", "gap", "g", "lb", "ub", "dw")


@pytest.fixture(scope="module")
def recorded():
    """The QPs of a nominal flight (seed 1: not the bench's seed 0), the MPC's own solver's data
    after each step, with its working set and whether the fast path solved it."""
    m = MPC(NominalModel(P), MPCSettings.load(), "nominal")
    d, rec = m._direct, []
    step = m.step

    def recording(*args, **kw):
        before = m.qp_fast.fast
        cmd = step(*args, **kw)
        rec.append({**{k: getattr(d, k).copy() for k in FIELDS}, "fast": m.qp_fast.fast > before,
                    "set": d.working_set})
        return cmd
    m.step = recording
    fly(m, lemniscate(P, 11.24, laps_at_peak=0.5), Simulator(P, noise="paper", seed=1), duration=8.0)
    return m.N, d.h[:m.N * S + NX].copy(), rec


def _solver(N, h, fast=True, **kw):
    opts = dict(MPCSettings.load().hpipm)
    if not fast:                     # the interior point to (near) convergence: the reference
        opts.update(mode="balance", iter_max=40, tol_stat=1e-10, tol_eq=1e-10, tol_ineq=1e-10, tol_comp=1e-10)
    return DirectHPIPM(N, h, np.zeros(0, int), np.zeros(0, int), opts, fast_path=fast, **kw)


def _load(s: DirectHPIPM, q: dict) -> None:
    for k in ("ab", "g", "lb", "ub"):
        getattr(s, k)[:] = q[k]
    s.bind(np.zeros(0), -q["gap"])                   # ab given whole: nothing to scatter


def _kkt(N, h, q, fixed):
    """Dense numpy: the QP's minimiser with the inputs of ``fixed`` at their bounds (one KKT
    linear system over the whole w), and the cost's gradient in every input along the dynamics
    (the bound multipliers of the fixed ones)."""
    n = (N + 1) * S
    hh = np.concatenate([h, np.zeros(NU)])
    u_idx = np.array([k * S + NX + np.arange(NU) for k in range(N)])
    rows, rhs = [], []
    for i in list(range(NX)) + list(range(N * S + NX, n)):       # x_0 fixed (dw = 0), the padding
        rows.append(np.eye(n)[i]); rhs.append(0.0)
    n_dyn = len(rows)
    for k in range(N):                                           # x_{k+1} = [A B] z_k + c
        AB = q["ab"][k * NX * S:(k + 1) * NX * S].reshape(S, NX).T
        E = np.zeros((NX, n))
        E[:, k * S:(k + 1) * S] = AB
        E[:, (k + 1) * S:(k + 1) * S + NX] -= np.eye(NX)
        rows += list(E); rhs += list(-q["gap"][k * NX:(k + 1) * NX])
    n_dyn2 = len(rows)
    for k, i in zip(*np.nonzero(fixed)):
        j = u_idx[k, i]
        rows.append(np.eye(n)[j]); rhs.append(q["lb"][j] if fixed[k, i] < 0 else q["ub"][j])
    E = np.array(rows)
    K = np.block([[np.diag(hh), E.T], [E, np.zeros((len(rows), len(rows)))]])
    sol = np.linalg.solve(K, np.concatenate([-q["g"], rhs]))
    w, nu = sol[:n], sol[n:]
    grad = hh * w + q["g"] + E[n_dyn:n_dyn2].T @ nu[n_dyn:n_dyn2]    # without the bounds' rows
    return w, grad[u_idx]


def test_the_fast_path_is_the_kkt_point_of_its_working_set(recorded):
    N, h, rec = recorded
    u_idx = np.array([k * S + NX + np.arange(NU) for k in range(N)])
    fast = [q for q in rec if q["fast"]]
    with_bounds = [q for q in fast if np.any(q["set"])]
    assert len(fast) >= 0.9 * len(rec) and len(with_bounds) >= 20     # bounds active: the test bites
    for q in with_bounds[::3] + [q for q in fast if not np.any(q["set"])][:10]:
        w, gu = _kkt(N, h, q, q["set"])
        scale = max(1.0, np.abs(w).max())
        assert np.abs(q["dw"] - w).max() <= 1e-9 * scale               # the shim: this solve
        u, lo, hi = w[u_idx], q["lb"][u_idx], q["ub"][u_idx]
        free = q["set"] == 0
        assert np.all(u[free] >= lo[free]) and np.all(u[free] <= hi[free])   # primal feasible
        assert np.abs(gu[free]).max() <= 1e-8 * max(1.0, np.abs(gu).max())
        assert np.all(gu[q["set"] < 0] >= -1e-8) and np.all(gu[q["set"] > 0] <= 1e-8)  # multipliers


def test_the_fast_path_agrees_with_the_interior_point(recorded):
    """Replayed in order (so each starts from the previous working set, as in flight): the same
    solution as HPIPM's IPM run to 1e-10 (measured 3.5e-6 at most over the bench's 1500 QPs, the
    IPM's own distance from the optimum), and bit for bit the recorded step's."""
    N, h, rec = recorded
    fast, ipm = _solver(N, h), _solver(N, h, fast=False)
    passes = []
    for q in rec:
        for s in (fast, ipm):
            _load(s, q)
        a, b = fast.solve(), ipm.solve()
        assert b.status == 0 and a.status == 0
        passes.append(a.passes)
        assert np.abs(fast.dw - ipm.dw).max() < 1e-5
        assert np.array_equal(fast.dw, q["dw"])
    assert max(passes) >= 3                                   # the iteration ran, not only pass 1


def test_the_working_set_does_not_change_the_solution(recorded):
    """From every input free or from the flight's set: the same final set, the same bits."""
    N, h, rec = recorded
    s = _solver(N, h)
    for q in [q for q in rec if q["fast"] and np.any(q["set"])][::5]:
        s.clear_working_set()
        _load(s, q)
        r = s.solve()
        assert r.fast and np.array_equal(s.working_set, q["set"]) and np.array_equal(s.dw, q["dw"])


def test_not_settled_in_its_passes_the_interior_point_solves(recorded):
    N, h, rec = recorded
    q = next(q for q in rec if (q["set"] != 0).sum() >= 2)
    short, ipm = _solver(N, h, max_passes=1), _solver(N, h, fast=False)
    for s in (short, ipm):
        _load(s, q)
    a, b = short.solve(), ipm.solve()             # from every input free: one pass cannot settle
    assert not a.fast and a.passes == 0 and a.iterations > 0 and a.status == 0
    assert np.abs(short.dw - ipm.dw).max() < 1e-2 * max(1.0, np.abs(ipm.dw).max())
