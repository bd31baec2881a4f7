"""models.mission: items, validation, wire conversion, QGC WPL 110 and .plan files."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from models import frames
from models.px4 import Cmd
from models.mission import (INERT_CMDS, NAV_CMDS, PASSED_ON_CMDS, PAYLOAD_CMDS, POSITIONAL_CMDS, REFUSED_CMDS, Frame,
                            Home, MissionFileError, MissionItem, MissionResult, check_item, check_items, enu_item,
                            global_item, is_positional, item_from_message, item_position_enu, item_to_message, item_yaw,
                            local_item, read_mission, read_mission_doc, read_mission_file, result_words, roi_kind,
                            structure_scan_items, write_mission)

HOME = Home(47.397742, 8.545594, 488.0)


def sample_global() -> list[MissionItem]:
    return [
        global_item(0, Cmd.NAV_TAKEOFF, HOME.lat, HOME.lon, 10.0, current=1),
        global_item(1, Cmd.NAV_WAYPOINT, 47.3980, 8.5460, 12.5, params=(1.0, 0.5, 0.0, math.nan)),
        MissionItem(2, Frame.MISSION, Cmd.DO_CHANGE_SPEED, 0, 1, 1.0, 4.0, -1.0, 0.0),
        global_item(3, Cmd.NAV_LOITER_TIME, 47.3981, 8.5461, 15.0, params=(3.0, 0.0, 2.0, 0.0)),
        global_item(4, Cmd.NAV_LAND, 47.3977, 8.5456, 0.0),
    ]


def sample_local() -> list[MissionItem]:
    return [
        local_item(0, Cmd.NAV_TAKEOFF, 0.0, 0.0, -5.0, current=1),
        local_item(1, Cmd.NAV_WAYPOINT, 12.5, -3.25, -6.0),
        MissionItem(2, Frame.MISSION, Cmd.NAV_RETURN_TO_LAUNCH, 0, 1),
    ]


def test_all_samples_are_valid():
    assert check_items(sample_global(), 0) is None
    assert check_items(sample_local(), 0) is None


@pytest.mark.parametrize("items", [sample_global(), sample_local()])
@pytest.mark.parametrize("suffix", [".waypoints", ".txt", ".plan"])
def test_file_round_trip(tmp_path, items, suffix):
    path = tmp_path / f"m{suffix}"
    write_mission(path, items)
    assert read_mission(path) == items


@pytest.mark.parametrize("int_variant", [True, False])
@pytest.mark.parametrize("items", [sample_global(), sample_local()])
def test_wire_round_trip(items, int_variant):
    for it in items:
        msg = item_to_message(it, 1, 1, int_variant=int_variant)
        assert msg.get_type() == ("MISSION_ITEM_INT" if int_variant else "MISSION_ITEM")
        assert item_from_message(msg) == it


def test_local_int_wire_uses_1e4_scaling():
    msg = item_to_message(local_item(0, Cmd.NAV_WAYPOINT, 12.5, -3.25, -6.0), 1, 1)
    assert (msg.x, msg.y) == (125000, -32500)


def test_plan_with_fence_and_rally(tmp_path):
    plan = {
        "fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
        "mission": {"version": 2, "plannedHomePosition": [HOME.lat, HOME.lon, HOME.alt], "items": [
            {"type": "SimpleItem", "autoContinue": True, "command": 22, "frame": 3,
             "params": [0, 0, 0, None, 47.3977, 8.5456, 10]}]},
        "geoFence": {"version": 2,
                     "polygons": [{"inclusion": True, "polygon": [[47.39, 8.54], [47.40, 8.54], [47.40, 8.55]]}],
                     "circles": [{"inclusion": False, "circle": {"center": [47.398, 8.546], "radius": 20}}]},
        "rallyPoints": {"version": 2, "points": [[47.3979, 8.5457, 15]]},
    }
    path = tmp_path / "a.plan"
    path.write_text(json.dumps(plan))
    by_type = read_mission_file(path)
    mission, fence, rally = by_type[0], by_type[1], by_type[2]
    assert mission[0].current == 1 and math.isnan(mission[0].param4)
    assert [f.command for f in fence] == [5001, 5001, 5001, 5004]
    assert fence[3].param1 == 20.0 and all(f.mission_type == 1 for f in fence)
    assert rally[0].command == 5100 and rally[0].z == 15.0 and rally[0].mission_type == 2
    for t, items in by_type.items():
        assert check_items(items, t) is None, t
    out = tmp_path / "b.plan"
    write_mission(out, mission + fence + rally, home=HOME)
    assert read_mission_file(out) == by_type


@pytest.mark.parametrize("text, words", [
    ("QGC WPL 100\n", "header"),
    ("QGC WPL 110\n0\t1\t3\t16\t0\t0\t0\t0\t47\t8\t10\n", "12 tab-separated"),
    ("QGC WPL 110\n0\t1\t3\t16\t0\t0\t0\t0\tabc\t8\t10\t1\n", "'x/lat'"),
    ("QGC WPL 110\n1\t1\t3\t16\t0\t0\t0\t0\t47\t8\t10\t1\n", "index 1, expected 0"),
    ("QGC WPL 110\n0\t1\t3.5\t16\t0\t0\t0\t0\t47\t8\t10\t1\n", "not an integer"),
    ("QGC WPL 110\n0\t1\t3\t16\t0\t0\t0\t0\tnan\t8\t10\t1\n", "global coordinate"),
])
def test_broken_wpl_names_the_line(tmp_path, text, words):
    path = tmp_path / "bad.waypoints"
    path.write_text(text)
    with pytest.raises(MissionFileError, match="bad.waypoints") as e:
        read_mission(path)
    assert words in str(e.value)


@pytest.mark.parametrize("doc, words", [
    ("{not json", "not valid JSON"),
    ('{"fileType": "Plan", "version": 1}', "mission"),
    ('{"fileType": "Plan", "version": 1, "mission": {"version": 2, "items": [{"type": "ComplexItem"}]}}',
     "mission.items[0]"),
    ('{"fileType": "Plan", "version": 1, "mission": {"version": 2, "items": [{"type": "SimpleItem", '
     '"command": 16, "frame": 3, "autoContinue": true, "params": [0, 0, 0]}]}}', "params"),
    ('{"fileType": "Plan", "version": 1, "mission": {"version": 2, "items": []}, '
     '"geoFence": {"polygons": [{"polygon": [[1, 2], [3, 4]]}]}}', "at least 3 vertices"),
])
def test_broken_plan_names_the_field(tmp_path, doc, words):
    path = tmp_path / "bad.plan"
    path.write_text(doc)
    with pytest.raises(MissionFileError, match="bad.plan") as e:
        read_mission(path)
    assert words in str(e.value)


def test_unknown_suffix_and_missing_file(tmp_path):
    with pytest.raises(MissionFileError, match="unknown mission file type"):
        read_mission(tmp_path / "m.json")
    with pytest.raises(MissionFileError, match="cannot read"):
        read_mission(tmp_path / "none.plan")
    with pytest.raises(MissionFileError, match="one list"):
        write_mission(tmp_path / "x.waypoints", sample_global() + [MissionItem(0, 3, 5100, 0, 1, 0, 0, 0, 0, 1, 1, 1, 2)])


@pytest.mark.parametrize("item, result", [
    (MissionItem(0, Frame.LOCAL_ENU, Cmd.NAV_WAYPOINT, z=-5.0), MissionResult.UNSUPPORTED_FRAME),
    (MissionItem(0, Frame.GLOBAL_RELATIVE_ALT_INT, Cmd.DO_CHANGE_SPEED, param1=1, param2=3), MissionResult.UNSUPPORTED_FRAME),
    (MissionItem(0, Frame.GLOBAL_RELATIVE_ALT_INT, 999, z=5.0), MissionResult.UNSUPPORTED),
    (MissionItem(0, Frame.GLOBAL_RELATIVE_ALT_INT, Cmd.NAV_RALLY_POINT, z=5.0), MissionResult.UNSUPPORTED),
    (MissionItem(0, Frame.GLOBAL_RELATIVE_ALT_INT, Cmd.NAV_WAYPOINT, x=910_000_000, z=5.0), MissionResult.INVALID_PARAM5_X),
    (MissionItem(0, Frame.GLOBAL_RELATIVE_ALT_INT, Cmd.NAV_WAYPOINT, y=-1_810_000_000, z=5.0), MissionResult.INVALID_PARAM6_Y),
    (MissionItem(0, Frame.GLOBAL_RELATIVE_ALT_INT, Cmd.NAV_WAYPOINT, z=math.nan), MissionResult.INVALID_PARAM7),
    (MissionItem(0, Frame.GLOBAL_RELATIVE_ALT_INT, Cmd.NAV_TAKEOFF, z=0.0), MissionResult.INVALID_PARAM7),
    (MissionItem(0, Frame.LOCAL_NED, Cmd.NAV_WAYPOINT, z=3.0), MissionResult.INVALID_PARAM7),
    (MissionItem(0, Frame.GLOBAL_RELATIVE_ALT_INT, Cmd.NAV_WAYPOINT, param1=-1.0, z=5.0), MissionResult.INVALID_PARAM1),
    (MissionItem(0, Frame.MISSION, Cmd.DO_CHANGE_SPEED, param1=1, param2=0.0), MissionResult.INVALID_PARAM2),
    (MissionItem(0, Frame.MISSION, Cmd.DO_CHANGE_SPEED, param1=7, param2=3.0), MissionResult.INVALID_PARAM1),
    (MissionItem(0, Frame.MISSION, Cmd.NAV_RETURN_TO_LAUNCH, param3=math.inf), MissionResult.INVALID_PARAM3),
    (MissionItem(0, Frame.MISSION, Cmd.NAV_RETURN_TO_LAUNCH, autocontinue=2), MissionResult.INVALID),
    (MissionItem(0, Frame.GLOBAL, Cmd.NAV_FENCE_POLYGON_VERTEX_INCLUSION, param1=2, mission_type=1), MissionResult.INVALID_PARAM1),
    (MissionItem(0, Frame.GLOBAL, Cmd.NAV_FENCE_CIRCLE_INCLUSION, param1=0, mission_type=1), MissionResult.INVALID_PARAM1),
])
def test_item_rejections(item, result):
    bad = check_item(item)
    assert bad is not None and bad.result == result, bad


def test_list_checks():
    items = sample_global()
    assert check_items(items[:1] + items[2:], 0).result == MissionResult.INVALID_SEQUENCE
    assert check_item(items[0], 1).result == MissionResult.ERROR        # type-0 item in a fence upload
    half_polygon = [MissionItem(0, Frame.GLOBAL, 5001, 0, 1, 3.0, mission_type=1),
                    MissionItem(1, Frame.GLOBAL, 5001, 0, 1, 3.0, mission_type=1)]
    assert check_items(half_polygon, 1).result == MissionResult.INVALID_PARAM1


def test_result_words():
    assert result_words(4).startswith("MAV_MISSION_NO_SPACE (4)")
    assert "unknown" in result_words(99)


def test_enu_item_is_the_counterpart_of_item_position_enu():
    """Authoring (ENU point and yaw -> item) and reading (item -> ENU point and yaw) round-trip
    through the one frame boundary, local and global."""
    p = np.array([3.25, -12.5, 6.0])
    loc = enu_item(0, Cmd.NAV_WAYPOINT, p, yaw=0.3, params=(1.5, 0.0, 0.0))
    assert loc.frame == Frame.LOCAL_NED and (loc.x, loc.y, loc.z) == (-12.5, 3.25, -6.0)
    assert loc.param1 == 1.5 and loc.param4 == pytest.approx(90.0 - math.degrees(0.3))
    np.testing.assert_array_equal(item_position_enu(loc, HOME), p)
    assert item_yaw(loc) == pytest.approx(0.3, abs=1e-12)
    for frame in (Frame.GLOBAL_RELATIVE_ALT_INT, Frame.GLOBAL_INT):
        glob = enu_item(1, Cmd.NAV_WAYPOINT, p, frame=frame, home=HOME)
        assert glob.frame == frame and glob.is_global
        np.testing.assert_allclose(item_position_enu(glob, HOME), p, atol=0.01)    # 1e-7 deg ~ 1 cm
    nan_yaw = enu_item(2, Cmd.NAV_WAYPOINT, p)
    assert math.isnan(nan_yaw.param4) and math.isnan(item_yaw(nan_yaw))
    with pytest.raises(ValueError, match="needs home"):
        enu_item(3, Cmd.NAV_WAYPOINT, p, frame=Frame.GLOBAL_INT)
    with pytest.raises(ValueError, match="neither"):
        enu_item(3, Cmd.NAV_WAYPOINT, p, frame=Frame.MISSION)


def test_positions_enu():
    it = global_item(1, Cmd.NAV_WAYPOINT, 47.3980, 8.5460, 12.5)
    p = item_position_enu(it, HOME)
    expect = frames.geodetic_to_enu(it.x / 1e7, it.y / 1e7, HOME.alt + 12.5, HOME.lat, HOME.lon, HOME.alt)
    np.testing.assert_allclose(p, expect)
    assert p[1] > 20 and p[0] > 20 and p[2] == pytest.approx(12.5)
    np.testing.assert_allclose(item_position_enu(local_item(0, 16, 12.5, -3.25, -6.0), HOME), [-3.25, 12.5, 6.0])
    assert item_position_enu(MissionItem(2, Frame.MISSION, Cmd.NAV_RETURN_TO_LAUNCH), HOME) is None
    here = item_position_enu(MissionItem(0, Frame.GLOBAL_RELATIVE_ALT, Cmd.NAV_TAKEOFF, z=5.0), HOME)
    assert math.isnan(here[0]) and math.isnan(here[1]) and here[2] == 5.0


# --- QGC plans as QGC writes them: complex items, altitude modes, planned home ------------------

PLAN_HOME = [47.397742, 8.545594, 488.0]


def qgc_simple(jump_id, command, frame, params, altitude_mode=None):
    """A SimpleItem as QGC's SimpleMissionItem::save writes it."""
    obj = {"type": "SimpleItem", "autoContinue": True, "command": command, "doJumpId": jump_id, "frame": frame,
           "params": params}
    if altitude_mode is not None:
        obj.update({"AltitudeMode": altitude_mode, "Altitude": params[6], "AMSLAltAboveTerrain": None})
    return obj


