"""PX4's mission command set, flown: the vehicle's MISSION mode (the real SITL process in lockstep,
a pymavlink ground station) and the offboard reference (in-process) of the same mission.

The mission: take-off; a waypoint with hold time, acceptance radius and heading; DO_CHANGE_SPEED;
a three-item loop closed by DO_JUMP with 2 repeats (a camera item inside); LOITER_TIME;
CONDITION_YAW; NAV_DELAY; an ROI with LOITER_TURNS about home facing it; ROI none; a gimbal item;
CONDITION_DELAY; LAND. Shown: the items reached in order with the loop flown three times
(MISSION_ITEM_REACHED; a DO_JUMP is never reached, as PX4), the payload items reported
(STATUSTEXT) and handed on (COMMAND_LONG to the camera 100 / gimbal 154) on the GCS link, the hold
times, the heading of CONDITION_YAW and towards the ROI, the circle, the landing; and a
reference with the loop unrolled and the holds in it.

And a survey as QGroundControl writes it (a ComplexItem whose TransectStyleComplexItem holds 22
transect waypoints and camera triggers every 30 m): it passes `quadgp mission check`, is flown by
`quadgp fly --mission` with gp-ref (RMS in the summary), and by the vehicle's MISSION mode through
MAVSDK (mission_raw upload, start_mission, progress to the last item, landed).
"""
from __future__ import annotations

import math
import os

os.environ["MAVLINK20"] = "1"

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav

from models import frames
from models.mission import Frame, Home, MissionItem, as_downloaded, check_items, global_item
from models.params import load_params
from models.px4 import Cmd
from offboard.mission_client import MissionClient
from offboard.reference.mission import from_mission, unroll
from offboard.reference.plan import yaw_of
from offboard.reference.trajectory import TrajectoryError
from processes import LockstepDriver, MavPeer, lockstep_vehicle, sitl_process
from tools.processes import free_udp_port

HOME = (47.397742, 8.545594, 488.0)    # sitl/settings.toml
ROI = (10.0, 10.0, 0.0)                # north, east, up (m)
ARMED = mav.MAV_MODE_FLAG_SAFETY_ARMED
P = load_params("hummingbird")


def at(seq: int, cmd: int, north: float, east: float, up: float, params=(0.0, 0.0, 0.0, math.nan), **kw):
    lat, lon, _ = frames.enu_to_geodetic((east, north, up), *HOME)
    return global_item(seq, cmd, lat, lon, up, params=params, **kw)


def plain(seq: int, cmd: int, *params: float) -> MissionItem:
    p = tuple(float(v) for v in params) + (0.0,) * (4 - len(params))
    return MissionItem(seq, int(Frame.MISSION), int(cmd), 0, 1, *p)


def mission() -> list[MissionItem]:
    return [
        at(0, Cmd.NAV_TAKEOFF, 0, 0, 3, current=1),
        at(1, Cmd.NAV_WAYPOINT, 6, 0, 3, params=(1.5, 0.5, 0.0, 90.0)),      # hold 1.5 s, 0.5 m, face east
        plain(2, Cmd.DO_CHANGE_SPEED, 1, 4.0),
        at(3, Cmd.NAV_WAYPOINT, 6, 6, 3),                                    # loop: 3, 4, 5
        plain(4, Cmd.IMAGE_START_CAPTURE, 0, 0, 1),
        at(5, Cmd.NAV_WAYPOINT, 0, 6, 3),
        plain(6, Cmd.DO_JUMP, 3, 2),                                         # twice more
        at(7, Cmd.NAV_LOITER_TIME, 0, 0, 4, params=(2.0, 0.0, 0.0, math.nan)),
        plain(8, Cmd.CONDITION_YAW, 180.0, 60.0, 0, 0),                      # face south
        plain(9, Cmd.NAV_DELAY, 1.0, -1, -1, -1),
        at(10, Cmd.DO_SET_ROI_LOCATION, *ROI, params=(0.0, 0.0, 0.0, 0.0)),
        at(11, Cmd.NAV_LOITER_TURNS, 0, 0, 4, params=(1.0, 0.0, 3.0, 0.0)),  # 1 turn, r 3 m, clockwise
        plain(12, Cmd.DO_SET_ROI_NONE),
        plain(13, Cmd.DO_MOUNT_CONTROL, -45.0, 0, 0, 0),
        plain(14, Cmd.CONDITION_DELAY, 1.0),
        at(15, Cmd.NAV_LAND, 0, 0, 0),
    ]


