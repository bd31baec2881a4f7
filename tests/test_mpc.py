"""The MPC: settings, hover, a position step, failures reported, the three controllers' corrections."""
import math

import numpy as np
import pytest

from models.dynamics import NominalModel
from models.params import load_params
from models.residual import AnalyticDragResidual
from offboard.mpc import MPC, MPCError, MPCSettings
from offboard.reference.trajectory import hover
from sitl.simulator import Simulator
from tools.harness import fly

P = load_params("hummingbird")
MODEL = NominalModel(P)


@pytest.fixture(scope="module")
def nominal():
    return MPC(MODEL, controller="nominal")


def test_settings_file_is_read_and_checked(tmp_path):
    s = MPCSettings.load()
    assert s.nodes == 10 and s.horizon == 1.0 and s.rate == 50.0
    assert len(s.Q) == 13 and len(s.R) == 4
    bad = tmp_path / "bad.toml"
    bad.write_text("[mpc]\nnodes = 10\nQ = [1.0, 2.0]\n")
    with pytest.raises(MPCError, match="Q and Q_T need 13"):
        MPCSettings.load(bad)
    bad.write_text("[mpc]\nnode = 10\n")
    with pytest.raises(MPCError, match="unknown"):
        MPCSettings.load(bad)


def test_rate_lead_picks_the_predicted_rates_ahead(nominal):
    """The body rates sent are the prediction rate_lead ahead: node 1 at lead = dt, linear before."""
    for bad in (0.0, -0.01, 0.2):
        with pytest.raises(MPCError, match="rate_lead"):
            MPCSettings.load(rate_lead=bad)
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    x = ref.x_ref[0].copy()
    x[0] += 0.5                                  # off the reference: the plan has to rotate
    x[10:13] = (0.2, -0.1, 0.05)
    rates = {}
    for lead in (0.1, 0.05, 0.025):
        mpc = MPC(MODEL, settings=MPCSettings.load(rate_lead=lead), controller="nominal")
        mpc.prepare(ref)
        cmd = mpc.step(x, 0.0)
        xs, _ = mpc.predicted()
        assert cmd.ok
        frac = lead / mpc.dt
        assert cmd.body_rates == pytest.approx(xs[0, 10:13] + frac * (xs[1, 10:13] - xs[0, 10:13]), abs=1e-12)
        rates[lead] = cmd.body_rates
    assert np.abs(rates[0.1] - rates[0.025]).max() > 1e-2     # the lead changes what is sent


def test_thrust_lead_sends_the_planned_thrust_a_motor_time_constant_ahead():
    """The collective thrust sent is the plan's thrust profile (u_k at the middle of its interval,
    linear between) read thrust_lead motor time constants ahead: tau_up while the plan's thrust
    rises, tau_down while it falls."""
    for bad in (-0.5, 5.0, float("nan"), "1", True):
        with pytest.raises(MPCError, match="thrust_lead"):
            MPCSettings.load(thrust_lead=bad)
    with pytest.raises(MPCError, match="node spacing"):       # 4 x 25 ms fits 0.1 s, 4 x 25 ms of 0.05 s not
        MPC(MODEL, settings=MPCSettings.load(thrust_lead=4.0, horizon=0.5), controller="nominal")
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    seen = set()
    for z in (1.9, 2.1):                  # below and above the hover point: one plan rises, one falls
        x = ref.x_ref[0].copy()
        x[2] = z
        sent = {}
        for lead in (0.0, 1.0, 2.0):
            mpc = MPC(MODEL, settings=MPCSettings.load(thrust_lead=lead, step="python"), controller="nominal")
            mpc.prepare(ref)
            cmd = mpc.step(x, 0.0)
            _, us = mpc.predicted()
            t0, t1 = us[0].sum(), us[1].sum()
            tau = P.time_constant_up if t1 > t0 else P.time_constant_down
            seen.add(bool(t1 > t0))
            assert cmd.ok
            at = lead * tau - 0.5 * mpc.dt              # from the middle of node 0's interval
            assert cmd.thrust_collective == pytest.approx(t0 + at / mpc.dt * (t1 - t0), abs=1e-12)
            assert cmd.rotor_thrusts.sum() == pytest.approx(t0, abs=1e-12)   # the plan itself is unchanged
            sent[lead] = cmd.thrust_collective
        assert abs(sent[2.0] - sent[0.0]) > 1e-2                         # the lead changes what is sent
    assert seen == {True, False}                                         # both time constants used