def qgc_survey(first_jump_id, n_transects=11, spacing=15.0, length=120.0, alt=30.0, trigger=30.0):
    """A survey ComplexItem as QGC saves one: the items it uploads in TransectStyleComplexItem.Items
    (per transect: entry waypoint, DO_SET_CAM_TRIGG_DIST every `trigger` m, exit waypoint, trigger
    stop), 2 * n_transects waypoints in all."""
    lat0, lon0, _ = PLAN_HOME
    items, points, jid = [], [], first_jump_id
    for k in range(n_transects):
        east = 20.0 + k * spacing
        ends = [(east, 10.0), (east, 10.0 + length)]
        if k % 2:
            ends.reverse()
        for j, (e, n) in enumerate(ends):
            lat, lon, _ = frames.enu_to_geodetic([e, n, 0.0], lat0, lon0, 0.0)
            points.append([lat, lon])
            items.append(qgc_simple(jid, 16, 3, [0, 0, 0, None, lat, lon, alt]))
            jid += 1
            items.append(qgc_simple(jid, 206, 2, [trigger if j == 0 else 0, 0, 1 if j == 0 else 0, 0, 0, 0, 0]))
            jid += 1
    corners = [points[0], points[1], points[-2], points[-1]]
    return {"type": "ComplexItem", "complexItemType": "survey", "version": 5, "angle": 0, "entryLocation": 0,
            "flyAlternateTransects": False, "splitConcavePolygons": True, "polygon": corners,
            "TransectStyleComplexItem": {
                "version": 2, "TurnAroundDistance": 10, "CameraTriggerInTurnAround": True, "HoverAndCapture": False,
                "Refly90Degrees": False, "CameraShots": 44,
                "CameraCalc": {"version": 2, "CameraName": "Manual (no camera specs)", "DistanceMode": 1,
                               "DistanceToSurface": alt, "AdjustedFootprintFrontal": trigger,
                               "AdjustedFootprintSide": spacing},
                "VisualTransectPoints": points, "Items": items}}, jid