# the order PX4 reaches them: the loop three times, the DO_JUMP never
REACHED = [0, 1, 2] + [3, 4, 5] * 3 + list(range(7, 16))


def test_the_mission_is_accepted_by_the_vehicle_checks():
    assert check_items(mission(), 0) is None




def disarmed(d: LockstepDriver) -> bool:
    hb = [bool(m.base_mode & ARMED) for m in d.gcs_of("HEARTBEAT")]
    return True in hb and not hb[-1] and hb.index(True) < len(hb) - 1


def _between(d, kind: str, t0_us: int, t1_us: int) -> list:
    return [m for m in d.gcs_of(kind) if t0_us <= m.time_boot_ms * 1000 <= t1_us]


@pytest.fixture(scope="module")
def flown():
    """The mission flown by the vehicle's MISSION mode to the landing, with when each item was
    reached (simulated us, from the ODOMETRY just before the MISSION_ITEM_REACHED)."""
    with lockstep_vehicle() as (proc, d, gcs):
        gcs.drain()
        assert MissionClient(gcs.conn, 1, 1, timeout=0.5).upload(mission()) == 0
        assert gcs.command(mav.MAV_CMD_MISSION_START, 0, 15) == 0       # switches mode and arms
        assert d.run(200, until=disarmed, wall_timeout=400), [m.text for m in d.gcs_of("STATUSTEXT")]
        assert proc.alive(), proc.stderr_text()
        t_us, when = 0, []
        for m in d.gcs_messages:
            if m.get_type() == "ODOMETRY":
                t_us = int(m.time_usec)
            elif m.get_type() == "MISSION_ITEM_REACHED":
                when.append((m.seq, t_us))
        yield d, when


def test_items_reached_in_order_with_the_jump_repeats(flown):
    d, when = flown
    assert [seq for seq, _ in when] == REACHED, [m.text for m in d.gcs_of("STATUSTEXT")]
    assert d.gcs_of("MISSION_CURRENT")[-1].mission_state == mav.MISSION_STATE_COMPLETE
    end = d.gcs_of("LOCAL_POSITION_NED")[-1]
    assert math.hypot(end.x, end.y) < 0.5 and abs(end.z) < 0.1          # landed at the LAND item


def test_payload_items_reported_and_handed_on(flown):
    d, _ = flown
    texts = [m.text for m in d.gcs_of("STATUSTEXT")]
    assert sum(t.startswith("Mission 4: IMAGE_START_CAPTURE 0,0,1") for t in texts) == 3, texts
    assert sum(t.startswith("Mission 13: DO_MOUNT_CONTROL -45") for t in texts) == 1, texts
    cl = [(m.command, m.target_system, m.target_component, m.param1, m.param3) for m in d.gcs_of("COMMAND_LONG")]
    assert cl.count((2000, 1, 100, 0.0, 1.0)) == 3, cl                  # the camera, once per loop
    assert (205, 1, 154, -45.0, 0.0) in cl                                # the gimbal
    roi = [m for m in d.gcs_of("COMMAND_LONG") if m.command == Cmd.DO_SET_ROI_LOCATION]
    assert len(roi) == 1 and roi[0].target_component == 154
    lat, lon, _ = frames.enu_to_geodetic((ROI[1], ROI[0], 0.0), *HOME)
    assert (roi[0].param5, roi[0].param6) == pytest.approx((lat, lon), abs=1e-5)


def test_holds_headings_and_the_circle(flown):
    d, when = flown
    t = {}
    for seq, t_us in when:
        t.setdefault(seq, []).append(t_us)
    att = d.gcs_of("ATTITUDE")

    def heading_at(t_us):        # ATTITUDE.yaw: NED, from north, clockwise
        m = min(att, key=lambda m: abs(m.time_boot_ms * 1000 - t_us))
        return math.degrees(m.yaw) % 360.0
    assert heading_at(t[1][0]) == pytest.approx(90.0, abs=12.0)         # waypoint 1's heading
    # LOITER_TIME (2 s) and NAV_DELAY (1 s) and CONDITION_DELAY (1 s) take at least their time
    assert t[7][0] - t[5][-1] > 2.0e6
    assert t[9][0] - t[8][0] >= 1.0e6 - 20_000
    assert t[14][0] - t[13][0] >= 1.0e6 - 20_000
    assert heading_at(t[8][0]) == pytest.approx(180.0, abs=5.0)         # CONDITION_YAW: south
    # LOITER_TURNS: on the 3 m circle about home, facing the ROI at (10, 10)
    pos = _between(d, "LOCAL_POSITION_NED", t[10][0] + 3e6, t[11][0] - 0.5e6)
    assert len(pos) > 20
    radii = [math.hypot(m.x, m.y) for m in pos]
    assert 2.4 < min(radii) and max(radii) < 3.6, (min(radii), max(radii))
    angles = np.unwrap([math.atan2(m.y, m.x) for m in pos])               # NED: east over north
    assert angles[-1] - angles[0] > 1.5 * math.pi                         # clockwise from above
    for m in pos[::5]:
        bearing = math.degrees(math.atan2(ROI[1] - m.y, ROI[0] - m.x)) % 360.0
        assert abs((heading_at(m.time_boot_ms * 1000) - bearing + 180) % 360 - 180) < 20.0