def test_the_led_thrust_stays_in_the_vehicles_range_on_both_step_routes():
    """Read back towards now (a negative fraction) from a plan at zero thrust that rises, the line
    goes below 0: the thrust sent is clipped to [0, max collective] in the command itself, so the
    filter is told what the vehicle gets (the SITL refuses thrust outside 0..1)."""
    from offboard.mpc import _led_thrust
    assert _led_thrust(0.0, 5.0, (-0.45, -0.25), 50.0) == 0.0            # unclipped: -2.25
    assert _led_thrust(50.0, 40.0, (-0.45, -0.25), 50.0) == 50.0         # unclipped: 52.5
    assert _led_thrust(2.0, 4.0, (-0.25, 0.0), 50.0) == 1.5              # inside: the line
    assert math.isnan(_led_thrust(float("nan"), 1.0, (-0.45, -0.25), 50.0))
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    x = ref.x_ref[0].copy()
    x[2], x[9] = 2.05, 1.0                # 5 cm above and climbing at 1 m/s: the plan cuts the rotors, then rises
    sent = {}
    for route in ("python", "compiled"):
        mpc = MPC(MODEL, settings=MPCSettings.load(step=route), controller="nominal")
        mpc.prepare(ref)
        cmd = mpc.step(x, 0.0)
        _, us = mpc.predicted()
        assert cmd.ok and us[0].sum() < 1e-6 < us[1].sum()   # the case: node 0 at zero, node 1 above
        sent[route] = cmd.thrust_collective
    assert sent == {"python": 0.0, "compiled": 0.0}


def test_gp_controllers_need_a_residual():
    with pytest.raises(MPCError, match="residual"):
        MPC(MODEL, controller="gp-ref")
    with pytest.raises(MPCError, match="unknown controller"):
        MPC(MODEL, controller="gp")


def test_at_the_reference_the_command_is_the_reference(nominal):
    ref = hover(P, (1.0, -2.0, 3.0), 3.0)
    nominal.prepare(ref)
    cmd = nominal.step(ref.x_ref[0], 0.0)
    assert cmd.ok and cmd.status == "ok"
    assert cmd.rotor_thrusts == pytest.approx(np.full(4, P.hover_thrust), abs=1e-6)
    assert cmd.thrust_collective == pytest.approx(P.mass * P.gravity, abs=1e-5)
    assert np.abs(cmd.body_rates).max() < 1e-6


def test_mpc_holds_hover_on_the_truth_simulator(nominal):
    ref = hover(P, (0.0, 0.0, 2.0), 4.0)
    r = fly(nominal, ref, Simulator(P, noise="off"))
    assert r.failures == 0 and r.finite
    # rotor drag is unmodelled but zero at rest: the vehicle must stay put
    assert r.max_error < 0.01


def test_position_step_settles(nominal):
    ref = hover(P, (0.0, 0.0, 2.0), 4.0)
    x0 = ref.x_ref[0].copy()
    x0[0:3] += [1.0, -0.5, 0.3]                    # a 1.2 m step
    r = fly(nominal, ref, Simulator(P, noise="off"), x0=x0)
    assert r.failures == 0 and r.finite
    err = r.position_error
    assert err[0] == pytest.approx(np.linalg.norm([1.0, -0.5, 0.3]), rel=1e-6)
    settled = r.t >= 2.5
    assert err[settled].max() < 0.03               # within 3 cm after 2.5 s
    assert np.abs(r.x_true[settled, 7:10]).max() < 0.05
    assert r.rotors.min() >= -1e-9 and r.rotors.max() <= P.max_thrust + 1e-9   # input bounds held


def test_noisy_hover_stays_close(nominal):
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    r = fly(nominal, ref, Simulator(P, noise="paper", seed=3))
    assert r.failures == 0 and r.finite
    assert r.rms_error < 0.05


def test_failed_qp_is_reported_not_hidden(nominal):
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    nominal.prepare(ref)
    x = ref.x_ref[0].copy()
    x[7] = np.nan                                  # a broken estimate
    cmd = nominal.step(x, 0.0)
    assert not cmd.ok
    assert cmd.status != "ok"
    assert nominal.failures == 1
    # and it recovers on the next good estimate
    cmd = nominal.step(ref.x_ref[0], 0.02)
    assert cmd.ok and np.all(np.isfinite(cmd.rotor_thrusts))


def test_gp_ref_corrections_come_from_the_table_and_fall_back_off_reference():
    res = AnalyticDragResidual(P)
    mpc = MPC(MODEL, controller="gp-ref", residual=res)
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    mpc.prepare(ref)
    x = ref.x_ref[0].copy()
    x[7:10] = [2.0, 0.0, 0.0]                      # moving at 2 m/s through the hover point
    cmd = mpc.step(x, 0.0)
    assert cmd.ok and cmd.d_source == "reference"
    assert cmd.d[0] == pytest.approx(res.predict(np.array([2.0, 0.0, 0.0])))
    assert np.allclose(cmd.d[1:], 0.0)            # the reference is at rest: no drag along it
    assert mpc.deviation_steps == 0
    # d_0 is the residual at the body-frame velocity: tilted, the world velocity is rotated
    from models.quaternion import from_euler, rotate_inv
    xt = x.copy()
    xt[3:7] = from_euler(0.3, -0.2, 0.7)
    cmd = mpc.step(xt, 0.0)
    assert cmd.d[0] == pytest.approx(res.predict(rotate_inv(xt[3:7], xt[7:10])), abs=1e-12)
    assert abs(rotate_inv(xt[3:7], xt[7:10])[0] - 2.0) > 0.1     # the rotation matters here
    x[0] += 2 * mpc.settings.gp_ref_deviation      # far off the reference
    cmd = mpc.step(x, 0.02)
    assert cmd.ok and cmd.d_source == "prediction"
    assert mpc.deviation_steps == 1
    assert np.abs(cmd.d[1:]).max() > 0             # the predicted trajectory still moves