def qgc_survey_plan():
    lat0, lon0, alt0 = PLAN_HOME
    survey, jid = qgc_survey(2)
    items = [qgc_simple(1, 22, 3, [0, 0, 0, None, lat0, lon0, 15.0], altitude_mode=1), survey,
             qgc_simple(jid, 2000, 2, [0, 2, 0, None, 0, 0, 0]),
             qgc_simple(jid + 1, 20, 2, [0, 0, 0, 0, 0, 0, 0])]
    return {"fileType": "Plan", "version": 1, "groundStation": "QGroundControl",
            "mission": {"version": 2, "firmwareType": 12, "vehicleType": 2, "cruiseSpeed": 15, "hoverSpeed": 5,
                        "globalPlanAltitudeMode": 1, "plannedHomePosition": PLAN_HOME, "items": items},
            "geoFence": {"version": 2, "circles": [], "polygons": []},
            "rallyPoints": {"version": 2, "points": []}}


def test_survey_plan_is_flattened_as_qgc_uploads_it(tmp_path):

    path = tmp_path / "survey.plan"
    path.write_text(json.dumps(qgc_survey_plan()))
    doc = read_mission_doc(path)
    items = doc.lists[0]
    assert doc.home == Home(*PLAN_HOME)
    waypoints = [it for it in items if it.command == Cmd.NAV_WAYPOINT]
    triggers = [it for it in items if it.command == Cmd.DO_SET_CAM_TRIGG_DIST]
    assert len(waypoints) == 22 and len(triggers) == 22 and len(items) == 1 + 44 + 2
    assert [it.seq for it in items] == list(range(len(items))) and items[0].current == 1
    assert items[0].command == Cmd.NAV_TAKEOFF and items[-1].command == Cmd.NAV_RETURN_TO_LAUNCH
    assert {it.param1 for it in triggers} == {30.0, 0.0} and all(it.frame == Frame.MISSION for it in triggers)
    assert check_items(items, 0) is None
    # the transect points land where the test put them (PX4's projection about home)
    p = item_position_enu(waypoints[1], doc.home)
    np.testing.assert_allclose(p, [20.0, 130.0, 30.0], atol=0.02)
    # round trip: written as simple items and read back identical
    out = tmp_path / "back.plan"
    write_mission(out, items, home=doc.home)
    again = read_mission_doc(out)
    assert again.lists[0] == items and again.home == doc.home


