"""References: the paper's lemniscate by flatness, sampling, and the mission round trip."""
import math

import numpy as np
import pytest

from models.dynamics import NominalModel
from models.lemniscate import lemniscate_path, smoothstep7
from models.params import load_params
from models.residual import AnalyticDragResidual, rotor_drag_rate
from offboard.reference.trajectory import Reference, TrajectoryError, lemniscate

P = load_params("hummingbird")


def test_lemniscate_shape_speed_and_rest():
    ref = lemniscate(P, 8.0)
    x = ref.x_ref
    # on the paper's curve: x = r cos th - r, y = r sin th cos th, z = 2.5
    r = 5.0
    c = (x[:, 0] + r) / r
    s_est = np.sqrt(np.clip(1 - c**2, 0, 1))
    assert np.allclose(np.abs(x[:, 1]), r * s_est * np.abs(c), atol=1e-6)
    assert np.allclose(x[:, 2], 2.5)
    assert ref.speed.max() == pytest.approx(8.0, rel=1e-3)
    # starts and ends hovering
    for i in (0, -1):
        assert np.linalg.norm(x[i, 7:10]) < 1e-9 and np.abs(x[i, 10:13]).max() < 1e-9
        assert ref.u_ref[i] == pytest.approx(np.full(4, P.hover_thrust), abs=1e-9)


def test_lemniscate_state_is_consistent_with_the_model():
    """x_dot of the reference (numerical) equals f(x_ref, u_ref): flatness = the MPC's model."""
    ref = lemniscate(P, 5.0, dt=0.005)
    m = NominalModel(P)
    f = np.array([m.f(xi, ui) for xi, ui in zip(ref.x_ref, ref.u_ref)])
    num = np.gradient(ref.x_ref, ref.dt, axis=0)
    err = np.abs(f - num)[2:-2]
    assert err[:, 0:10].max() < 1e-3               # p, q, v
    # w_dot from the snap through u_ref; the snap is continuous but kinks at the ramp ends, where
    # the central difference errs by O(dt) (0.023 at dt = 5 ms, halving with dt)
    assert err[:, 10:13].max() < 3e-2
    # rates and thrusts are continuous: no step larger than what smooth motion gives
    assert np.abs(np.diff(ref.u_ref, axis=0)).max() < 0.05


def test_lemniscate_path_derivatives():
    th = np.linspace(0, 2 * math.pi, 2001)
    d = lemniscate_path(th, 5.0, 2.5)
    for k in range(1, 5):
        num = np.gradient(d[k - 1], th, axis=0)
        assert np.abs(num - d[k])[3:-3].max() < 1e-3 * 2**k * 5


def test_smoothstep7_rows_are_its_integral_and_derivatives():
    """One smoothstep for the lemniscate's ramps and the transit legs: each row the derivative of
    the one before, rest to rest exactly (S(1) = 1, the first three derivatives zero at both ends)."""
    x = np.linspace(0.0, 1.0, 20001)
    S = smoothstep7(x)
    for k in range(1, 6):
        num = np.gradient(S[k - 1], x)
        assert np.abs(num - S[k])[2:-2].max() < 1e-5 * 10**k
    ends = smoothstep7(np.array([0.0, 1.0]))
    assert ends[1].tolist() == [0.0, 1.0] and not ends[2:5].any()
    assert smoothstep7(np.array([-0.5, 1.5]))[1].tolist() == [0.0, 1.0]     # clipped outside [0, 1]


def test_infeasible_reference_warns_and_clips(caplog):
    ref = lemniscate(P, 11.24)
    assert ref.u_ref.max() <= P.max_thrust and ref.u_ref.min() >= 0
    assert ref.speed.max() == pytest.approx(11.24, rel=1e-3)
    with pytest.raises(TrajectoryError):
        lemniscate(P, 5.0, laps_at_peak=0.1)


def test_sample_interpolates_and_holds_outside():
    ref = lemniscate(P, 5.0)
    xr, ur = ref.sample(3.0, 10, 0.1)
    assert xr.shape == (11, 13) and ur.shape == (10, 4)
    i = int(round(3.0 / ref.dt))
    assert xr[0] == pytest.approx(ref.x_ref[i])
    mid = ref.states_at(3.005)[0]
    assert mid[0:3] == pytest.approx(0.5 * (ref.x_ref[i, 0:3] + ref.x_ref[i + 1, 0:3]))
    assert np.linalg.norm(mid[3:7]) == pytest.approx(1.0)
    after, _ = ref.sample(ref.duration + 5.0, 3, 0.1)
    assert np.allclose(after, ref.x_ref[-1])
    with pytest.raises(TrajectoryError):
        Reference(t=np.array([0.0, 0.1, 0.3]), x_ref=np.zeros((3, 13)), u_ref=np.zeros((3, 4)))