def test_vm_route_gives_the_same_command():
    s = MPCSettings.load(compile="vm")
    vm, gcc = MPC(MODEL, s), MPC(MODEL)
    assert vm.route == "vm"
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    x = ref.x_ref[0].copy()
    x[0:3] += [0.3, 0.2, -0.1]
    for m in (vm, gcc):
        m.prepare(ref)
    a, b = vm.step(x, 0.0), gcc.step(x, 0.0)
    assert a.rotor_thrusts == pytest.approx(b.rotor_thrusts, abs=1e-9)


def test_gp_ref_falls_back_while_off_the_reference_and_returns():
    """Start 1.5 m off a moving reference: the prediction-based corrections are used until the
    vehicle is back within gp_ref_deviation, then the precomputed table again."""
    from offboard.reference.trajectory import lemniscate
    mpc = MPC(MODEL, controller="gp-ref", residual=AnalyticDragResidual(P))
    ref = lemniscate(P, 5.0)
    x0 = ref.x_ref[0].copy()
    x0[0:3] += [1.0, -1.0, 0.5]
    r = fly(mpc, ref, Simulator(P, noise="off"), x0=x0, duration=6.0)
    assert r.failures == 0 and r.finite
    src = np.array(r.d_source)
    assert src[0] == "prediction" and src[-1] == "reference"
    assert 0 < r.deviation_steps == np.count_nonzero(src == "prediction") < src.size
    back = np.argmax(src == "reference")
    assert np.all(src[back:] == "reference")       # once back, it stays on the table
    assert r.position_error[back] <= mpc.settings.gp_ref_deviation


def test_every_step_solves_its_own_qp(nominal):
    """Guards the buffer workaround (casadi 3.8.2's HPIPM conic re-binds its results): the step
    taken equals an independent solver's solution of the same QP data, step after step."""
    import casadi as ca
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    nominal.prepare(ref)
    f = nominal.qp_function
    A_sp = f.sparsity_out("a")
    check = ca.conic("check", "qrqp", {"h": ca.Sparsity.diag(nominal.layout.nw), "a": A_sp},
                     {"print_iter": False, "print_header": False})
    x = ref.x_ref[0].copy()
    previous = None
    for k, offset in enumerate([0.4, -0.3, 0.2]):
        x[0] = offset
        nominal.step(x, 0.02 * k)
        w_before = nominal.w - nominal.dw
        g, a, b, lbx, ubx = f(w_before, nominal.p)
        sol = check(h=ca.DM(ca.Sparsity.diag(nominal.layout.nw), nominal.h), g=g, a=a, lba=b, uba=b, lbx=lbx, ubx=ubx)
        ref_dw = np.array(sol["x"]).ravel()
        # HPIPM stops at residuals of 1e-6 (an interior point, +-1e8 state bounds): ~1e-4 agreement
        assert np.abs(ref_dw - nominal.dw).max() < 1e-3 * max(1.0, np.abs(ref_dw).max())
        if previous is not None:                   # a stale result would repeat the last step
            assert np.abs(nominal.dw - previous).max() > 0.05
        previous = nominal.dw.copy()


_SCALED = []


def scaled_gp():
    """A small rotor-speed scaled GP (models.gp, output_scaling "rotor_speed") of the drag law
    times s(T), trained once here: the residual that needs each node's thrust."""
    if not _SCALED:
        import torch
        from models.gp import FitSettings, rotor_speed_factor, train_gp_residual
        torch.set_num_threads(1)
        rng = np.random.default_rng(5)
        v = rng.uniform(-10.0, 10.0, (2000, 3))
        T = rng.uniform(0.3, 2.0, 2000) * P.mass * P.gravity
        scale = (P.mass * P.gravity, P.max_collective_thrust)
        a = AnalyticDragResidual(P).predict_batch(v) * rotor_speed_factor(T, *scale)[:, None]
        _SCALED.append(train_gp_residual(v, a + 0.05 * rng.standard_normal(v.shape),
                                         FitSettings(n_dense=100, restarts=1, max_iter=60),
                                         thrust=T, thrust_scale=scale))
    return _SCALED[0]