def _plan_with(*items, home=PLAN_HOME):
    doc = qgc_survey_plan()
    doc["mission"]["items"] = list(items)
    doc["mission"]["plannedHomePosition"] = home
    return doc


def _survey_with(**changes):
    s, _ = qgc_survey(1, n_transects=2)
    inner = changes.pop("inner", {})
    s.update(changes)
    s["TransectStyleComplexItem"].update(inner)
    return s


@pytest.mark.parametrize("doc, words", [
    (_plan_with(_survey_with(inner={"Items": []})), "mission.items[0] (survey).TransectStyleComplexItem.Items: the survey is empty"),
    (_plan_with(_survey_with(version=3)), "mission.items[0] (survey): survey version 3 not supported"),
    (_plan_with(_survey_with(version=9)), "survey version 9 not supported"),
    (_plan_with(_survey_with(complexItemType="fwLandingPattern")), "fixed-wing/VTOL landing patterns"),
    (_plan_with(_survey_with(complexItemType="spiral")), "unknown complex item type"),
    (_plan_with(_survey_with(inner={"version": 7})), "TransectStyleComplexItem.version"),
    (_plan_with({k: v for k, v in _survey_with().items() if k != "TransectStyleComplexItem"}), "TransectStyleComplexItem"),
    (_plan_with(_survey_with(inner={"Items": [qgc_simple(1, 16, 10, [0, 0, 0, None, 47.4, 8.5, 30])]})),
     "Items[0].frame: frame 10 (terrain altitude)"),
    (_plan_with(qgc_simple(1, 16, 3, [0, 0, 0, None, 47.4, 8.5, 30], altitude_mode=3)),
     "mission.items[0].AltitudeMode: altitude mode 3 (calculated above terrain) needs terrain data"),
    (_plan_with(qgc_simple(1, 16, 10, [0, 0, 0, None, 47.4, 8.5, 30], altitude_mode=4)), "mission.items[0].frame: frame 10"),
    (_plan_with(qgc_simple(1, 16, 0, [0, 0, 0, None, 47.4, 8.5, 30], altitude_mode=1)), "AltitudeMode 1 (relative) but frame 0"),
    (_plan_with(qgc_simple(1, 177, 2, [7, 1, 0, 0, 0, 0, 0])), "mission.items[0].params[0]: DO_JUMP target doJumpId 7"),
    (_plan_with(qgc_simple(1, 16, 3, [0, 0, 0, None, 47.4, 8.5, 30]), home=[47.4, 8.5]), "mission.plannedHomePosition"),
])
def test_broken_qgc_plans_name_the_item(tmp_path, doc, words):

    path = tmp_path / "bad.plan"
    path.write_text(json.dumps(doc))
    with pytest.raises(MissionFileError, match="bad.plan") as e:
        read_mission(path)
    assert words in str(e.value)


