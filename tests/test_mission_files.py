"""models.mission: items, validation, wire conversion, QGC WPL 110 and .plan files."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from models import frames
from models.px4 import Cmd
from models.mission import (Frame, Home, MissionFileError, MissionItem, MissionResult, check_item,
                            check_items, enu_item, global_item, item_from_message, item_position_enu, item_to_message,
                            item_yaw, local_item, read_mission, read_mission_file, result_words, write_mission)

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