def test_scaled_residual_takes_each_nodes_thrust():
    """docs/mpc.md: d_0 at the iterate's node-0 thrust; d_1.. at each node's thrust decision
    variable: gp-full's GP inside the dynamics, gp-ref's table of the GP part g(v_ref) times
    s(sum(u_k)) inside the dynamics (the QP's input Jacobian has it)."""
    from offboard.mpc import _rotate_inv_batch
    from offboard.reference.trajectory import lemniscate
    res = scaled_gp()
    ref = lemniscate(P, 8.0, laps_at_peak=0.5)
    body = lambda X: _rotate_inv_batch(X[:, 3:7], X[:, 7:10])     # noqa: E731
    gr = MPC(MODEL, MPCSettings.load(gp_ref_table="value"), controller="gp-ref", residual=res)
    gr.prepare(ref)
    assert np.abs(gr.d_table - res.predict_batch(body(ref.x_ref))).max() < 1e-12    # g, no thrust
    fu = MPC(MODEL, controller="gp-full", residual=res)
    fu.prepare(ref)
    nominal = MPC(MODEL, MPCSettings.load(step="python"), controller="nominal")
    nominal.prepare(ref)
    for m in (gr, fu):
        for k in range(3):
            t = 2.0 + 0.02 * k
            x = ref.states_at(np.array([t]))[0] + np.r_[0.05, 0.0, 0.0, np.zeros(7), 0.1, 0.0, 0.0]
            cmd = m.step(x, t)
            assert cmd.ok
            w_it = m.w - m.dw
            W = w_it[:(13 + 4) * m.N].reshape(m.N, 17)     # the iterate the QP was built at
            T = W[1:, 13:].sum(axis=1)
            assert cmd.d[0] == pytest.approx(res.predict(body(W[:1, :13])[0], W[0, 13:].sum()), abs=1e-12)
            if m is fu:
                assert np.abs(cmd.d[1:] - res.predict_batch(body(W[1:, :13]), T)).max() < 1e-9
                continue
            tk = t + m.dt * np.arange(1, m.N)
            g = np.stack([np.interp(tk, ref.t, gr.d_table[:, i]) for i in range(3)], axis=1)
            assert np.abs(cmd.d[1:] - res.scale(T)[:, None] * g).max() < 1e-9
            assert np.abs(res.scale(T) - 1.0).max() > 0.05          # the thrust matters here
            # the QP: nominal's with d_k = s(T_k) g_k as parameters has the same state Jacobian;
            # gp-ref's input Jacobian adds d's dependence on u_k
            p = m.p.copy()
            o_d = 13 * (m.N + 1) + 4 * m.N
            p[o_d + 3:o_d + 3 * m.N] = cmd.d[1:].ravel()
            a_ref = np.array(m.qp_function(w_it, m.p)[1].full())
            a_nom = np.array(nominal.qp_function(w_it, p)[1].full())
            xcols = np.ravel(nominal.layout.x_idx())
            ucols = np.ravel(nominal.layout.u_idx()[1:])
            assert np.abs(a_ref[:, xcols] - a_nom[:, xcols]).max() < 1e-12
            assert np.abs(a_ref[:, ucols] - a_nom[:, ucols]).max() > 1e-4


def test_linear_table_is_the_gp_linearised_around_the_reference():
    """gp_ref_table = "linear": each table row holds g, J = diag(dg/dv_body) (checked against
    finite differences of the numpy evaluator) and vb_ref; node k's correction is
    s(T_k) (g_k + J_k (vb_k - vb_ref,k)) at the iterate's own body velocity, and the QP's state
    Jacobian has it (the value table's has not)."""
    from offboard.mpc import _rotate_inv_batch
    from offboard.reference.trajectory import lemniscate
    res = scaled_gp()
    ref = lemniscate(P, 8.0, laps_at_peak=0.5)
    body = lambda X: _rotate_inv_batch(X[:, 3:7], X[:, 7:10])     # noqa: E731
    lin = MPC(MODEL, MPCSettings.load(gp_ref_table="linear"), controller="gp-ref", residual=res)
    val = MPC(MODEL, MPCSettings.load(gp_ref_table="value"), controller="gp-ref", residual=res)
    for m in (lin, val):
        m.prepare(ref)
    tab, off = lin.d_table, 0.0
    vb = body(ref.x_ref)
    assert tab.shape == (ref.t.size, 9) and np.abs(tab[:, 6:] - vb).max() < 1e-12
    assert np.abs(tab[:, :3] - val.d_table).max() < 1e-12
    h = 1e-5
    fd = np.stack([(res.predict_batch(vb + h * e) - res.predict_batch(vb - h * e))[:, i] / (2 * h)
                   for i, e in enumerate(np.eye(3))], axis=1)
    assert np.abs(tab[:, 3:6] - fd).max() < 1e-6 and np.abs(fd).max() > 0.1
    for e in np.eye(3):                       # the off-diagonal derivatives are zero: J is diagonal
        cross = (res.predict_batch(vb + h * e) - res.predict_batch(vb - h * e)) * (1 - e)
        assert np.abs(cross).max() == 0.0
    for k in range(3):
        t = 2.0 + 0.02 * k
        x = ref.states_at(np.array([t]))[0] + np.r_[0.05, 0.0, 0.0, np.zeros(7), 0.4, -0.2, 0.0]
        cmd = lin.step(x, t)
        assert cmd.ok and cmd.d_source == "reference"
        w_it = lin.w - lin.dw
        W = w_it[:(13 + 4) * lin.N].reshape(lin.N, 17)
        T = W[1:, 13:].sum(axis=1)
        tk = t + lin.dt * np.arange(1, lin.N)
        row = np.stack([np.interp(tk, ref.t, tab[:, i]) for i in range(9)], axis=1)
        expect = res.scale(T)[:, None] * (row[:, :3] + row[:, 3:6] * (body(W[1:, :13]) - row[:, 6:]))
        assert np.abs(cmd.d[1:] - expect).max() < 1e-9
        off = max(off, np.abs(body(W[1:, :13]) - row[:, 6:]).max())
    assert off > 0.05                         # after the first step the plan is off vb_ref: J matters
    x = ref.states_at(np.array([3.0]))[0]
    lin.reset(), val.reset()
    lin.step(x, 3.0), val.step(x, 3.0)
    w_it, p_val = lin.w - lin.dw, val.p.copy()
    a_lin = np.array(lin.qp_function(w_it, lin.p)[1].full())
    a_val = np.array(val.qp_function(w_it, p_val)[1].full())
    vcols = np.ravel(lin.layout.x_idx()[1:lin.N, 7:10])
    assert np.abs(a_lin[:, vcols] - a_val[:, vcols]).max() > 1e-3       # dd/dv enters the QP