def test_plan_do_jump_names_the_target_by_doJumpId(tmp_path):
    """QGC writes a DO_JUMP's param1 as the target's doJumpId and uploads the target's seq."""

    lat0, lon0, _ = PLAN_HOME
    doc = _plan_with(qgc_simple(1, 22, 3, [0, 0, 0, None, lat0, lon0, 10], altitude_mode=1),
                     qgc_simple(2, 16, 3, [0, 0, 0, None, 47.3980, 8.5460, 10], altitude_mode=1),
                     qgc_simple(3, 177, 2, [2, 3, 0, 0, 0, 0, 0]),
                     qgc_simple(4, 21, 3, [0, 0, 0, None, 0, 0, 0], altitude_mode=1))
    path = tmp_path / "jump.plan"
    path.write_text(json.dumps(doc))
    items = read_mission(path)
    assert items[2].command == Cmd.DO_JUMP and items[2].param1 == 1.0 and items[2].param2 == 3.0
    assert check_items(items, 0) is None
    out = tmp_path / "back.plan"
    write_mission(out, items)
    written = json.loads(out.read_text())["mission"]["items"]
    assert written[2]["params"][0] == 2 and written[1]["doJumpId"] == 2
    assert read_mission(out) == items


def test_written_plan_has_what_qgc_requires(tmp_path):
    """Keys, types and versions QGC's PlanMasterController / MissionController / GeoFenceController
    / RallyPointController readers validate (QGC 4.x)."""

    out = tmp_path / "m.plan"
    items = sample_global()
    write_mission(out, items + [global_item(0, Cmd.NAV_RALLY_POINT, 47.398, 8.546, 20.0, mission_type=2)],
                  home=Home(*PLAN_HOME))
    doc = json.loads(out.read_text())
    assert doc["fileType"] == "Plan" and doc["version"] == 1 and isinstance(doc["groundStation"], str)
    m = doc["mission"]
    assert (m["version"], m["firmwareType"], m["vehicleType"]) == (2, 12, 2)
    assert isinstance(m["cruiseSpeed"], (int, float)) and isinstance(m["hoverSpeed"], (int, float))
    assert m["plannedHomePosition"] == PLAN_HOME
    for it, obj in zip(items, m["items"]):
        assert obj["type"] == "SimpleItem" and isinstance(obj["autoContinue"], bool)
        assert obj["command"] == it.command and obj["frame"] == it.frame and obj["doJumpId"] == it.seq + 1
        assert len(obj["params"]) == 7
        if is_positional(it):
            assert obj["AltitudeMode"] in (1, 2) and obj["Altitude"] == it.z and "AMSLAltAboveTerrain" in obj
        else:
            assert "AltitudeMode" not in obj
    assert doc["geoFence"]["version"] == 2 and doc["geoFence"]["polygons"] == [] and doc["geoFence"]["circles"] == []
    assert doc["rallyPoints"] == {"version": 2, "points": [[47.398, 8.546, 20.0]]}