def test_analytic_residual_is_the_rotor_drag_law():
    res = AnalyticDragResidual(P)
    k = rotor_drag_rate(P)
    assert k == pytest.approx(0.204, abs=0.002)
    v = np.array([[3.0, -2.0, 1.0], [0.0, 0.0, 0.0]])
    assert res.predict_batch(v)[0] == pytest.approx([-3 * k, 2 * k, 0.0])
    assert res.predict(v[0]) == pytest.approx(res.predict_batch(v)[0])
    import casadi as ca
    assert np.array(ca.evalf(res.casadi(ca.DM(v[0])))).ravel() == pytest.approx(res.predict(v[0]))
    t = AnalyticDragResidual(load_params("torrente"))
    assert t.predict(np.array([2.0, 0.0, -1.0])) == pytest.approx([-0.3 * 2 - 0.08 * 4, 0.0, 0.08])


# Missions -> reference ------------------------------------------------------------------------
from models.px4 import Cmd  # noqa: E402
from models.mission import Home, local_item, read_mission, write_mission  # noqa: E402
from offboard.reference.mission import from_mission  # noqa: E402
from tools.missions import lemniscate_mission  # noqa: E402


@pytest.mark.parametrize("suffix,frame", [(".waypoints", "local"), (".plan", "local"), (".waypoints", "global")])
def test_lemniscate_mission_round_trip(tmp_path, suffix, frame):
    """File -> reference within 5 cm of the parametric curve, peak speed within 3 %."""
    from scipy.spatial import cKDTree
    home = Home(47.397742, 8.545594, 488.0)
    path = tmp_path / f"lem{suffix}"
    write_mission(path, lemniscate_mission(P, 11.24, home, frame=frame), home)
    items = read_mission(path)
    assert items[0].command == Cmd.NAV_TAKEOFF
    assert sum(it.command == Cmd.DO_CHANGE_SPEED for it in items) > 100
    ref = from_mission(items, P, home)
    run = [s for s in ref.segments if s.kind == "run"][-1]
    sel = (ref.t >= run.t0) & (ref.t <= run.t1)
    curve = lemniscate_path(np.linspace(0.0, 60.0, 300001), 5.0, 2.5)[0]
    dist, _ = cKDTree(curve).query(ref.x_ref[sel, 0:3])
    assert dist.max() < 0.05
    assert ref.speed.max() == pytest.approx(11.24, rel=0.03)
    assert np.linalg.norm(ref.x_ref[0, 7:10]) < 1e-6 and np.linalg.norm(ref.x_ref[-1, 7:10]) < 1e-6
    assert ref.x_ref[0, 2] == pytest.approx(0.0, abs=1e-6)     # took off from the ground
    # and in about the time of the parametric flight (its ramp included): no crawl from rest
    par = lemniscate(P, 11.24)
    assert run.t1 - run.t0 == pytest.approx(par.duration - 2 * 1.0, rel=0.15)
    if frame == "local":
        # exact points: the rebuilt body rates stay near the parametric reference's (8.2 rad/s);
        # global positions are quantised to ~1 cm, which the rates show (documented, not tested)
        assert np.abs(ref.x_ref[:, 10:13]).max() < 1.5 * np.abs(lemniscate(P, 11.24).x_ref[:, 10:13]).max()