def test_the_reference_unrolls_the_loop_and_holds():
    items = as_downloaded(mission())
    seqs = [it.seq for it in unroll(items)]
    assert seqs == [0, 1, 2] + [3, 4, 5] * 3 + list(range(7, 16))
    ref = from_mission(items, P, Home(*HOME))
    holds = [s for s in ref.segments if s.kind == "hold"]
    durations = sorted(round(s.t1 - s.t0, 2) for s in holds)
    # waypoint 1 1.5 s, LOITER_TIME 2 s, CONDITION_YAW (east to south, 90 deg at 60 deg/s: 1.5 s),
    # NAV_DELAY 1 s, CONDITION_DELAY 1 s
    assert durations == [1.0, 1.0, 1.5, 1.5, 2.0], durations
    turn = holds[2]                                                      # the CONDITION_YAW
    heading = frames.yaw_to_heading_deg(yaw_of(ref.x_ref[int(round(turn.t1 / ref.dt)) + 30, 3:7]))
    # south, to the reference's yaw smoothing (+-1 s: the ROI's heading 1 s later pulls a little)
    assert heading % 360.0 == pytest.approx(180.0, abs=10.0)
    p = ref.x_ref[:, 0:3]
    # the loop's corner (6 east, 6 north) is passed three times
    near = np.linalg.norm(p[:, :2] - np.array([6.0, 6.0]), axis=1) < 0.3
    passes = np.count_nonzero(np.diff(near.astype(int)) == 1)
    assert passes == 3
    assert abs(p[-1, 2]) < 1e-6 and np.linalg.norm(p[-1, :2]) < 1e-3     # landed at home



def test_the_reference_bounds_the_unrolled_loops():
    items = as_downloaded(mission())
    forever = [it if it.seq != 6 else plain(6, Cmd.DO_JUMP, 3, -1) for it in items]
    with pytest.raises(TrajectoryError, match="DO_JUMP"):
        unroll(forever)
    many = [it if it.seq != 6 else plain(6, Cmd.DO_JUMP, 3, 5000) for it in items]
    with pytest.raises(TrajectoryError, match="more than"):
        unroll(many, max_items=1000)


# --- a survey, as QGroundControl writes and uploads it ---------------------------------------

SURVEY_ALT = 6.0                       # m above home
TRIGGER_M = 30.0                       # camera trigger distance


def _qgc_item(cmd: int, params, frame: int = 2, jump_id: int = 0) -> dict:
    return {"autoContinue": True, "command": int(cmd), "doJumpId": jump_id, "frame": frame,
            "params": [None if isinstance(v, float) and math.isnan(v) else v for v in params], "type": "SimpleItem"}