def test_structure_scan_is_regenerated_as_qgc_does():
    """A 20 m square (clockwise), 10 m from the camera: the flight square is 40 m; 3 layers of
    5 waypoints each between the entrance and the exit, triggers on and off per layer."""
    lat0, lon0, _ = PLAN_HOME
    square = [(0, 0), (0, 20), (20, 20), (20, 0)]   # east, north: clockwise seen from above
    poly = [list(frames.enu_to_geodetic([e, n, 0], lat0, lon0, 0)[:2]) for e, n in square]
    obj = {"type": "ComplexItem", "complexItemType": "StructureScan", "version": 3, "polygon": poly,
           "EntranceAltitude": 25, "ScanBottomAlt": 0, "StructureHeight": 14, "Layers": 3, "GimbalPitch": -10,
           "StartFromTop": False,
           "CameraCalc": {"version": 2, "CameraName": "Manual (no camera specs)", "DistanceMode": 1,
                          "DistanceToSurface": 10, "AdjustedFootprintFrontal": 5, "AdjustedFootprintSide": 4}}
    items = structure_scan_items(obj)
    layers, n = 3, 4
    assert len(items) == layers * (n + 1 + 2) + 4            # QGC's lastSequenceNumber count
    home = Home(lat0, lon0, 0.0)
    wps = [item_position_enu(it, home) for it in items if it.command == Cmd.NAV_WAYPOINT]
    np.testing.assert_allclose(wps[0], [-10, -10, 25], atol=0.02)          # entrance at flight vertex 0
    np.testing.assert_allclose([w[:2] for w in wps[1:6]], [[-10, -10], [-10, 30], [30, 30], [30, -10], [-10, -10]], atol=0.02)
    assert [round(w[2], 3) for w in wps[1:-1:5]] == [2.5, 7.5, 12.5]     # layer altitudes
    assert items[1].command == Cmd.DO_SET_ROI_WPNEXT_OFFSET and (items[1].x, items[1].z) == (-10, 90.0)
    trig = [it.param1 for it in items if it.command == Cmd.DO_SET_CAM_TRIGG_DIST]
    assert trig == [4.0, 0.0] * layers
    assert items[-2].command == Cmd.DO_SET_ROI_NONE
    assert check_items([it.with_seq(k) for k, it in enumerate(items)], 0) is None


# --- QGC WPL files with a home line 0 ------------------------------------------------------------

HOME_LINE_WPL = """QGC WPL 110
0\t1\t0\t16\t0\t0\t0\t0\t47.3977420\t8.5455940\t488.0\t1
1\t0\t3\t22\t0\t0\t0\t0\t47.3977420\t8.5455940\t10.0\t1
2\t0\t3\t16\t0\t0\t0\t0\t47.3980000\t8.5460000\t12.0\t1
3\t0\t2\t177\t2\t2\t0\t0\t0\t0\t0\t1
4\t0\t3\t21\t0\t0\t0\t0\t47.3977420\t8.5455940\t0.0\t1
"""


def test_wpl_home_line_is_the_planned_home(tmp_path):
    path = tmp_path / "mp.waypoints"
    path.write_text(HOME_LINE_WPL)
    doc = read_mission_doc(path)
    assert doc.home == Home(47.397742, 8.545594, 488.0) and "planned home" in doc.notes[0]
    items = doc.lists[0]
    assert [it.command for it in items] == [22, 16, 177, 21] and [it.seq for it in items] == [0, 1, 2, 3]
    assert items[0].current == 1 and items[2].param1 == 1.0      # DO_JUMP to line 2 = item 1
    assert check_items(items, 0) is None
    # every line an item, as MAVProxy's `wp load` sends them: the frame-0 home line is accepted
    every = read_mission_doc(path, wpl_line0="item").lists[0]
    assert len(every) == 5 and every[0].frame == Frame.GLOBAL and every[0].z == 488.0
    assert check_items(every, 0) is None
    # written back with the home line, read back the same
    out = tmp_path / "back.waypoints"
    write_mission(out, items, home=doc.home)
    assert out.read_text().splitlines()[1].split("\t")[:4] == ["0", "1", "0", "16"]
    again = read_mission_doc(out)
    assert again.lists[0] == items and again.home == doc.home