def test_linear_gaps_table_is_the_linear_tables_dynamics_with_the_value_tables_jacobian():
    """gp_ref_table = "linear-gaps": the linear table's columns, gaps and corrections (the
    prediction: its x_{k+1}) and the value table's constraint Jacobian, on both QP data functions
    (the Python step's whole-horizon one and the compiled step's node-wise blocks)."""
    from offboard.reference.trajectory import lemniscate
    res = scaled_gp()
    ref = lemniscate(P, 8.0, laps_at_peak=0.5)
    mk = lambda table: MPC(MODEL, MPCSettings.load(gp_ref_table=table), controller="gp-ref", residual=res)  # noqa: E731
    gaps, lin, val = mk("linear-gaps"), mk("linear"), mk("value")
    for m in (gaps, lin, val):
        m.prepare(ref)
    assert np.array_equal(gaps.d_table, lin.d_table)
    x = ref.states_at(np.array([2.0]))[0] + np.r_[0.05, 0.0, 0.0, np.zeros(7), 0.4, -0.2, 0.0]
    for t in (2.0, 2.02):
        cmd = gaps.step(x, t)
        assert cmd.ok and cmd.d_source == "reference"
    w_it, p = gaps.w - gaps.dw, gaps.p.copy()
    o = gaps.layout.o_lin
    p_val = np.concatenate([p[:o], p[o + 6 * gaps.N:]])        # the value table's layout: no [J, vb_ref]
    for name in ("whole horizon", "blocks"):
        if name == "whole horizon":
            fg, fl, fv = (m.qp_function for m in (gaps, lin, val))
        else:
            fg, fl, fv = (m._cstep._qp_function for m in (gaps, lin, val))
        og, ol, ov = ([np.array(o.full()) for o in f(w_it, q)] for f, q in ((fg, p), (fl, p), (fv, p_val)))
        diff = lambda a, b: np.abs(np.subtract(a, b, out=np.zeros_like(a), where=a != b)).max()  # noqa: E731 (infs)
        for i in (0, 2, 3, 4, 5):                              # g, b, bounds, d: the linear table's
            assert diff(og[i], ol[i]) < 1e-12
        assert diff(og[2], ov[2]) > 1e-4                       # the gaps are not the value table's
        assert diff(og[1], ov[1]) < 1e-12                      # its Jacobian is
        assert diff(og[1], ol[1]) > 1e-4


def test_linear_table_needs_a_per_axis_residual():
    class Coupled(AnalyticDragResidual):
        def casadi(self, v_body, thrust=None):
            return super().casadi(v_body, thrust) + 0.1 * v_body[[1, 0, 2]]
    with pytest.raises(MPCError, match="per axis"):
        MPC(MODEL, MPCSettings.load(gp_ref_table="linear"), controller="gp-ref", residual=Coupled(P))
    with pytest.raises(MPCError, match="gp_ref_table"):
        MPCSettings.load(gp_ref_table="quadratic")