def survey_plan(path) -> int:
    """A QGC .plan: take-off, a survey ComplexItem over a 60 m (east) x 40 m (north) box whose
    TransectStyleComplexItem.Items hold 22 transect waypoints (11 transects, 6 m apart) with the
    camera triggering every 30 m (DO_SET_CAM_TRIGG_DIST on at the first, off after the last), then
    a landing. Returns the number of survey waypoints."""
    import json
    lat0, lon0, amsl0 = HOME

    def ll(north, east):
        lat, lon, _ = frames.enu_to_geodetic((east, north, 0.0), lat0, lon0, amsl0)
        return [lat, lon]
    jump = iter(range(1, 1000))
    inner, points = [], []
    for k in range(11):
        east = 10.0 + 6.0 * k
        ends = (10.0, 50.0) if k % 2 == 0 else (50.0, 10.0)
        for j, north in enumerate(ends):
            lat, lon = ll(north, east)
            points.append([lat, lon])
            inner.append(_qgc_item(Cmd.NAV_WAYPOINT, [0, 0, 0, math.nan, lat, lon, SURVEY_ALT], 3, next(jump)))
            if k == 0 and j == 0:
                inner.append(_qgc_item(Cmd.DO_SET_CAM_TRIGG_DIST, [TRIGGER_M, 0, 1, 0, 0, 0, 0], 2, next(jump)))
    inner.append(_qgc_item(Cmd.DO_SET_CAM_TRIGG_DIST, [0, 0, 1, 0, 0, 0, 0], 2, next(jump)))
    take_off = {**_qgc_item(Cmd.NAV_TAKEOFF, [0, 0, 0, math.nan, lat0, lon0, SURVEY_ALT], 3, 1),
                "Altitude": SURVEY_ALT, "AltitudeMode": 1, "AMSLAltAboveTerrain": None}
    last = points[-1]
    land = {**_qgc_item(Cmd.NAV_LAND, [0, 0, 0, math.nan, last[0], last[1], 0], 3, 40),
            "Altitude": 0, "AltitudeMode": 1, "AMSLAltAboveTerrain": None}
    survey = {
        "type": "ComplexItem", "complexItemType": "survey", "version": 5,
        "angle": 0, "entryLocation": 0, "flyAlternateTransects": False, "splitConcavePolygons": True,
        "polygon": [ll(10, 10), ll(10, 70), ll(50, 70), ll(50, 10)],
        "TransectStyleComplexItem": {
            "version": 1, "Items": inner, "VisualTransectPoints": points,
            "CameraCalc": {"CameraName": "Manual (no camera specs)", "DistanceToSurface": SURVEY_ALT,
                           "DistanceToSurfaceRelative": True, "version": 1},
            "CameraShots": 20, "CameraTriggerInTurnAround": True, "HoverAndCapture": False,
            "Refly90Degrees": False, "TurnAroundDistance": 0, "FollowTerrain": False,
        },
    }
    plan = {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
            "mission": {"version": 2, "firmwareType": 12, "vehicleType": 2, "cruiseSpeed": 15, "hoverSpeed": 5,
                        "globalPlanAltitudeMode": 1, "plannedHomePosition": [lat0, lon0, amsl0],
                        "items": [take_off, survey, land]},
            "geoFence": {"version": 2, "polygons": [], "circles": []},
            "rallyPoints": {"version": 2, "points": []}}
    path.write_text(json.dumps(plan, indent=4))
    return len(points)