def test_wpl_without_home_line_keeps_every_line(tmp_path):
    """A file MAVProxy `wp save`d from a PX4 has no home line: line 0 is the first item."""
    path = tmp_path / "px4.waypoints"
    write_mission(path, sample_global())
    doc = read_mission_doc(path)
    assert doc.home is None and doc.lists[0] == sample_global()


# --- PX4's mission command set ---------------------------------------------------------------------

def _nav(cmd, frame=Frame.GLOBAL_RELATIVE_ALT_INT, z=10.0, **kw):
    return MissionItem(0, frame, int(cmd), x=473977420, y=85455940, z=z, **kw)


@pytest.mark.parametrize("item", [
    _nav(Cmd.NAV_WAYPOINT, param1=2.0, param2=1.5, param4=90.0),
    _nav(Cmd.NAV_WAYPOINT, frame=Frame.GLOBAL, z=500.0), _nav(Cmd.NAV_WAYPOINT, frame=Frame.GLOBAL_INT, z=500.0),
    _nav(Cmd.NAV_WAYPOINT, frame=Frame.GLOBAL_RELATIVE_ALT),
    _nav(Cmd.NAV_LOITER_UNLIM), _nav(Cmd.NAV_LOITER_TURNS, param1=2.0, param3=5.0), _nav(Cmd.NAV_LOITER_TIME, param1=4.0),
    _nav(Cmd.NAV_LAND, z=0.0), _nav(Cmd.NAV_TAKEOFF), _nav(Cmd.NAV_LOITER_TO_ALT, param1=0.0),
    _nav(Cmd.DO_SET_ROI_LOCATION), _nav(Cmd.DO_SET_ROI, param1=3.0),
    MissionItem(0, Frame.MISSION, Cmd.NAV_RETURN_TO_LAUNCH), MissionItem(0, Frame.MISSION, Cmd.NAV_DELAY, param1=5.0),
    MissionItem(0, Frame.MISSION, Cmd.NAV_DELAY, param1=-1, param2=13, param3=30, param4=0),
    MissionItem(0, Frame.MISSION, Cmd.CONDITION_DELAY, param1=3.0),
    MissionItem(0, Frame.MISSION, Cmd.CONDITION_YAW, param1=90.0, param2=20.0, param3=1.0, param4=0.0),
    MissionItem(0, Frame.MISSION, Cmd.DO_CHANGE_SPEED, param1=1, param2=5), MissionItem(0, Frame.MISSION, Cmd.DO_SET_ROI_NONE),
    MissionItem(0, Frame.MISSION, Cmd.DO_SET_ROI, param1=0.0),
    *[MissionItem(0, Frame.MISSION, int(c)) for c in sorted(INERT_CMDS) if c != Cmd.CONDITION_GATE],
    _nav(Cmd.CONDITION_GATE),
    MissionItem(0, Frame.MISSION, Cmd.IMAGE_START_CAPTURE, param2=2.0, param3=0.0),
    MissionItem(0, Frame.MISSION, Cmd.DO_SET_CAM_TRIGG_DIST, param1=30.0, param3=1.0),
    MissionItem(0, Frame.MISSION, Cmd.DO_SET_CAM_TRIGG_INTERVAL, param1=500.0),
    MissionItem(0, Frame.MISSION, Cmd.DO_SET_SERVO, param1=9, param2=1500),
    MissionItem(0, Frame.MISSION, Cmd.DO_SET_ACTUATOR, param1=0.5, param2=math.nan, param3=-1.0, param4=1.0),
    *[MissionItem(0, Frame.MISSION, int(c)) for c in sorted(PAYLOAD_CMDS)
      if c not in (Cmd.DO_SET_SERVO, Cmd.DO_SET_CAM_TRIGG_DIST)],
], ids=lambda it: f"{it.command}-f{it.frame}")
def test_px4_mission_commands_are_accepted(item):
    assert check_item(item) is None