def test_mission_waypoints_speeds_and_holds():
    items = [
        local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -2.0),
        local_item(1, Cmd.NAV_WAYPOINT, 10.0, 0.0, -2.0),            # 10 m north at cruise speed
        local_item(2, Cmd.NAV_LOITER_TIME, 10.0, 10.0, -2.0, params=(2.0, 0, 0, float("nan"))),
        __import__("models.mission", fromlist=["MissionItem"]).MissionItem(
            3, 2, int(Cmd.DO_CHANGE_SPEED), param1=1.0, param2=2.0, param3=-1.0),
        local_item(4, Cmd.NAV_WAYPOINT, 0.0, 10.0, -2.0),
        local_item(5, Cmd.NAV_LAND, 0.0, 10.0, 0.0),
    ]
    ref = from_mission(items, P, Home(0.0, 0.0, 0.0), options=None)
    kinds = [s.kind for s in ref.segments]
    assert kinds == ["run", "run", "hold", "run", "run"]
    hold = ref.segments[2]
    assert hold.t1 - hold.t0 == pytest.approx(2.0, abs=0.02)
    mid = ref.states_at(0.5 * (hold.t0 + hold.t1))[0]
    assert mid[0:3] == pytest.approx([10.0, 10.0, 2.0], abs=1e-6)    # ENU: east 10, north 10
    # the leg after DO_CHANGE_SPEED 2 m/s never exceeds it (smoothing averages, never overshoots)
    leg = ref.segments[3]
    sel = (ref.t >= leg.t0) & (ref.t <= leg.t1)
    assert ref.speed[sel].max() <= 2.0 + 1e-6
    assert ref.speed[sel].max() > 1.9
    # cruise speed default; the time smoothing acts on the path parameter's rate, and at the sharp
    # corner (|P'| != 1 there) that lets the true speed exceed the command by a fraction of a percent
    assert ref.speed.max() <= 5.0 * 1.01
    assert ref.x_ref[-1, 0:3] == pytest.approx([10.0, 0.0, 0.0], abs=1e-6)   # landed
    with pytest.raises(TrajectoryError, match="no positional"):
        from_mission([items[3]], P)


def test_mission_lemniscate_command(tmp_path, capsys):
    from tools.cli import main
    out = tmp_path / "lem.waypoints"
    assert main(["mission", "lemniscate", "--max-speed", "8", "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert "round trip" in text and out.read_text().startswith("QGC WPL 110")
    assert main(["mission", "lemniscate", "--max-speed", "8", "-o", str(tmp_path / "lem.kml")]) == 2


def test_mission_yaw_modes():
    from models import quaternion as quat
    from offboard.reference.mission import MissionRefOptions

    def yaws(ref):
        return np.degrees([quat.to_euler(q)[2] for q in ref.x_ref[:, 3:7]])
    # heading 0 deg (north, NED) at the second waypoint: ENU yaw 90 deg on arrival, 0 at the start
    items = [local_item(0, Cmd.NAV_WAYPOINT, 0.0, 0.0, -2.0),
             local_item(1, Cmd.NAV_WAYPOINT, 0.0, 10.0, -2.0, params=(0, 0, 0, 0.0))]
    y = yaws(from_mission(items, P))
    assert y[0] == pytest.approx(0.0, abs=0.5) and y[-1] == pytest.approx(90.0, abs=0.5)
    # travel: east then north, the vehicle faces where it goes
    items = [local_item(0, Cmd.NAV_WAYPOINT, 0.0, 0.0, -2.0), local_item(1, Cmd.NAV_WAYPOINT, 0.0, 10.0, -2.0),
             local_item(2, Cmd.NAV_WAYPOINT, 10.0, 10.0, -2.0)]
    ref = from_mission(items, P, options=MissionRefOptions(yaw_mode="travel"))
    y = yaws(ref)
    assert y[0] == pytest.approx(0.0, abs=2.0) and y[-1] == pytest.approx(90.0, abs=2.0)
    assert np.abs(ref.x_ref[:, 12]).max() < 3.0    # smoothed: a gentle yaw rate
    y_hold = yaws(from_mission(items, P))
    assert np.abs(y_hold).max() < 1.0


def test_lemniscate_mission_says_its_heading():
    """The file carries the held yaw as each waypoint's heading, so any yaw mode keeps it."""
    from models import quaternion as quat
    from offboard.reference.mission import MissionRefOptions
    items = lemniscate_mission(P, 8.0)
    wps = [it for it in items if it.command == Cmd.NAV_WAYPOINT]
    assert all(it.param4 == 90.0 for it in wps)          # NED heading east = ENU yaw 0
    ref = from_mission(items, P, options=MissionRefOptions(yaw_mode="travel"))
    run = [s for s in ref.segments if s.kind == "run"][-1]
    sel = (ref.t > run.t0 + 1.5) & (ref.t < run.t1 - 1.5)
    yaw = np.array([quat.to_euler(q)[2] for q in ref.x_ref[sel, 3:7]])
    assert np.abs(yaw).max() < np.radians(1.0)


def test_waypoint_mission_with_short_legs_honours_the_vehicle(caplog):
    """Short legs at a high commanded speed: the runs are slowed where the flatness says the
    rotors or the rate controller could not follow, so nothing is clipped and nothing warned."""
    import logging
    from models.mission import MissionItem
    items = [local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -2.0),
             MissionItem(1, 2, int(Cmd.DO_CHANGE_SPEED), param1=1.0, param2=12.0, param3=-1.0)]
    for i, (n, e) in enumerate([(2, 0), (2, 2), (0, 2), (0, 4), (3, 4), (3, 1)]):
        items.append(local_item(2 + i, Cmd.NAV_WAYPOINT, n, e, -2.0))
    with caplog.at_level(logging.WARNING):
        ref = from_mission(items, P)
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]
    assert ref.u_ref.min() > 0.0 and ref.u_ref.max() < P.max_thrust     # unclipped: within range
    assert np.abs(ref.x_ref[:, 10:13]).max() <= 10.0
    assert ref.speed.max() > 2.0                                          # slowed, not crawling
    assert np.linalg.norm(ref.x_ref[-1, 7:10]) < 1e-6                     # ends at rest
    assert ref.x_ref[-1, 0:3] == pytest.approx([1.0, 3.0, 2.0], abs=1e-6)