def test_gp_full_reports_the_residual_its_dynamics_used():
    """gp-full's corrections come out of the compiled QP data (no batched GP call after the
    solve): d_0 at the estimate, d_1.. the residual at the nodes of the iterate the QP was built at."""
    from offboard.mpc import _rotate_inv_batch
    res = AnalyticDragResidual(P)
    mpc = MPC(MODEL, controller="gp-full", residual=res)
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    mpc.prepare(ref)
    x = ref.x_ref[0].copy()
    x[7:10] = [3.0, -1.0, 0.5]
    for k in range(3):
        cmd = mpc.step(x, 0.02 * k)
        assert cmd.ok and cmd.d_source == "symbolic"
        w_before = mpc.w - mpc.dw
        Xn = w_before[:(13 + 4) * mpc.N].reshape(mpc.N, 17)[1:, :13]
        expected = res.predict_batch(_rotate_inv_batch(Xn[:, 3:7], Xn[:, 7:10]))
        assert cmd.d[0] == pytest.approx(res.predict(np.array([3.0, -1.0, 0.5])))
        assert np.abs(cmd.d[1:] - expected).max() < 1e-9
    # from the second step on the iterate is the shifted solution, which moves: real drag reported
    assert np.abs(cmd.d[1:]).max() > 0.1


def test_direct_and_conic_hpipm_routes_agree():
    """The default direct HPIPM route and CasADi's HPIPM conic solve the same QPs."""
    conic = MPC(MODEL, MPCSettings.load(qp_solver="casadi", hpipm={"mode": "speed_abs", "mu0": 0.1, "iter_max": 50}))
    direct = MPC(MODEL)
    assert (direct.qp_route, conic.qp_route) == ("hpipm-direct", "casadi-conic")
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    x = ref.x_ref[0].copy()
    x[0:3] += [0.8, -0.4, 0.3]
    x[7:10] = [1.0, 0.5, -0.2]
    for m in (conic, direct):
        m.prepare(ref)
    for k in range(3):
        a, b = conic.step(x, 0.02 * k), direct.step(x, 0.02 * k)
        assert a.ok and b.ok
        # both interior points stop at ~1e-8 complementarity: ~1e-3 N agreement on the rotors
        assert a.rotor_thrusts == pytest.approx(b.rotor_thrusts, abs=1e-2)
        assert np.abs(conic.dw - direct.dw).max() < 1e-2 * max(1.0, np.abs(conic.dw).max())
    assert 0 < direct.qp_iterations < 50


# --- wind and the offset-free correction (#14 item 6) ----------------------------------------

def test_offset_free_holds_the_unexplained_acceleration_over_the_horizon():
    """A constant world acceleration e given as ``accel`` moves the plan as a disturbance would:
    the hover thrust tilts against it; off (the default), it is ignored; gp controllers get only
    what their own node-0 correction does not predict (never GP + b twice)."""
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    x = ref.x_ref[0].copy()
    accel = np.array([0.8, 0.0, 0.0])
    for bad in ("yes", 1):
        with pytest.raises(MPCError, match="offset_free"):
            MPCSettings.load(offset_free=bad)
    off = MPC(MODEL, controller="nominal")
    off.prepare(ref)
    c_off = off.step(x, 0.0, accel=accel)
    assert not MPCSettings.load().offset_free and np.all(c_off.offset == 0.0)
    on = MPC(MODEL, settings=MPCSettings.load(offset_free=True), controller="nominal")
    on.prepare(ref)
    c_on = on.step(x, 0.0, accel=accel)
    assert c_on.offset == pytest.approx(accel)
    xs, _ = on.predicted()
    assert xs[-1, 0] < xs[0, 0] + 0.2          # it holds position against the push ...
    assert c_on.body_rates[1] < -0.05          # ... by tilting its thrust towards -x (nose up: a negative rate about FLU y)
    res = AnalyticDragResidual(P)
    gp = MPC(MODEL, settings=MPCSettings.load(offset_free=True), controller="gp-ref", residual=res)
    gp.prepare(ref)
    x_move = x.copy()
    x_move[7] = 2.0                            # moving at 2 m/s: the residual predicts -0.41 m/s^2 along x
    c = gp.step(x_move, 0.0, accel=accel)
    d0 = res.predict(x_move[7:10])
    assert c.d[0] == pytest.approx(d0, abs=1e-9)
    assert c.offset == pytest.approx(accel - d0, abs=1e-9)    # node 0 total = the filter's accel