@pytest.mark.parametrize("item, result, words", [
    (_nav(Cmd.NAV_SPLINE_WAYPOINT), MissionResult.UNSUPPORTED, "spline waypoints are not supported"),
    (MissionItem(0, Frame.MISSION, 31000), MissionResult.UNSUPPORTED, "not a mission command PX4 accepts"),
    (_nav(Cmd.NAV_VTOL_TAKEOFF), MissionResult.UNSUPPORTED, "VTOL"),
    (MissionItem(0, Frame.MISSION, Cmd.DO_SET_HOME, param1=1), MissionResult.UNSUPPORTED, "DO_SET_HOME"),
    (_nav(Cmd.NAV_WAYPOINT, frame=10), MissionResult.UNSUPPORTED_FRAME, "no terrain data"),
    (_nav(Cmd.NAV_WAYPOINT, frame=11), MissionResult.UNSUPPORTED_FRAME, "no terrain data"),
    (_nav(Cmd.NAV_WAYPOINT, frame=Frame.MISSION), MissionResult.UNSUPPORTED_FRAME, "NAV_WAYPOINT (16) in frame 2"),
    (_nav(Cmd.IMAGE_START_CAPTURE), MissionResult.UNSUPPORTED_FRAME, "needs MAV_FRAME_MISSION"),
    (_nav(Cmd.NAV_LOITER_TURNS, param1=0.0), MissionResult.INVALID_PARAM1, "turns"),
    (_nav(Cmd.NAV_WAYPOINT, param2=-1.0), MissionResult.INVALID_PARAM2, "acceptance radius"),
    (MissionItem(0, Frame.MISSION, Cmd.CONDITION_DELAY, param1=math.nan), MissionResult.INVALID_PARAM1, "delay"),
    (MissionItem(0, Frame.MISSION, Cmd.NAV_DELAY, param1=-1, param2=24), MissionResult.INVALID_PARAM2, "hour"),
    (MissionItem(0, Frame.MISSION, Cmd.CONDITION_YAW, param1=400.0), MissionResult.INVALID_PARAM1, "angle"),
    (MissionItem(0, Frame.MISSION, Cmd.DO_JUMP, param1=1.5, param2=1), MissionResult.INVALID_PARAM1, "jump target"),
    (MissionItem(0, Frame.MISSION, Cmd.DO_JUMP, param1=1, param2=-1), MissionResult.INVALID_PARAM2, "repeat count"),
    (MissionItem(0, Frame.MISSION, Cmd.DO_SET_ROI, param1=1.0), MissionResult.INVALID_PARAM1, "ROI mode"),
    (_nav(Cmd.DO_SET_ROI, param1=4.0), MissionResult.INVALID_PARAM1, "ROI mode"),
    (MissionItem(0, Frame.MISSION, Cmd.DO_SET_SERVO, param1=0, param2=1500), MissionResult.INVALID_PARAM1, "servo"),
    (MissionItem(0, Frame.MISSION, Cmd.DO_SET_CAM_TRIGG_DIST, param1=-3.0), MissionResult.INVALID_PARAM1, "trigger distance"),
    (_nav(Cmd.NAV_LOITER_TO_ALT, z=math.nan), MissionResult.INVALID_PARAM7, "altitude"),
    (MissionItem(0, Frame.MISSION, Cmd.NAV_FENCE_CIRCLE_INCLUSION, param1=5), MissionResult.UNSUPPORTED, "fence (1)"),
], ids=lambda v: str(v)[:40])
def test_px4_refusals_carry_a_reason(item, result, words):
    bad = check_item(item)
    assert bad is not None and bad.result == result and words in bad.reason, bad


def test_do_jump_list_checks():
    takeoff = _nav(Cmd.NAV_TAKEOFF)
    jump = lambda seq, target: MissionItem(seq, Frame.MISSION, Cmd.DO_JUMP, param1=target, param2=2)  # noqa: E731
    assert check_items([takeoff, jump(1, 0)], 0) is None
    for items, words in (([takeoff, jump(1, 2)], "outside the mission"), ([takeoff, jump(1, 1)], "itself"),
                         ([takeoff, jump(1, 2), jump(2, 0)], "another DO_JUMP")):
        bad = check_items(items, 0)
        assert bad is not None and bad.result == MissionResult.INVALID_PARAM1 and words in bad.reason


def test_command_classes_partition_the_accepted_set():
    assert NAV_CMDS.isdisjoint(PASSED_ON_CMDS) and PAYLOAD_CMDS.isdisjoint(INERT_CMDS)
    assert not (NAV_CMDS | PASSED_ON_CMDS) & set(REFUSED_CMDS)
    assert is_positional(_nav(Cmd.DO_SET_ROI_LOCATION)) and not is_positional(MissionItem(0, 2, Cmd.DO_SET_ROI))
    assert roi_kind(_nav(Cmd.DO_SET_ROI, param1=3.0)) == "location" and roi_kind(MissionItem(0, 2, Cmd.DO_SET_ROI)) == "none"
    # every positional command's position comes out in ENU, AMSL and relative alike
    for cmd in POSITIONAL_CMDS:
        rel = item_position_enu(_nav(cmd, z=10.0), HOME)
        amsl = item_position_enu(_nav(cmd, frame=Frame.GLOBAL, z=HOME.alt + 10.0), HOME)
        np.testing.assert_allclose(rel, amsl, atol=1e-9)
        assert rel[2] == pytest.approx(10.0)