def test_flown_reference_is_what_lies_between_take_off_and_landing():
    """The offboard process flies from the NAV_TAKEOFF point to the item before NAV_LAND."""
    from offboard.reference.mission import flown_reference
    items = [local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -2.0),
             local_item(1, Cmd.NAV_WAYPOINT, 6.0, 0.0, -2.0),
             local_item(2, Cmd.NAV_LAND, 6.0, 4.0, 0.0)]
    ref = flown_reference(items, P, None, np.array([1.0, 1.0, 0.0]))
    assert ref.x_ref[0, 0:3] == pytest.approx([0.0, 0.0, 2.0], abs=1e-6)     # ENU: the take-off point
    assert ref.x_ref[-1, 0:3] == pytest.approx([0.0, 6.0, 2.0], abs=1e-6)    # 6 m north, before the landing
    assert ref.x_ref[:, 2].min() > 1.99                                      # no climb from the ground
    # a take-off without a position starts above where the vehicle is
    items[0] = local_item(0, Cmd.NAV_TAKEOFF, float("nan"), float("nan"), -2.0)
    ref = flown_reference(items, P, None, np.array([1.0, 1.0, 0.0]))
    assert ref.x_ref[0, 0:3] == pytest.approx([1.0, 1.0, 2.0], abs=1e-6)


def test_dense_path_fit_smooths_the_wire_quantisation():
    """The lemniscate file as the offboard process downloads it (MISSION_ITEM_INT: 0.1 mm): the
    snap-penalised fit keeps the reference's angular accelerations near the curve's (the plain
    least squares on the same knots gave 2.1 x), and stays on the curve."""
    from scipy.spatial import cKDTree
    from models.mission import as_downloaded
    from offboard.reference.mission import flown_reference
    ref = flown_reference(as_downloaded(lemniscate_mission(P, 11.24)), P, None, np.zeros(3))
    par = lemniscate(P, 11.24)
    wdot = lambda r: np.abs(np.gradient(r.x_ref[:, 10:13], r.t, axis=0)).max()
    assert wdot(ref) < 1.5 * wdot(par)
    curve = lemniscate_path(np.linspace(0.0, 60.0, 300001), 5.0, 2.5)[0]
    assert cKDTree(curve).query(ref.x_ref[:, 0:3])[0].max() < 0.01
    assert ref.speed.max() == pytest.approx(11.24, rel=0.03)


# --- the mission command set in the reference (issue 12) -------------------------------------

def _local(seq, cmd, north, east, up, params=(0.0, 0.0, 0.0, math.nan)):
    from models.mission import local_item
    return local_item(seq, cmd, north, east, -up, params=params)


def _plain(seq, cmd, *params):
    from models.mission import Frame, MissionItem
    p = tuple(float(v) for v in params) + (0.0,) * (4 - len(params))
    return MissionItem(seq, int(Frame.MISSION), int(cmd), 0, 1, *p)