def test_residuals_take_the_air_relative_velocity():
    """Node 0, gp-full's in-horizon residual and the gp-ref table see R^T (v - wind)."""
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    res = AnalyticDragResidual(P)
    x = ref.x_ref[0].copy()
    wind = np.array([3.0, -1.0, 0.0])
    for controller in ("gp-ref", "gp-full"):
        m = MPC(MODEL, controller=controller, residual=res)
        m.prepare(ref)
        c = m.step(x, 0.0, wind=wind)
        assert c.d[0] == pytest.approx(res.predict(-wind), abs=1e-9)
        assert c.d[1, 0] > 0.4                    # the in-horizon corrections feel the wind too
    gr = MPC(MODEL, controller="gp-ref", residual=res)
    gr.prepare(ref, wind=wind)                    # a wind known before flight: the table has it
    assert gr.d_table[0, :3] == pytest.approx(res.predict(-wind), abs=1e-9)     # g (then J, vb_ref)
    gr.step(x, 0.0, wind=wind + [0.3, 0.0, 0.0])  # within the tolerance: the same table
    assert gr.table_rebuilds == 0
    gr.step(x, 0.02, wind=wind + [1.0, 0.0, 0.0])  # further: rebuilt once for the new wind
    assert gr.table_rebuilds == 1 and gr.table_wind == pytest.approx(wind + [1.0, 0.0, 0.0])
    assert gr.d_table[0, :3] == pytest.approx(res.predict(-(wind + [1.0, 0.0, 0.0])), abs=1e-9)


# --- the compiled step (issue #15 item 4) ------------------------------------------------------

def _replay_inputs(n_steps: int = 300):
    """The estimates and times of a closed-loop 8 m/s lemniscate flown with the Python step, then
    disturbed so that every branch of the step runs: a wind ramp (gp-ref table rebuilds), an
    offset-free acceleration (one NaN), 0.8 m off the reference (gp-ref's corrections from the
    prediction), a broken estimate (a failed QP), a time jump back (no shift), the reference's end."""
    from offboard.reference.trajectory import lemniscate
    ref = lemniscate(P, 8.0, laps_at_peak=0.5)
    mpc = MPC(MODEL, MPCSettings.load(step="python"), "nominal")
    seen = []
    step = mpc.step
    mpc.step = lambda x, t, wind=None, accel=None: seen.append((np.array(x), t)) or step(x, t, wind, accel)
    fly(mpc, ref, Simulator(P, noise="paper", seed=1), duration=n_steps / 50.0)
    rng = np.random.default_rng(0)
    inputs = []
    for k, (x, t) in enumerate(seen):
        wind = np.array([3.0 * k / len(seen), -1.0, 0.0]) if k % 3 else None
        accel = rng.normal(0.0, 0.5, 3) if k % 2 else None
        if k == 41:
            accel = np.array([np.nan, 0.0, 0.0])
        if 100 <= k < 115:
            x = x + np.r_[0.8, 0.0, 0.0, np.zeros(10)]
        if k == 150:
            x = np.full(13, np.nan)
        if k == 200:
            t = t - 0.5
        inputs.append((x, t, wind, accel))
    for j in range(30):                            # the last 0.3 s and past it: the samples are held
        t = ref.duration - 0.3 + 0.02 * j
        inputs.append((ref.states_at(np.array([t]))[0] + rng.normal(0.0, 0.01, 13), t, None, None))
    return ref, inputs


def test_compiled_step_gives_the_python_steps_commands():
    """The compiled step (offboard.mpc_step) and the Python step replay the same inputs to the same
    commands (1e-9; measured ~1e-13: only the shift's two products are summed in another order)."""
    ref, inputs = _replay_inputs()
    analytic = AnalyticDragResidual(P)
    cases = [("nominal", None, "value"), ("gp-full", analytic, "value"), ("gp-ref", analytic, "value"),
             ("gp-full", scaled_gp(), "value"), ("gp-ref", scaled_gp(), "value"),   # s(T) at each node's thrust
             ("gp-ref", analytic, "linear"), ("gp-ref", scaled_gp(), "linear"),     # the linear table
             ("gp-ref", analytic, "linear-gaps"), ("gp-ref", scaled_gp(), "linear-gaps")]
    for controller, res, table in cases:
        pair = [MPC(MODEL, MPCSettings.load(step=s, offset_free=True, gp_ref_table=table), controller, res)
                for s in ("python", "compiled")]
        assert [m.step_route for m in pair] == ["python", "compiled"]
        for m in pair:
            m.prepare(ref)
        sources, offsets = set(), 0
        for x, t, wind, accel in inputs:
            a, b = (m.step(x, t, wind, accel) for m in pair)
            assert (a.ok, a.status, a.d_source) == (b.ok, b.status, b.d_source)
            sources.add(a.d_source)
            offsets += bool(np.any(a.offset != 0.0))
            for u, v in ((a.rotor_thrusts, b.rotor_thrusts), (a.body_rates, b.body_rates), (a.d, b.d),
                         (a.offset, b.offset), (a.thrust_collective, b.thrust_collective), (pair[0].w, pair[1].w)):
                assert np.allclose(u, v, rtol=0.0, atol=1e-9, equal_nan=True)
            assert pair[0].qp_iterations == pair[1].qp_iterations
        counters = [(m.steps, m.failures, m.deviation_steps, m.table_rebuilds) for m in pair]
        assert counters[0] == counters[1]
        assert counters[0][1] >= 1                                   # the broken estimate failed
        if controller == "gp-ref":
            assert sources == {"reference", "prediction"} and counters[0][2] >= 15 and counters[0][3] >= 3
        assert offsets > 100                                         # the offset was in use