def test_survey_flown_by_quadgp_fly_with_gp_ref(tmp_path, capsys):
    import json
    from models.mission import read_mission
    from tools.cli import main
    plan = tmp_path / "survey.plan"
    n_wp = survey_plan(plan)
    items = read_mission(plan)
    assert n_wp >= 20 and sum(it.command == Cmd.NAV_WAYPOINT for it in items) == n_wp
    assert [it.param1 for it in items if it.command == Cmd.DO_SET_CAM_TRIGG_DIST] == [TRIGGER_M, 0.0]
    assert main(["mission", "check", str(plan)]) == 0
    capsys.readouterr()
    assert main(["fly", "--mission", str(plan), "--controller", "gp-ref", "--no-plot", "--json",
                 "--out", str(tmp_path / "flight")]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["controller"] == "gp-ref" and summary["offboard_exit_code"] == 0
    assert summary["fallback_steps"] == 0 and summary["solver_failures"] == 0
    assert summary["rms_error"] < 0.06, summary                    # m (25 mm when written)
    assert summary["peak_speed"] > 4.0                             # the survey legs at cruise speed


async def _mavsdk_survey(grpc_port: int, items: list[MissionItem]) -> dict:
    from mavsdk import System
    from mavsdk.mission_raw import MissionItem as RawItem
    out: dict = {"progress": []}
    drone = System(mavsdk_server_address="127.0.0.1", port=grpc_port)
    await drone.connect()
    async for s in drone.core.connection_state():
        if s.is_connected:
            break
    async for h in drone.telemetry.health():
        if h.is_global_position_ok and h.is_home_position_ok:
            break
    raw = [RawItem(it.seq, it.frame, it.command, it.current, it.autocontinue, it.param1, it.param2, it.param3,
                   it.param4, int(it.x), int(it.y), it.z, it.mission_type) for it in items]
    await drone.mission_raw.upload_mission(raw)
    out["downloaded"] = len(await drone.mission_raw.download_mission())
    await drone.action.arm()
    await drone.mission_raw.start_mission()
    async for p in drone.mission_raw.mission_progress():
        out["progress"].append((p.current, p.total))
        if p.total and p.current >= p.total:          # MAVSDK: current == total when finished
            break
    async for in_air in drone.telemetry.in_air():
        if not in_air:
            break
    async for pos in drone.telemetry.position():
        out["end"] = pos
        break
    return out


def test_survey_flown_by_the_vehicle_mission_mode_through_mavsdk(tmp_path):
    """MAVSDK (mission_raw) uploads the flattened survey, starts it, and follows its progress to
    the last item; the vehicle (lockstep: this test acks on the offboard link from a thread, so
    simulated time runs as fast as the SITL can) flies it in MISSION mode to the landing."""
    import asyncio
    import subprocess
    import threading
    from models.mission import read_mission
    from test_real_clients import _import_mavsdk, free_tcp_port
    mavsdk = _import_mavsdk()
    server_bin = os.path.join(os.path.dirname(mavsdk.__file__), "bin", "mavsdk_server")
    plan = tmp_path / "survey.plan"
    survey_plan(plan)
    items = read_mission(plan)
    po, pg, grpc = free_udp_port(), free_udp_port(), free_tcp_port()
    off = MavPeer(po, 1, 191)
    stop = threading.Event()
    try:
        with sitl_process(offboard_port=po, gcs_port=pg, lockstep=True, lockstep_timeout=120, quiet=True) as proc:
            d = LockstepDriver(off)
            pacer = threading.Thread(target=lambda: d.run(None, until=lambda _: stop.is_set(), wall_timeout=400),
                                     daemon=True)
            pacer.start()
            server = subprocess.Popen([server_bin, "-p", str(grpc), f"udpin://127.0.0.1:{pg}"],
                                      stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
            try:
                out = asyncio.run(asyncio.wait_for(_mavsdk_survey(grpc, items), timeout=300))
            finally:
                stop.set()
                server.kill()
                server.wait(10)
                pacer.join(10)
            assert proc.alive(), proc.stderr_text()
    finally:
        off.close()
    assert out["downloaded"] == len(items)                            # every flattened item stored
    cur = [c for c, _ in out["progress"]]
    assert cur[-1] == len(items) and cur == sorted(cur), out["progress"]
    assert len(set(cur)) > 20, out["progress"]                       # progress item by item
    land = items[-1]
    end = out["end"]
    assert land.command == Cmd.NAV_LAND and abs(end.relative_altitude_m) < 0.3
    assert math.hypot((end.latitude_deg - land.x / 1e7) * 111e3,
                      (end.longitude_deg - land.y / 1e7) * 111e3 * math.cos(math.radians(HOME[0]))) < 1.0


def test_loiter_unlim_holds_until_the_current_item_is_set():
    items = [at(0, Cmd.NAV_TAKEOFF, 0, 0, 3, current=1),
             at(1, Cmd.NAV_LOITER_UNLIM, 5, 0, 3),
             at(2, Cmd.NAV_WAYPOINT, 0, 5, 3),
             at(3, Cmd.NAV_LAND, 0, 5, 0)]
    with lockstep_vehicle() as (proc, d, gcs):
        gcs.drain()
        assert MissionClient(gcs.conn, 1, 1, timeout=0.5).upload(items) == 0
        assert gcs.command(mav.MAV_CMD_MISSION_START, 0, 3) == 0
        assert d.run(25, wall_timeout=120)
        assert [m.seq for m in d.gcs_of("MISSION_ITEM_REACHED")] == [0]     # LOITER_UNLIM is never reached
        assert d.gcs_of("MISSION_CURRENT")[-1].seq == 1
        pos = d.gcs_of("LOCAL_POSITION_NED")[-50:]                            # the last second
        assert all(math.hypot(m.x - 5.0, m.y) < 0.3 and abs(m.z + 3.0) < 0.3 for m in pos)
        gcs.mav.mission_set_current_send(1, 1, 2)                             # the operator moves it on
        assert d.run(60, until=disarmed, wall_timeout=120), [m.text for m in d.gcs_of("STATUSTEXT")]
        assert [m.seq for m in d.gcs_of("MISSION_ITEM_REACHED")] == [0, 2, 3]
        end = d.gcs_of("LOCAL_POSITION_NED")[-1]
        assert math.hypot(end.x, end.y - 5.0) < 0.5 and abs(end.z) < 0.1
        assert proc.alive(), proc.stderr_text()