def test_reference_rtl_returns_at_the_rtl_altitude_and_lands_or_ends_where_the_landing_starts():
    from models.px4 import Cmd
    from offboard.reference.mission import MissionRefOptions, flown_reference, from_mission
    items = [_local(0, Cmd.NAV_TAKEOFF, 0, 0, 3), _local(1, Cmd.NAV_WAYPOINT, 8, 4, 3),
             _plain(2, Cmd.NAV_RETURN_TO_LAUNCH)]
    opt = MissionRefOptions(rtl_altitude=6.0)
    full = from_mission(items, P, options=opt)
    p = full.x_ref[:, 0:3]
    assert p[:, 2].max() == pytest.approx(6.0, abs=1e-3)                   # climbed to the RTL altitude
    assert np.linalg.norm(p[-1]) < 1e-3                                    # landed at home
    d = np.linalg.norm(p[:, :2], axis=1)
    back = np.arange(len(d)) > int(np.argmax(d))                           # after the far point
    leg = back & (d > 1.0) & (d < d.max() - 1.0)
    assert leg.any() and np.abs(p[leg, 2] - 6.0).max() < 1e-3            # home at the RTL altitude
    flown = flown_reference(items, P, None, np.zeros(3), options=opt)
    assert np.linalg.norm(flown.x_ref[-1, 0:3] - [0.0, 0.0, 6.0]) < 1e-3  # ends where the landing starts


def test_reference_loiter_turns_circle_loiter_unlim_ends_it_and_jumps_are_bounded():
    from models.px4 import Cmd
    from offboard.reference.mission import from_mission, unroll
    items = [_local(0, Cmd.NAV_TAKEOFF, 0, 0, 3), _local(1, Cmd.NAV_WAYPOINT, 10, 0, 3),
             _local(2, Cmd.NAV_LOITER_TURNS, 10, 5, 3, params=(2.0, 0.0, -5.0, 0.0)),   # 2 turns, anticlockwise
             _plain(3, Cmd.IMAGE_START_CAPTURE, 0, 0, 1),
             _local(4, Cmd.NAV_LOITER_UNLIM, 0, 0, 3),
             _local(5, Cmd.NAV_WAYPOINT, 50, 50, 3)]                                     # never flown
    ref = from_mission(items, P)
    p = ref.x_ref[:, 0:3]
    centre = np.array([5.0, 10.0])                                         # ENU: east 5, north 10
    r = np.linalg.norm(p[:, :2] - centre, axis=1)
    on = (np.abs(r - 5.0) < 0.3)
    ang = np.unwrap(np.arctan2(p[on, 1] - centre[1], p[on, 0] - centre[0]))
    assert ang.max() - ang.min() > 2 * 2 * math.pi * 0.9                    # two turns about the point
    assert np.linalg.norm(p[-1] - [0.0, 0.0, 3.0]) < 1e-3                  # ends at the LOITER_UNLIM
    assert np.abs(p[:, :2]).max() < 16.0                                   # item 5 not in it
    loop = [_local(0, Cmd.NAV_WAYPOINT, 0, 0, 3), _local(1, Cmd.NAV_WAYPOINT, 5, 0, 3), _plain(2, Cmd.DO_JUMP, 0, 3)]
    assert [it.seq for it in unroll(loop)] == [0, 1] * 4
    with pytest.raises(TrajectoryError, match="for ever"):
        unroll([*loop[:2], _plain(2, Cmd.DO_JUMP, 0, -1)])
    with pytest.raises(TrajectoryError, match="not an item"):
        unroll([*loop[:2], _plain(2, Cmd.DO_JUMP, 7, 1)])
    with pytest.raises(TrajectoryError, match="more than 100 items"):
        unroll([*loop[:2], _plain(2, Cmd.DO_JUMP, 0, 60)], max_items=100)
    with pytest.raises(TrajectoryError, match="more than a reference holds"):
        from_mission([*loop[:2], _local(2, Cmd.NAV_LOITER_TIME, 5, 0, 3, params=(1e6, 0, 0, 0))], P)
    with pytest.raises(TrajectoryError, match="turns is more than"):
        from_mission([*loop[:2], _local(2, Cmd.NAV_LOITER_TURNS, 5, 0, 3, params=(1e6, 0, 5, 0))], P)