def test_step_route_is_a_setting(caplog):
    assert MPCSettings.load().step == "compiled" and MPC(MODEL).step_route == "compiled"
    with pytest.raises(MPCError, match="step must be"):
        MPCSettings.load(step="c")
    conic = MPC(MODEL, MPCSettings.load(qp_solver="casadi"))     # the compiled step needs the direct QP
    assert conic.step_route == "python"
    assert "compiled MPC step unavailable" in caplog.text         # said, not silent
    # the whole-horizon QP data are compiled for the Python step only (gp-full's took gcc 85 s)
    assert MPC(MODEL).compiled is None and (conic.compiled.route, conic.route) == ("gcc", "gcc")


def test_the_compiled_step_builds_no_whole_horizon_qp_data():
    """The whole-horizon SX function is the Python step's only (built on first use: ~0.5 s of
    gp-ref's build); the buffers sized without it match it when it is built."""
    analytic = AnalyticDragResidual(P)
    for controller, res in (("nominal", None), ("gp-full", analytic), ("gp-ref", analytic)):
        m = MPC(MODEL, MPCSettings.load(), controller, res)
        assert m.step_route == "compiled" and m._qp_function is None and m.a.size == 0
        f = m.qp_function                                   # built now, for a caller that asks
        assert (f.n_out() > 5) == (m._d_sym is not None) == (controller != "nominal")
        assert m.qp_function is f


def test_qp_fast_path_is_the_bounded_optimum_and_counted():
    """The fast path (the shim's active-set Riccati) solves the QP where it settles on a working
    set whose KKT conditions hold, with no bound active (near) or some (mid: fixed at their
    bounds), and there it is the bounded QP's optimum: the IPM's solution of the same QP agrees
    to the IPM's tolerance. Where it does not settle in its passes (far: most rotors saturated)
    the IPM runs, and both are counted. tests/test_hpipm_direct.py checks it on flown QPs."""
    ref = hover(P, (0.0, 0.0, 2.0), 3.0)
    pair = [MPC(MODEL, MPCSettings.load(qp_fast_path=f)) for f in (True, False)]
    for m in pair:
        m.prepare(ref)
    u = np.array([k * 17 + 13 + np.arange(4) for k in range(pair[1].N)]).ravel()
    for scale, expect_fast, bounds in ((0.02, True, False), (0.25, True, True), (1.0, False, True)):
        x = ref.x_ref[0].copy()
        x[0:3] += scale * np.array([3.0, -2.0, 2.5])             # far: saturates rotors
        for m in pair:
            m.reset()
            m._direct.clear_working_set()
            m.prepare(ref)
        a, b = (m.step(x, 0.0) for m in pair)
        assert a.ok and b.ok
        assert pair[0].qp_fast.fast == int(expect_fast) and pair[0].qp_fast.solves == 1
        assert pair[1].qp_fast.fast == 0 and pair[1].qp_iterations > 0
        assert (pair[0].qp_iterations == 0) == expect_fast
        if expect_fast:                                      # the set it settled on
            assert np.any(pair[0]._direct.working_set) == bounds
        lo, hi = pair[0].lbx, pair[0].ubx
        assert np.all(pair[0].dw >= lo - 1e-12) and np.all(pair[0].dw <= hi + 1e-12)
        assert np.abs(pair[0].dw - pair[1].dw).max() < 1e-2 * max(1.0, np.abs(pair[1].dw).max())
        # the IPM's solution: a rotor bound active where one is, none where none is
        slack = min((pair[1].dw[u] - pair[1].lbx[u]).min(), (pair[1].ubx[u] - pair[1].dw[u]).min())
        assert (slack > 1e-3) == (not bounds)


def test_gp_full_compiles_once_per_model_shape():
    """gp-full's residual numbers are inputs of its QP data (the end of p), not constants in its C:
    two models of one shape share one function (one cache entry, no gcc for a new GP), and each
    MPC's p carries its own model's numbers."""
    from offboard.ocp import build_qp_blocks, residual_numbers
    s = MPCSettings.load()
    a, b = AnalyticDragResidual(P), AnalyticDragResidual(P)
    b.linear, b.quadratic = 2.0 * a.linear + 0.1, a.quadratic + 0.01
    fa, fb = (build_qp_blocks(MODEL, s.nodes, s.dt, np.asarray(s.Q), np.asarray(s.R), np.asarray(s.Q_T), r)
              for r in (a, b))
    assert fa.serialize() == fb.serialize()
    ma, mb = (MPC(MODEL, s, "gp-full", r) for r in (a, b))
    L = ma.layout
    assert L.ntheta == residual_numbers(a).size == 6
    assert np.array_equal(ma.p[L.o_theta:], residual_numbers(a)) and np.array_equal(mb.p[L.o_theta:], residual_numbers(b))
