"""Mission items as on the MAVLink wire, their validation, and the mission files.

Shared by the vehicle (sitl/mission_protocol.py), the companion (offboard/) and the tools.

`MissionItem` mirrors MISSION_ITEM_INT: x, y are degE7 ints for global frames and metres (NED,
as on the wire) for local frames. Files: QGC WPL 110 (`.waypoints`, `.txt`, one item per line)
and QGC `.plan` JSON (mission, geoFence, rallyPoints). Nothing here needs a socket.

The mission-frame boundary: items speak NED metres, lat/lon and headings clockwise from north;
quadgp inside speaks ENU and yaw anticlockwise from east. The conversion happens here and only
here, through ``models.frames``: `item_position_enu` and `item_yaw` (item -> ENU), `enu_item`
(ENU point and yaw -> a local or global item). Their callers: the mission reference builder
(offboard.reference.mission), the vehicle's mission execution (sitl/) and mission authoring
(tools/). Everyone else works with ENU positions and yaw and never sees an item's frame.
"""
from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field, fields, replace
from enum import IntEnum
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from . import frames
from .px4 import Cmd, cmd_name


# --- MAVLink enums used here (values from common.xml) ----------------------------------------

class MissionType(IntEnum):
    MISSION = 0
    FENCE = 1
    RALLY = 2
    ALL = 255


class MissionResult(IntEnum):
    """MAV_MISSION_RESULT."""
    ACCEPTED = 0
    ERROR = 1
    UNSUPPORTED_FRAME = 2
    UNSUPPORTED = 3
    NO_SPACE = 4
    INVALID = 5
    INVALID_PARAM1 = 6
    INVALID_PARAM2 = 7
    INVALID_PARAM3 = 8
    INVALID_PARAM4 = 9
    INVALID_PARAM5_X = 10
    INVALID_PARAM6_Y = 11
    INVALID_PARAM7 = 12
    INVALID_SEQUENCE = 13
    DENIED = 14
    OPERATION_CANCELLED = 15


_RESULT_WORDS = {
    MissionResult.ACCEPTED: "accepted",
    MissionResult.ERROR: "generic error / not accepting mission commands at all right now",
    MissionResult.UNSUPPORTED_FRAME: "coordinate frame is not supported",
    MissionResult.UNSUPPORTED: "command is not supported",
    MissionResult.NO_SPACE: "mission items exceed storage space (too many items)",
    MissionResult.INVALID: "one of the parameters has an invalid value",
    MissionResult.INVALID_PARAM1: "param1 has an invalid value",
    MissionResult.INVALID_PARAM2: "param2 has an invalid value",
    MissionResult.INVALID_PARAM3: "param3 has an invalid value",
    MissionResult.INVALID_PARAM4: "param4 has an invalid value",
    MissionResult.INVALID_PARAM5_X: "x / param5 (latitude or north) has an invalid value",
    MissionResult.INVALID_PARAM6_Y: "y / param6 (longitude or east) has an invalid value",
    MissionResult.INVALID_PARAM7: "z / param7 (altitude) has an invalid value",
    MissionResult.INVALID_SEQUENCE: "mission item received out of sequence",
    MissionResult.DENIED: "not accepting any mission commands from this communication partner",
    MissionResult.OPERATION_CANCELLED: "current mission operation cancelled",
}


def result_words(code: int) -> str:
    """MAV_MISSION_RESULT in words, e.g. 'MAV_MISSION_NO_SPACE (4): mission items exceed ...'."""
    try:
        r = MissionResult(int(code))
    except ValueError:
        return f"unknown MAV_MISSION_RESULT {int(code)}"
    return f"MAV_MISSION_{r.name} ({int(r)}): {_RESULT_WORDS[r]}"


class Frame(IntEnum):
    GLOBAL = 0
    LOCAL_NED = 1
    MISSION = 2
    GLOBAL_RELATIVE_ALT = 3
    LOCAL_ENU = 4
    GLOBAL_INT = 5
    GLOBAL_RELATIVE_ALT_INT = 6


GLOBAL_FRAMES = frozenset({0, 3, 5, 6, 10, 11})           # x, y are lat/lon
LOCAL_FRAMES = frozenset({1, 4, 7, 8, 9, 12, 20, 21})      # x, y are metres
RELATIVE_ALT_FRAMES = frozenset({Frame.GLOBAL_RELATIVE_ALT, Frame.GLOBAL_RELATIVE_ALT_INT})
AMSL_FRAMES = frozenset({Frame.GLOBAL, Frame.GLOBAL_INT})


# --- the mission command set ------------------------------------------------------------------
#
# What PX4's mission protocol stores for a multicopter (mavlink_mission.cpp
# parse_mavlink_mission_item), sorted by what quadgp does with each. docs/missions.md has the
# table beside PX4's behaviour.

# Flown: the vehicle's MISSION mode (sitl/navigator.py) and the offboard reference
# (offboard/reference/mission.py) act on these.
NAV_CMDS = frozenset({
    Cmd.NAV_WAYPOINT, Cmd.NAV_LOITER_UNLIM, Cmd.NAV_LOITER_TURNS, Cmd.NAV_LOITER_TIME,
    Cmd.NAV_RETURN_TO_LAUNCH, Cmd.NAV_LAND, Cmd.NAV_TAKEOFF, Cmd.NAV_LOITER_TO_ALT, Cmd.NAV_DELAY,
    Cmd.CONDITION_DELAY, Cmd.CONDITION_YAW, Cmd.DO_JUMP, Cmd.DO_CHANGE_SPEED, Cmd.DO_SET_ROI_LOCATION,
    Cmd.DO_SET_ROI_NONE, Cmd.DO_SET_ROI, Cmd.NAV_ROI,
})
# Payload: accepted, stored, reported when their turn comes (STATUSTEXT and the message a camera,
# gimbal or actuator manager would get), not flown.
PAYLOAD_CMDS = frozenset({
    Cmd.IMAGE_START_CAPTURE, Cmd.IMAGE_STOP_CAPTURE, Cmd.VIDEO_START_CAPTURE, Cmd.VIDEO_STOP_CAPTURE,
    Cmd.DO_CONTROL_VIDEO, Cmd.DO_DIGICAM_CONTROL, Cmd.DO_TRIGGER_CONTROL, Cmd.DO_MOUNT_CONFIGURE,
    Cmd.DO_MOUNT_CONTROL, Cmd.DO_SET_CAM_TRIGG_DIST, Cmd.DO_SET_CAM_TRIGG_INTERVAL, Cmd.OBLIQUE_SURVEY,
    Cmd.SET_CAMERA_MODE, Cmd.SET_CAMERA_ZOOM, Cmd.SET_CAMERA_FOCUS, Cmd.SET_CAMERA_SOURCE,
    Cmd.DO_GIMBAL_MANAGER_PITCHYAW, Cmd.DO_GIMBAL_MANAGER_CONFIGURE, Cmd.DO_SET_SERVO, Cmd.DO_SET_ACTUATOR,
    Cmd.DO_GRIPPER, Cmd.DO_WINCH,
})
# Markers PX4 stores that change nothing a quadgp multicopter flies: accepted, stored and reported
# at their turn as "no effect" (never silently dropped).
INERT_CMDS = frozenset({Cmd.DO_LAND_START, Cmd.CONDITION_DISTANCE, Cmd.DO_SET_ROI_WPNEXT_OFFSET, Cmd.CONDITION_GATE})
PASSED_ON_CMDS = PAYLOAD_CMDS | INERT_CMDS
# Commands that carry a position (x, y, z) in a global (or local NED) frame. DO_SET_ROI / NAV_ROI
# carry one in a global frame (ROI mode LOCATION) and none in MAV_FRAME_MISSION (ROI mode NONE).
POSITIONAL_CMDS = frozenset({
    Cmd.NAV_WAYPOINT, Cmd.NAV_LOITER_UNLIM, Cmd.NAV_LOITER_TURNS, Cmd.NAV_LOITER_TIME, Cmd.NAV_LAND,
    Cmd.NAV_TAKEOFF, Cmd.NAV_LOITER_TO_ALT, Cmd.DO_SET_ROI_LOCATION, Cmd.DO_SET_ROI, Cmd.NAV_ROI,
    Cmd.CONDITION_GATE,
})
# Positional commands the vehicle flies to (the others' positions are points to look at or markers).
FLY_TO_CMDS = frozenset({Cmd.NAV_WAYPOINT, Cmd.NAV_LOITER_UNLIM, Cmd.NAV_LOITER_TURNS, Cmd.NAV_LOITER_TIME,
                         Cmd.NAV_LAND, Cmd.NAV_TAKEOFF, Cmd.NAV_LOITER_TO_ALT})
ROI_CMDS = frozenset({Cmd.DO_SET_ROI_LOCATION, Cmd.DO_SET_ROI_NONE, Cmd.DO_SET_ROI, Cmd.NAV_ROI})
MISSION_CMDS = NAV_CMDS | PASSED_ON_CMDS
# Refused, with the reason the STATUSTEXT carries. PX4 refuses 82 (not in its parser); the VTOL
# items a multicopter cannot fly; DO_SET_HOME because quadgp's local frame is fixed at home.
REFUSED_CMDS: dict[int, str] = {
    Cmd.NAV_SPLINE_WAYPOINT: "spline waypoints are not supported (PX4 refuses command 82): use NAV_WAYPOINT (16)",
    Cmd.NAV_VTOL_TAKEOFF: "VTOL take-off on a multicopter: use NAV_TAKEOFF (22)",
    Cmd.NAV_VTOL_LAND: "VTOL landing on a multicopter: use NAV_LAND (21)",
    Cmd.DO_VTOL_TRANSITION: "VTOL transition on a multicopter: it has no fixed-wing mode",
    Cmd.DO_SET_HOME: "DO_SET_HOME in a mission is not supported: quadgp's local frame stays at the home it armed at",
}

MAV_ROI_NONE, MAV_ROI_WPNEXT, MAV_ROI_WPINDEX, MAV_ROI_LOCATION, MAV_ROI_TARGET = 0, 1, 2, 3, 4   # MAV_ROI

FENCE_CMDS = frozenset({Cmd.NAV_FENCE_RETURN_POINT, Cmd.NAV_FENCE_POLYGON_VERTEX_INCLUSION,
                        Cmd.NAV_FENCE_POLYGON_VERTEX_EXCLUSION, Cmd.NAV_FENCE_CIRCLE_INCLUSION,
                        Cmd.NAV_FENCE_CIRCLE_EXCLUSION})
RALLY_CMDS = frozenset({Cmd.NAV_RALLY_POINT})
SUPPORTED_CMDS = {
    MissionType.MISSION: MISSION_CMDS,
    MissionType.FENCE: FENCE_CMDS,
    MissionType.RALLY: RALLY_CMDS,
}
# Frames: positional mission items in the four global frames PX4 takes (0 and 5 AMSL, 3 and 6
# relative to home) and, a quadgp extension PX4 does not have, local NED (1: metres about home).
# Non-positional items only in MAV_FRAME_MISSION (2), as PX4. Terrain frames are refused: the
# vehicle has no terrain data. Fence and rally items: the global frames.
TERRAIN_FRAMES = frozenset({10, 11})
MISSION_POSITION_FRAMES = frozenset({Frame.GLOBAL, Frame.GLOBAL_RELATIVE_ALT, Frame.GLOBAL_INT,
                                     Frame.GLOBAL_RELATIVE_ALT_INT, Frame.LOCAL_NED})
GEO_POSITION_FRAMES = frozenset({Frame.GLOBAL, Frame.GLOBAL_RELATIVE_ALT, Frame.GLOBAL_INT,
                                 Frame.GLOBAL_RELATIVE_ALT_INT, Frame.LOCAL_NED})


def is_positional(item: "MissionItem") -> bool:
    """Whether the item carries a position: a positional command in a global or local frame
    (DO_SET_ROI in MAV_FRAME_MISSION is ROI_NONE and has none)."""
    return item.command in POSITIONAL_CMDS and item.frame != Frame.MISSION


def roi_kind(item: "MissionItem") -> str | None:
    """For an ROI item: "location" (look at the item's position) or "none" (stop looking);
    None for any other command. Deprecated DO_SET_ROI / NAV_ROI map onto the two by param1."""
    if item.command == Cmd.DO_SET_ROI_LOCATION:
        return "location"
    if item.command == Cmd.DO_SET_ROI_NONE:
        return "none"
    if item.command in (Cmd.DO_SET_ROI, Cmd.NAV_ROI):
        return "location" if is_positional(item) and int(item.param1) == MAV_ROI_LOCATION else "none"
    return None


MAX_LOCAL_DISTANCE = 100_000.0   # m; beyond this a local position is a typo, not a mission
MAX_ALTITUDE = 10_000.0          # m above home


# --- the item ---------------------------------------------------------------------------------

def _key(v):
    """NaN compares equal to NaN in item equality (unset params are NaN on the wire)."""
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return v


@dataclass(frozen=True, eq=False)
class MissionItem:
    seq: int
    frame: int
    command: int
    current: int = 0
    autocontinue: int = 1
    param1: float = 0.0
    param2: float = 0.0
    param3: float = 0.0
    param4: float = 0.0
    x: int | float = 0       # degE7 int (global frames), metres float (local), raw int (MISSION)
    y: int | float = 0
    z: float = 0.0           # m: relative or AMSL altitude (global), down (local NED)
    mission_type: int = 0

    def _tuple(self) -> tuple:
        return tuple(_key(getattr(self, f.name)) for f in fields(self))

    def __eq__(self, other) -> bool:
        if not isinstance(other, MissionItem):
            return NotImplemented
        return self._tuple() == other._tuple()

    def __hash__(self) -> int:
        return hash(self._tuple())

    @property
    def params(self) -> tuple[float, float, float, float]:
        return (self.param1, self.param2, self.param3, self.param4)

    @property
    def is_global(self) -> bool:
        return self.frame in GLOBAL_FRAMES

    @property
    def is_local(self) -> bool:
        return self.frame in LOCAL_FRAMES

    @property
    def lat_deg(self) -> float:
        return self.x / 1e7

    @property
    def lon_deg(self) -> float:
        return self.y / 1e7

    def with_seq(self, seq: int, current: int | None = None) -> "MissionItem":
        return replace(self, seq=seq, current=self.current if current is None else current)


def global_item(seq: int, command: int, lat: float, lon: float, alt: float, *, params=(0.0, 0.0, 0.0, math.nan),
                frame: int = Frame.GLOBAL_RELATIVE_ALT_INT, current: int = 0, mission_type: int = 0) -> MissionItem:
    """Convenience constructor taking degrees."""
    p = tuple(float(v) for v in params) + (0.0,) * (4 - len(params))
    return MissionItem(seq, int(frame), int(command), current, 1, *p[:4], x=int(round(lat * 1e7)),
                       y=int(round(lon * 1e7)), z=float(alt), mission_type=int(mission_type))


def local_item(seq: int, command: int, north: float, east: float, down: float, *, params=(0.0, 0.0, 0.0, math.nan),
               current: int = 0) -> MissionItem:
    p = tuple(float(v) for v in params) + (0.0,) * (4 - len(params))
    return MissionItem(seq, int(Frame.LOCAL_NED), int(command), current, 1, *p[:4], x=float(north),
                       y=float(east), z=float(down), mission_type=0)


# --- validation -------------------------------------------------------------------------------

@dataclass(frozen=True)
class Rejection:
    """Why an item or a list was refused: the MAV_MISSION_RESULT to answer and a reason."""
    result: MissionResult
    reason: str

    def __str__(self) -> str:
        return f"{self.reason} [{result_words(self.result)}]"


def _finite(v) -> bool:
    return isinstance(v, (int, float)) and math.isfinite(v)


def _check_position(item: MissionItem) -> Rejection | None:
    if item.frame in GLOBAL_FRAMES:
        if not isinstance(item.x, int) or not -900_000_000 <= item.x <= 900_000_000:
            return Rejection(MissionResult.INVALID_PARAM5_X, f"item {item.seq}: latitude {item.x} degE7 out of range")
        if not isinstance(item.y, int) or not -1_800_000_000 <= item.y <= 1_800_000_000:
            return Rejection(MissionResult.INVALID_PARAM6_Y, f"item {item.seq}: longitude {item.y} degE7 out of range")
    else:
        if not _finite(item.x) or abs(item.x) > MAX_LOCAL_DISTANCE:
            return Rejection(MissionResult.INVALID_PARAM5_X, f"item {item.seq}: north {item.x} m not finite or too far")
        if not _finite(item.y) or abs(item.y) > MAX_LOCAL_DISTANCE:
            return Rejection(MissionResult.INVALID_PARAM6_Y, f"item {item.seq}: east {item.y} m not finite or too far")
    return None


def _height(item: MissionItem) -> float:
    """Height above home implied by z (relative and local frames only)."""
    return -item.z if item.frame in LOCAL_FRAMES else item.z


def _nan_or(v, ok) -> bool:
    return isinstance(v, float) and math.isnan(v) or (_finite(v) and ok(v))


def _integer(v) -> bool:
    return _finite(v) and float(v).is_integer()


# Per command: (param index 1..4, predicate, what the value must be). A param not listed must be
# finite or NaN (NaN = "unset" on the wire); infinities are refused for every command.
_PARAM_RULES: dict[int, tuple[tuple[int, Callable, str], ...]] = {
    Cmd.NAV_WAYPOINT: ((1, lambda v: _finite(v) and v >= 0, "hold time (s) must be >= 0"),
                       (2, lambda v: _nan_or(v, lambda x: x >= 0), "acceptance radius (m) must be >= 0 or NaN")),
    Cmd.NAV_LOITER_TURNS: ((1, lambda v: _finite(v) and v > 0, "number of turns must be > 0"),),
    Cmd.NAV_LOITER_TIME: ((1, lambda v: _finite(v) and v >= 0, "loiter time (s) must be >= 0"),),
    Cmd.NAV_LOITER_TO_ALT: ((1, lambda v: _nan_or(v, lambda x: x in (0, 1)), "heading required must be 0 or 1"),),
    Cmd.NAV_DELAY: ((1, lambda v: _finite(v) and (v >= 0 or v == -1), "delay (s) must be >= 0 (or -1: wait for the time of day in param2..4)"),),
    Cmd.CONDITION_DELAY: ((1, lambda v: _finite(v) and v >= 0, "delay (s) must be >= 0"),),
    Cmd.CONDITION_YAW: ((1, lambda v: _finite(v) and -360 <= v <= 360, "angle (deg) must be in -360..360"),
                        (2, lambda v: _nan_or(v, lambda x: x >= 0), "yaw rate (deg/s) must be >= 0 (0: default)"),
                        (3, lambda v: _nan_or(v, lambda x: x in (-1, 0, 1)), "direction must be -1, 0 or 1"),
                        (4, lambda v: _nan_or(v, lambda x: x in (0, 1)), "relative must be 0 (absolute) or 1 (relative)")),
    Cmd.DO_JUMP: ((1, lambda v: _integer(v) and v >= 0, "jump target must be an item number >= 0"),
                  (2, lambda v: _integer(v) and 0 <= v <= 65535, "repeat count must be an integer 0..65535 (PX4 has no endless jump)")),
    Cmd.DO_CHANGE_SPEED: ((1, lambda v: _finite(v) and v in (0, 1, 2, 3), "speed type must be 0..3"),
                          (2, lambda v: _finite(v) and (v > 0 or v in (-1, -2)), "speed (m/s) must be > 0 (or -1 no change, -2 default)")),
    Cmd.DO_SET_CAM_TRIGG_DIST: ((1, lambda v: _finite(v) and v >= 0, "trigger distance (m) must be >= 0 (0 stops)"),),
    Cmd.DO_SET_CAM_TRIGG_INTERVAL: ((1, lambda v: _nan_or(v, lambda x: x >= 0 or x == -1), "trigger cycle (ms) must be >= 0 (-1: unchanged)"),),
    Cmd.IMAGE_START_CAPTURE: ((2, lambda v: _nan_or(v, lambda x: x >= 0), "interval (s) must be >= 0"),
                              (3, lambda v: _nan_or(v, lambda x: x >= 0 and float(x).is_integer()), "image count must be an integer >= 0")),
    Cmd.DO_SET_SERVO: ((1, lambda v: _integer(v) and v >= 1, "servo instance must be an integer >= 1"),
                       (2, lambda v: _finite(v) and v >= 0, "PWM (us) must be >= 0")),
    Cmd.DO_SET_ACTUATOR: tuple((k, lambda v: _nan_or(v, lambda x: -1 <= x <= 1), f"actuator {k} must be in -1..1 or NaN")
                               for k in (1, 2, 3, 4)),
}


def _check_nav_delay_time(item: MissionItem) -> Rejection | None:
    if item.command != Cmd.NAV_DELAY or item.param1 != -1:
        return None
    for k, (v, hi, name) in enumerate(((item.param2, 23, "hour"), (item.param3, 59, "minute"), (item.param4, 59, "second"))):
        if not (_integer(v) and 0 <= v <= hi):
            return Rejection(MissionResult(MissionResult.INVALID_PARAM2 + k), f"item {item.seq}: NAV_DELAY {name} {v} must be 0..{hi}")
    return None


def _check_mission_params(item: MissionItem) -> Rejection | None:
    c = item.command
    for k, ok, what in _PARAM_RULES.get(c, ()):
        v = item.params[k - 1]
        if not ok(v):
            return Rejection(MissionResult(MissionResult.INVALID_PARAM1 + k - 1),
                             f"item {item.seq}: {cmd_name(c)} param{k} = {v}: {what}")
    bad = _check_nav_delay_time(item)
    if bad:
        return bad
    for k, v in enumerate(item.params, start=1):
        if not (math.isnan(v) or _finite(v)):
            return Rejection(MissionResult(MissionResult.INVALID_PARAM1 + k - 1), f"item {item.seq}: param{k} {v} must be finite or NaN")
    if c in (Cmd.DO_SET_ROI, Cmd.NAV_ROI):
        mode = item.param1
        want = (MAV_ROI_LOCATION, MAV_ROI_NONE) if is_positional(item) else (MAV_ROI_NONE,)
        if not (_finite(mode) and mode in want):
            return Rejection(MissionResult.INVALID_PARAM1, f"item {item.seq}: {cmd_name(c)} ROI mode {mode} not supported "
                             f"(use {' or '.join(str(w) for w in want)}; or DO_SET_ROI_LOCATION 195 / DO_SET_ROI_NONE 197)")
    if is_positional(item) and c != Cmd.NAV_LAND:
        if not _finite(item.z) or abs(item.z) > MAX_ALTITUDE:
            return Rejection(MissionResult.INVALID_PARAM7, f"item {item.seq}: altitude {item.z} m not finite or too large")
        relative = item.frame in RELATIVE_ALT_FRAMES or item.frame == Frame.LOCAL_NED
        if relative and c in FLY_TO_CMDS and _height(item) < 0:
            return Rejection(MissionResult.INVALID_PARAM7, f"item {item.seq}: altitude {_height(item)} m is below home")
        if relative and c == Cmd.NAV_TAKEOFF and _height(item) <= 0:
            return Rejection(MissionResult.INVALID_PARAM7, f"item {item.seq}: take-off altitude must be above home")
    return None


def _check_fence_params(item: MissionItem) -> Rejection | None:
    c, p1 = item.command, item.param1
    if c in (Cmd.NAV_FENCE_POLYGON_VERTEX_INCLUSION, Cmd.NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
        if not (_finite(p1) and p1 >= 3 and float(p1).is_integer()):
            return Rejection(MissionResult.INVALID_PARAM1, f"item {item.seq}: polygon vertex count {p1} must be an integer >= 3")
    if c in (Cmd.NAV_FENCE_CIRCLE_INCLUSION, Cmd.NAV_FENCE_CIRCLE_EXCLUSION):
        if not (_finite(p1) and p1 > 0):
            return Rejection(MissionResult.INVALID_PARAM1, f"item {item.seq}: circle radius {p1} m must be > 0")
    return None


def _check_mission_frame(item: MissionItem) -> Rejection | None:
    """Mission items: the frame against the command, as PX4's parser pairs them."""
    c, f = item.command, item.frame
    if f in TERRAIN_FRAMES:
        return Rejection(MissionResult.UNSUPPORTED_FRAME, f"item {item.seq}: frame {f} (terrain altitude) not supported: "
                         "the vehicle has no terrain data; use frame 3/6 (relative to home) or 0/5 (AMSL)")
    if c in (Cmd.DO_SET_ROI, Cmd.NAV_ROI) and f == Frame.MISSION:
        return None
    if c in POSITIONAL_CMDS:
        if f not in MISSION_POSITION_FRAMES:
            return Rejection(MissionResult.UNSUPPORTED_FRAME, f"item {item.seq}: {cmd_name(c)} in frame {f} not supported "
                             f"(use {sorted(int(x) for x in MISSION_POSITION_FRAMES)})")
        return _check_position(item)
    if f != Frame.MISSION:
        return Rejection(MissionResult.UNSUPPORTED_FRAME, f"item {item.seq}: {cmd_name(c)} has no position and needs "
                         f"MAV_FRAME_MISSION (2), got frame {f}")
    return None


def check_item(item: MissionItem, mission_type: int | None = None) -> Rejection | None:
    """Whether the vehicle can store this item; None if it can.

    mission_type is the type of the transfer it arrived in (defaults to the item's own).
    List-level checks (DO_JUMP targets, fence polygons) are in check_items.
    """
    mtype = item.mission_type if mission_type is None else mission_type
    if item.mission_type != mtype:
        return Rejection(MissionResult.ERROR, f"item {item.seq}: mission_type {item.mission_type} in a type-{mtype} transfer")
    if mtype not in SUPPORTED_CMDS:
        return Rejection(MissionResult.UNSUPPORTED, f"mission type {mtype} is not supported (0 mission, 1 fence, 2 rally)")
    if item.command not in SUPPORTED_CMDS[MissionType(mtype)]:
        if mtype == MissionType.MISSION and item.command in REFUSED_CMDS:
            why = REFUSED_CMDS[item.command]
        elif mtype == MissionType.MISSION and item.command in FENCE_CMDS | RALLY_CMDS:
            why = "a fence/rally command belongs in a fence (1) or rally (2) upload"
        elif mtype == MissionType.MISSION:
            why = "not a mission command PX4 accepts for a multicopter (see docs/missions.md)"
        else:
            why = f"not supported in mission type {mtype}"
        return Rejection(MissionResult.UNSUPPORTED, f"item {item.seq}: {cmd_name(item.command)}: {why}")
    if item.autocontinue not in (0, 1):
        return Rejection(MissionResult.INVALID, f"item {item.seq}: autocontinue must be 0 or 1")
    if mtype == MissionType.MISSION:
        bad = _check_mission_frame(item)
    elif item.frame not in GEO_POSITION_FRAMES:
        bad = Rejection(MissionResult.UNSUPPORTED_FRAME, f"item {item.seq}: frame {item.frame} not supported "
                        f"(use {sorted(int(f) for f in GEO_POSITION_FRAMES)})")
    else:
        bad = _check_position(item)
    if bad:
        return bad
    for i, p in enumerate(item.params):
        if isinstance(p, float) and math.isinf(p):
            return Rejection(MissionResult(MissionResult.INVALID_PARAM1 + i), f"item {item.seq}: param{i + 1} is infinite")
    if mtype == MissionType.MISSION:
        return _check_mission_params(item)
    if mtype == MissionType.FENCE:
        return _check_fence_params(item)
    return None


def check_items(items: Sequence[MissionItem], mission_type: int) -> Rejection | None:
    """Whole-list checks on top of check_item: seq 0..n-1, DO_JUMP targets inside the mission
    and not the jump itself, complete fence polygons."""
    for i, it in enumerate(items):
        if it.seq != i:
            return Rejection(MissionResult.INVALID_SEQUENCE, f"item at position {i} has seq {it.seq}")
        bad = check_item(it, mission_type)
        if bad:
            return bad
    if mission_type == MissionType.MISSION:
        return _check_jumps(items)
    if mission_type == MissionType.FENCE:
        return _check_polygons(items)
    return None


def _check_jumps(items: Sequence[MissionItem]) -> Rejection | None:
    for it in items:
        if it.command != Cmd.DO_JUMP:
            continue
        target = int(it.param1)
        if target >= len(items):
            return Rejection(MissionResult.INVALID_PARAM1, f"item {it.seq}: DO_JUMP target {target} is outside the mission "
                             f"(items 0..{len(items) - 1})")
        if target == it.seq:
            return Rejection(MissionResult.INVALID_PARAM1, f"item {it.seq}: DO_JUMP jumps to itself")
        if items[target].command == Cmd.DO_JUMP:
            return Rejection(MissionResult.INVALID_PARAM1, f"item {it.seq}: DO_JUMP target {target} is another DO_JUMP")
    return None


def _check_polygons(items: Sequence[MissionItem]) -> Rejection | None:
    i = 0
    while i < len(items):
        it = items[i]
        if it.command in (Cmd.NAV_FENCE_POLYGON_VERTEX_INCLUSION, Cmd.NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
            n = int(it.param1)
            group = items[i:i + n]
            if len(group) < n or any(g.command != it.command or g.param1 != it.param1 for g in group):
                return Rejection(MissionResult.INVALID_PARAM1, f"item {it.seq}: polygon of {n} vertices is incomplete")
            i += n
        else:
            i += 1
    return None


# --- MAVLink messages <-> items ---------------------------------------------------------------

def _f32(v) -> float:
    """Round to float32 as the wire does, so a stored item equals what a download returns."""
    return float(np.float32(v))


def item_from_message(msg) -> MissionItem:
    """MissionItem from a MISSION_ITEM_INT or (float) MISSION_ITEM message.

    Raises ValueError with the MAV_MISSION_RESULT to answer in .args[1] when a float-variant
    coordinate cannot be represented (NaN latitude, ...).
    """
    is_int = msg.get_type() == "MISSION_ITEM_INT"
    frame = int(msg.frame)
    x, y = msg.x, msg.y
    if frame in GLOBAL_FRAMES:
        if not is_int:
            if not math.isfinite(x):
                raise ValueError(f"item {msg.seq}: latitude {x} is not a number", MissionResult.INVALID_PARAM5_X)
            if not math.isfinite(y):
                raise ValueError(f"item {msg.seq}: longitude {y} is not a number", MissionResult.INVALID_PARAM6_Y)
            x, y = round(x * 1e7), round(y * 1e7)
        x, y = int(x), int(y)
    elif frame in LOCAL_FRAMES:
        # MISSION_ITEM_INT carries local positions as m * 1e4; the float variant as metres.
        x, y = (x / 1e4, y / 1e4) if is_int else (_f32(x), _f32(y))
    else:
        x, y = (int(x), int(y)) if is_int else (_f32(x), _f32(y))
    return MissionItem(seq=int(msg.seq), frame=frame, command=int(msg.command), current=int(msg.current),
                       autocontinue=int(msg.autocontinue), param1=_f32(msg.param1), param2=_f32(msg.param2),
                       param3=_f32(msg.param3), param4=_f32(msg.param4), x=x, y=y, z=_f32(msg.z),
                       mission_type=int(getattr(msg, "mission_type", 0) or 0))


def _int32(v) -> int:
    return max(-2**31, min(2**31 - 1, int(round(v))))


def item_to_message(item: MissionItem, target_system: int, target_component: int, int_variant: bool = True):
    """The MISSION_ITEM_INT (or float MISSION_ITEM) message object for an item."""
    from pymavlink.dialects.v20 import common as mav
    p = (item.param1, item.param2, item.param3, item.param4)
    if int_variant:
        if item.frame in LOCAL_FRAMES:
            x, y = _int32(item.x * 1e4), _int32(item.y * 1e4)
        else:
            x, y = _int32(item.x), _int32(item.y)
        return mav.MAVLink_mission_item_int_message(target_system, target_component, item.seq, item.frame,
                                                    item.command, item.current, item.autocontinue, *p, x, y,
                                                    item.z, item.mission_type)
    if item.frame in GLOBAL_FRAMES:
        x, y = item.x / 1e7, item.y / 1e7
    else:
        x, y = float(item.x), float(item.y)
    return mav.MAVLink_mission_item_message(target_system, target_component, item.seq, item.frame, item.command,
                                            item.current, item.autocontinue, *p, x, y, item.z, item.mission_type)


# --- the mission-frame boundary: item <-> internal ENU ------------------------------------------

@dataclass(frozen=True)
class Home:
    lat: float   # deg
    lon: float   # deg
    alt: float   # m AMSL


def as_downloaded(items: Sequence[MissionItem]) -> list[MissionItem]:
    """The items as a mission download returns them: each packed into its MISSION_ITEM_INT
    message and decoded again (local positions quantised to 0.1 mm, params float32)."""
    from pymavlink.dialects.v20 import common as mav
    link = mav.MAVLink(None)
    return [item_from_message(link.decode(bytearray(item_to_message(it, 1, 1).pack(link)))) for it in items]


def item_position_enu(item: MissionItem, home: Home) -> np.ndarray | None:
    """The item's position in the internal local ENU frame around home (m), or None if it has none.

    Every positional command (``is_positional``: the fly-to commands, LOITER_TO_ALT, the ROI
    location, ...) in frames 0/5 (AMSL: taken relative to home.alt), 3/6 (height above home) and
    1 (local NED about home). Lat/lon go through PX4's projection (models.frames).
    A global NAV_TAKEOFF or NAV_LAND at lat = lon = 0 means "where the vehicle is" (the
    ArduPilot/MAVProxy convention): east and north are NaN then, for the caller to fill in.
    """
    if not is_positional(item):
        return None
    if item.frame == Frame.LOCAL_NED:
        return frames.ned_to_enu([float(item.x), float(item.y), float(item.z)])
    if item.frame not in GLOBAL_FRAMES:
        raise ValueError(f"item {item.seq}: frame {item.frame} has no defined position")
    alt = home.alt + item.z if item.frame in RELATIVE_ALT_FRAMES else item.z
    if item.command in (Cmd.NAV_TAKEOFF, Cmd.NAV_LAND) and item.x == 0 and item.y == 0:
        return np.array([math.nan, math.nan, alt - home.alt])
    return frames.geodetic_to_enu(item.lat_deg, item.lon_deg, alt, home.lat, home.lon, home.alt)


def item_yaw(item: MissionItem) -> float:
    """The item's heading (param4, deg clockwise from north) as internal yaw (rad, anticlockwise
    from east); NaN if it has none (PX4: NaN = "use the yaw mode")."""
    return frames.heading_deg_to_yaw(item.param4) if math.isfinite(item.param4) else math.nan


def enu_item(seq: int, command: int, p_enu, *, frame: int = Frame.LOCAL_NED, home: Home | None = None,
             params=(0.0, 0.0, 0.0), yaw: float = math.nan) -> MissionItem:
    """The item at internal ENU point p_enu (m about home) with heading ``yaw`` (rad, internal;
    NaN: none), in a local (LOCAL_NED) or global frame (lat/lon about ``home``; the relative
    frames take the height above home, the AMSL ones home.alt + up). ``params``: param1..3."""
    p = [float(v) for v in p_enu]
    prm = (*(float(v) for v in params), frames.yaw_to_heading_deg(yaw) if math.isfinite(yaw) else math.nan)
    if frame == Frame.LOCAL_NED:
        north, east, down = frames.enu_to_ned(p)
        return local_item(seq, command, north, east, down, params=prm)
    if frame not in GLOBAL_FRAMES:
        raise ValueError(f"item {seq}: frame {frame} is neither local NED nor global")
    if home is None:
        raise ValueError(f"item {seq}: a global frame needs home")
    lat, lon, alt = frames.enu_to_geodetic(p, home.lat, home.lon, home.alt)
    return global_item(seq, command, lat, lon, p[2] if frame in RELATIVE_ALT_FRAMES else alt, params=prm, frame=frame)


# --- files ------------------------------------------------------------------------------------

class MissionFileError(ValueError):
    """A mission file that cannot be read or written; the message names the file, line or field."""


@dataclass
class MissionFile:
    """What a mission file holds: the item lists by mission type, the planned home if the file
    gives one (.plan plannedHomePosition, a WPL home line 0), and notes for the user."""
    lists: dict[int, list[MissionItem]]
    home: Home | None = None
    notes: list[str] = field(default_factory=list)


WPL_HEADER = "QGC WPL 110"
WPL_SUFFIXES = (".waypoints", ".txt")
PLAN_SUFFIXES = (".plan",)


def file_format(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix in WPL_SUFFIXES:
        return "wpl"
    if suffix in PLAN_SUFFIXES:
        return "plan"
    raise MissionFileError(f"{path}: unknown mission file type {suffix!r}; use .waypoints/.txt (QGC WPL 110) or .plan")


def read_mission(path, mission_type: int = MissionType.MISSION) -> list[MissionItem]:
    """Items of one mission type from a .waypoints/.txt or .plan file (seq 0..n-1).

    A WPL file holds one list: its items are given `mission_type`. A .plan file holds all
    three; the requested one is returned (possibly empty).
    """
    return read_mission_file(path, default_type=mission_type).get(int(mission_type), [])


def read_mission_file(path, default_type: int = MissionType.MISSION, wpl_line0: str = "auto") -> dict[int, list[MissionItem]]:
    """All item lists in a file, by mission type (see read_mission_doc)."""
    return read_mission_doc(path, default_type, wpl_line0).lists


def read_mission_doc(path, default_type: int = MissionType.MISSION, wpl_line0: str = "auto") -> MissionFile:
    """A mission file: its item lists by type, its planned home, notes (MissionFile).

    ``wpl_line0`` (QGC WPL files): "auto" takes line 0 for the planned home when it looks like
    one (NAV_WAYPOINT, frame 0 GLOBAL with AMSL altitude, current = 1: what QGC, Mission Planner
    and MAVProxy's ArduPilot files carry), as QGC does, and does not upload it; "home" always,
    "item" never (every line an item, as MAVProxy's `wp load` uploads them).
    """
    path = Path(path)
    fmt = file_format(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise MissionFileError(f"{path}: cannot read: {e}") from e
    if fmt == "wpl":
        return parse_wpl_file(text, str(path), int(default_type), wpl_line0)
    return parse_plan_file(text, str(path))


def write_mission(path, items: Sequence[MissionItem], home: Home | None = None) -> None:
    """Write items (for .plan any mix of mission types; for WPL a single type) to path.

    ``home``: the .plan's plannedHomePosition; for a WPL file, a home line 0 as QGC and Mission
    Planner write it (the items follow from line 1; read_mission_doc takes it off again)."""
    path = Path(path)
    fmt = file_format(path)
    by_type = split_by_type(items)
    if fmt == "wpl":
        if len(by_type) > 1:
            raise MissionFileError(f"{path}: a QGC WPL file holds one list, got mission types {sorted(by_type)}; use a .plan file")
        text = format_wpl(items, home)
    else:
        text = format_plan(by_type, home)
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)   # never leave a half-written mission file behind
    except OSError as e:
        raise MissionFileError(f"{path}: cannot write: {e}") from e


def split_by_type(items: Iterable[MissionItem]) -> dict[int, list[MissionItem]]:
    out: dict[int, list[MissionItem]] = {}
    for it in items:
        out.setdefault(int(it.mission_type), []).append(it)
    return out


# QGC WPL 110 ---------------------------------------------------------------------------------

_WPL_FIELDS = ("index", "current", "frame", "command", "param1", "param2", "param3", "param4",
               "x/lat", "y/lon", "z/alt", "autocontinue")


def _num(text: str, where: str, name: str, conv: Callable = float):
    try:
        v = float(text)
    except ValueError:
        raise MissionFileError(f"{where}: field {name!r} is {text!r}, not a number") from None
    if conv is int:
        if not math.isfinite(v) or not v.is_integer():
            raise MissionFileError(f"{where}: field {name!r} is {text!r}, not an integer")
        return int(v)
    return v


def _coord_from_file(value: float, frame: int, where: str, name: str):
    """A file's x/y (degrees for global frames, metres for local) to the item's representation."""
    if frame in GLOBAL_FRAMES:
        if not math.isfinite(value):
            raise MissionFileError(f"{where}: field {name!r} is {value}, a global coordinate must be a number")
        return int(round(value * 1e7))
    if frame in LOCAL_FRAMES:
        return _f32(value)
    return int(round(value)) if math.isfinite(value) else 0


def is_wpl_home_line(item: MissionItem) -> bool:
    """Whether a WPL line 0 is a planned home as QGC, Mission Planner and MAVProxy write it:
    NAV_WAYPOINT in MAV_FRAME_GLOBAL (AMSL altitude), current = 1."""
    return (item.seq == 0 and item.command == Cmd.NAV_WAYPOINT and item.frame == Frame.GLOBAL
            and item.current == 1 and item.mission_type == MissionType.MISSION)


def parse_wpl_file(text: str, source: str = "<text>", mission_type: int = 0, line0: str = "auto") -> MissionFile:
    """A QGC WPL 110 file, with its home line 0 handled as ``line0`` says (read_mission_doc):
    a home line becomes the planned home, the other items move up by one (seq and DO_JUMP
    targets, as QGC shifts them when it uploads to a PX4)."""
    if line0 not in ("auto", "home", "item"):
        raise ValueError(f"line0 {line0!r}: use auto, home or item")
    items = parse_wpl(text, source, mission_type)
    if not items or line0 == "item" or (line0 == "auto" and not is_wpl_home_line(items[0])):
        return MissionFile({int(mission_type): items})
    first = items[0]
    if first.frame not in GLOBAL_FRAMES or first.frame in RELATIVE_ALT_FRAMES:
        raise MissionFileError(f"{source}:2: line 0 as home needs a global AMSL frame (0 or 5), has frame {first.frame}")
    home = Home(first.lat_deg, first.lon_deg, float(first.z))
    rest = []
    for it in items[1:]:
        it = it.with_seq(it.seq - 1, current=int(it.seq == 1))
        if it.command == Cmd.DO_JUMP and math.isfinite(it.param1):
            if it.param1 < 1:
                raise MissionFileError(f"{source}: item {it.seq + 1}: DO_JUMP to line 0, the planned home")
            it = replace(it, param1=it.param1 - 1)
        rest.append(it)
    note = (f"{source}: line 0 ({home.lat:.7f}, {home.lon:.7f}, {home.alt:g} m AMSL) is the planned home "
            "(QGC/Mission Planner convention): not uploaded; use --wpl-line0 item to upload it as MAVProxy does")
    return MissionFile({int(mission_type): rest}, home, [note])


def parse_wpl(text: str, source: str = "<text>", mission_type: int = 0) -> list[MissionItem]:
    """Every line of a QGC WPL 110 file as an item (MAVProxy's reading; see parse_wpl_file)."""
    lines = text.splitlines()
    if not lines or lines[0].strip() != WPL_HEADER:
        first = lines[0].strip() if lines else ""
        raise MissionFileError(f"{source}:1: expected the header {WPL_HEADER!r}, found {first!r}")
    items: list[MissionItem] = []
    for lineno, line in enumerate(lines[1:], start=2):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        where = f"{source}:{lineno}"
        parts = line.split()
        if len(parts) != 12:
            raise MissionFileError(f"{where}: expected 12 tab-separated fields ({', '.join(_WPL_FIELDS)}), found {len(parts)}")
        index, current, frame, command = (_num(parts[i], where, _WPL_FIELDS[i], int) for i in range(4))
        if index != len(items):
            raise MissionFileError(f"{where}: index {index}, expected {len(items)} (indices must count up from 0)")
        p = [_f32(_num(parts[i], where, _WPL_FIELDS[i])) for i in range(4, 8)]
        x = _coord_from_file(_num(parts[8], where, "x/lat"), frame, where, "x/lat")
        y = _coord_from_file(_num(parts[9], where, "y/lon"), frame, where, "y/lon")
        z = _f32(_num(parts[10], where, "z/alt"))
        autocontinue = _num(parts[11], where, "autocontinue", int)
        items.append(MissionItem(index, frame, command, current, autocontinue, *p, x=x, y=y, z=z,
                                 mission_type=mission_type))
    return items


def _fmt(v) -> str:
    if isinstance(v, int):
        return str(v)
    v = float(v)
    if math.isnan(v):
        return "nan"
    return repr(v)


def _coord_to_file(v, frame: int) -> str:
    if frame in GLOBAL_FRAMES:
        return f"{int(v) / 1e7:.7f}"   # degE7 ints print exactly with 7 decimals
    return _fmt(v)


def format_wpl(items: Sequence[MissionItem], home: Home | None = None) -> str:
    """QGC WPL 110 text; with ``home`` a home line 0 first (NAV_WAYPOINT, frame 0, AMSL, current 1)
    and the items from line 1, DO_JUMP targets counted in lines as QGC and Mission Planner do."""
    out = [WPL_HEADER]
    shift = 0
    if home is not None:
        out.append("\t".join(["0", "1", "0", "16", "0", "0", "0", "0", f"{home.lat:.7f}", f"{home.lon:.7f}",
                              _fmt(float(home.alt)), "1"]))
        shift = 1
    for it in items:
        params = list(it.params)
        if shift and it.command == Cmd.DO_JUMP and math.isfinite(it.param1):
            params[0] = it.param1 + shift
        cols = [str(it.seq + shift), str(0 if shift else it.current), str(it.frame), str(it.command),
                *(_fmt(p) for p in params), _coord_to_file(it.x, it.frame), _coord_to_file(it.y, it.frame),
                _fmt(it.z), str(it.autocontinue)]
        out.append("\t".join(cols))
    return "\n".join(out) + "\n"


# QGC .plan -----------------------------------------------------------------------------------

def _plan_error(source: str, where: str, what: str) -> MissionFileError:
    return MissionFileError(f"{source}: {where}: {what}")


def _plan_float(v, source: str, where: str) -> float:
    if v is None:
        return math.nan    # QGC writes unset params as null
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _plan_error(source, where, f"{v!r} is not a number")
    return float(v)


def parse_plan(text: str, source: str = "<text>") -> dict[int, list[MissionItem]]:
    """The item lists of a QGC .plan, by mission type (see parse_plan_file)."""
    return parse_plan_file(text, source).lists


def parse_plan_file(text: str, source: str = "<text>") -> MissionFile:
    """A QGC .plan as QGC itself reads it and uploads it to a PX4: SimpleItems as they are,
    ComplexItems flattened into the items QGC uploads (survey and corridor scan: their stored
    ``TransectStyleComplexItem.Items``; structure scan: regenerated as QGC does, since QGC stores
    no items for it), DO_JUMP targets resolved from ``doJumpId``, ``plannedHomePosition`` kept
    as the planned home (not an item: QGC does not upload it to PX4)."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as e:
        raise MissionFileError(f"{source}:{e.lineno}:{e.colno}: not valid JSON: {e.msg}") from None
    if not isinstance(doc, dict) or doc.get("fileType") != "Plan":
        raise _plan_error(source, "top level", 'not a QGC plan (expected an object with "fileType": "Plan")')
    if doc.get("version") != 1:
        raise _plan_error(source, "version", f"plan version {doc.get('version')!r} unsupported (expected 1)")
    mission = doc.get("mission")
    if not isinstance(mission, dict):
        raise _plan_error(source, "mission", 'missing the "mission" object')
    if mission.get("version") != 2:
        raise _plan_error(source, "mission.version", f"{mission.get('version')!r} unsupported (expected 2)")
    home = _plan_home(mission.get("plannedHomePosition"), source)
    items, notes = _PlanItems(source).read(mission.get("items"))
    out = {int(MissionType.MISSION): items}
    if doc.get("geoFence") is not None:
        out[int(MissionType.FENCE)] = _plan_fence_items(doc["geoFence"], source)
    if doc.get("rallyPoints") is not None:
        out[int(MissionType.RALLY)] = _plan_rally_items(doc["rallyPoints"], source)
    return MissionFile(out, home, notes)


def _plan_home(raw, source: str) -> Home | None:
    if raw is None:
        return None
    where = "mission.plannedHomePosition"
    if not isinstance(raw, list) or len(raw) != 3:
        raise _plan_error(source, where, "must be [lat, lon, alt AMSL]")
    lat, lon, alt = (_plan_float(v, source, where) for v in raw)
    if not (math.isfinite(lat) and -90 <= lat <= 90 and math.isfinite(lon) and -180 <= lon <= 180):
        raise _plan_error(source, where, f"[{lat}, {lon}] is not a latitude/longitude")
    if not math.isfinite(alt):
        alt = 0.0    # QGC writes 0 when it knows no home altitude
    return Home(lat, lon, alt)


# QGC's altitude modes (QGroundControlQmlGlobal::AltMode) on SimpleItems
ALT_MODE_MIXED, ALT_MODE_RELATIVE, ALT_MODE_AMSL, ALT_MODE_CALC_ABOVE_TERRAIN, ALT_MODE_TERRAIN_FRAME, ALT_MODE_NONE = range(6)
# Complex item types and the versions of them QGC's current reader takes (and that store items)
_COMPLEX_VERSIONS = {"survey": (4, 5), "CorridorScan": (3,), "StructureScan": (3,)}


class _PlanItems:
    """Reads mission.items of a .plan into the flat list QGC uploads."""

    def __init__(self, source: str):
        self.source = source
        self.items: list[MissionItem] = []
        self.notes: list[str] = []
        self.jump_ids: dict[int, int] = {}         # doJumpId of a top-level SimpleItem -> its seq
        self.jumps: list[tuple[int, str]] = []     # (seq of a DO_JUMP, where)

    def error(self, where: str, what: str) -> MissionFileError:
        return _plan_error(self.source, where, what)

    def read(self, raw) -> tuple[list[MissionItem], list[str]]:
        if not isinstance(raw, list):
            raise self.error("mission.items", "must be a list")
        for i, obj in enumerate(raw):
            where = f"mission.items[{i}]"
            if not isinstance(obj, dict):
                raise self.error(where, "must be an object")
            kind = obj.get("type")
            if kind == "SimpleItem":
                self.simple(obj, where, top_level=True)
            elif kind == "ComplexItem":
                self.complex(obj, where)
            else:
                raise self.error(where, f"type {kind!r} not supported (QGC writes \"SimpleItem\" or \"ComplexItem\")")
        self.resolve_jumps()
        return self.items, self.notes

    def simple(self, obj: dict, where: str, top_level: bool) -> None:
        if obj.get("type", "SimpleItem") != "SimpleItem":
            raise self.error(where, f"type {obj.get('type')!r}: a complex item's Items must be SimpleItems")
        for key in ("command", "frame", "params", "autoContinue"):
            if key not in obj:
                raise self.error(where, f'missing "{key}"')
        cmd, frame, params = obj["command"], obj["frame"], obj["params"]
        for key, v in (("command", cmd), ("frame", frame)):
            if isinstance(v, bool) or not isinstance(v, int):
                raise self.error(f"{where}.{key}", f"{v!r} is not an integer")
        if frame in TERRAIN_FRAMES:
            raise self.error(f"{where}.frame", f"frame {frame} (terrain altitude) cannot be flown: the vehicle has no "
                             "terrain data; in QGC set the altitude mode to Relative or AMSL")
        if not isinstance(params, list) or len(params) != 7:
            raise self.error(f"{where}.params", "must be a list of 7 numbers (null for unset)")
        p = [_plan_float(v, self.source, f"{where}.params[{k}]") for k, v in enumerate(params)]
        if "AltitudeMode" in obj:
            self.check_altitude_mode(obj, where, cmd, frame)
        seq = len(self.items)
        x = _coord_from_file(p[4], frame, f"{self.source}: {where}", "params[4]")
        y = _coord_from_file(p[5], frame, f"{self.source}: {where}", "params[5]")
        self.items.append(MissionItem(seq, frame, cmd, int(seq == 0), int(bool(obj["autoContinue"])),
                                      *(_f32(v) for v in p[:4]), x=x, y=y, z=_f32(p[6]), mission_type=0))
        if top_level:
            jid = obj.get("doJumpId")
            if isinstance(jid, int) and not isinstance(jid, bool):
                self.jump_ids.setdefault(jid, seq)
            if cmd == Cmd.DO_JUMP:
                self.jumps.append((seq, where))

    def check_altitude_mode(self, obj: dict, where: str, cmd: int, frame: int) -> None:
        mode = obj["AltitudeMode"]
        if isinstance(mode, bool) or not isinstance(mode, int) or not 0 <= mode <= 5:
            raise self.error(f"{where}.AltitudeMode", f"{mode!r} is not a QGC altitude mode (0..5)")
        if mode == ALT_MODE_CALC_ABOVE_TERRAIN:
            raise self.error(f"{where}.AltitudeMode", "altitude mode 3 (calculated above terrain) needs terrain data, "
                             "which quadgp does not have; in QGC set the altitude mode to Relative or AMSL")
        if mode == ALT_MODE_TERRAIN_FRAME:
            raise self.error(f"{where}.AltitudeMode", "altitude mode 4 (terrain frame, MAV_FRAME_GLOBAL_TERRAIN_ALT) "
                             "needs terrain data, which quadgp does not have; use Relative or AMSL")
        if cmd in POSITIONAL_CMDS and frame != Frame.MISSION:
            want = {ALT_MODE_RELATIVE: RELATIVE_ALT_FRAMES, ALT_MODE_AMSL: AMSL_FRAMES}.get(mode)
            if want is not None and frame not in want:
                raise self.error(where, f"AltitudeMode {mode} ({'relative' if mode == ALT_MODE_RELATIVE else 'AMSL'}) "
                                 f"but frame {frame}: they must agree ({'3/6' if mode == ALT_MODE_RELATIVE else '0/5'})")

    def complex(self, obj: dict, where: str) -> None:
        ctype = obj.get("complexItemType")
        name = f"{where} ({ctype})"
        if ctype not in _COMPLEX_VERSIONS:
            why = ("fixed-wing/VTOL landing patterns are not for a multicopter"
                   if ctype in ("fwLandingPattern", "vtolLandingPattern") else "unknown complex item type")
            raise self.error(name, f"complexItemType {ctype!r}: {why} (quadgp flattens survey, CorridorScan and StructureScan)")
        version = obj.get("version")
        if version not in _COMPLEX_VERSIONS[ctype]:
            old = ctype == "survey" and version in (2, 3)
            raise self.error(name, f"{ctype} version {version!r} not supported (QGC's current reader takes "
                             f"{' or '.join(map(str, _COMPLEX_VERSIONS[ctype]))})"
                             + ("; this old survey stores no items: open and save it again in QGC" if old else ""))
        if ctype == "StructureScan":
            first = len(self.items)
            for k, it in enumerate(structure_scan_items(obj, self.source, name)):
                self.items.append(replace(it, seq=first + k, current=int(first + k == 0)))
            self.notes.append(f"{name}: regenerated {len(self.items) - first} items from the structure polygon as QGC does")
            return
        inner = obj.get("TransectStyleComplexItem")
        if not isinstance(inner, dict):
            raise self.error(name, 'missing the "TransectStyleComplexItem" object')
        if inner.get("version", 1) not in (1, 2):
            raise self.error(f"{name}.TransectStyleComplexItem.version", f"{inner.get('version')!r} not supported (expected 2)")
        raw = inner.get("Items")
        if not isinstance(raw, list):
            raise self.error(f"{name}.TransectStyleComplexItem.Items", "missing: QGC stores the items it uploads here")
        if not raw:
            raise self.error(f"{name}.TransectStyleComplexItem.Items", f"the {ctype} is empty (no items): "
                             "draw its area in QGC so that it has transects, or remove it")
        for k, sub in enumerate(raw):
            sub_where = f"{name}.TransectStyleComplexItem.Items[{k}]"
            if not isinstance(sub, dict):
                raise self.error(sub_where, "must be an object")
            self.simple(sub, sub_where, top_level=False)

    def resolve_jumps(self) -> None:
        """QGC's DO_JUMP param1 names the target's doJumpId; on the wire it is the target's seq."""
        for seq, where in self.jumps:
            it = self.items[seq]
            jid = it.param1
            if not (math.isfinite(jid) and float(jid).is_integer() and int(jid) in self.jump_ids):
                raise self.error(f"{where}.params[0]", f"DO_JUMP target doJumpId {jid} is not the doJumpId of a "
                                 "SimpleItem in this mission")
            self.items[seq] = replace(it, param1=float(self.jump_ids[int(jid)]))


def _plan_number(obj: dict, key: str, source: str, where: str) -> float:
    v = obj.get(key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise _plan_error(source, f"{where}.{key}", f"{v!r}: must be a number")
    return float(v)


def _offset_polygon(en: list[tuple[float, float]], distance: float) -> list[tuple[float, float]]:
    """QGC's QGCMapPolygon::offset in its tangent plane (x east, y north): every edge moved by
    ``distance`` to its left (outwards for QGC's clockwise polygons), new vertex i where the moved
    edges i-1 and i meet."""
    n = len(en)
    edges = []
    for i in range(n):
        (x1, y1), (x2, y2) = en[i], en[(i + 1) % n]
        dx, dy = x2 - x1, y2 - y1
        length = math.hypot(dx, dy)
        if length == 0.0:
            raise ValueError(f"vertices {i} and {(i + 1) % n} coincide")
        ox, oy = -dy / length * distance, dx / length * distance
        edges.append(((x1 + ox, y1 + oy), (x2 + ox, y2 + oy)))
    out = []
    for i in range(n):
        (p1, p2), (q1, q2) = edges[i - 1], edges[i]
        d1 = (p2[0] - p1[0], p2[1] - p1[1])
        d2 = (q2[0] - q1[0], q2[1] - q1[1])
        den = d1[0] * d2[1] - d1[1] * d2[0]
        if abs(den) < 1e-12:
            raise ValueError(f"edges {i - 1 if i else n - 1} and {i} are parallel: no vertex")
        t = ((q1[0] - p1[0]) * d2[1] - (q1[1] - p1[1]) * d2[0]) / den
        out.append((p1[0] + t * d1[0], p1[1] + t * d1[1]))
    return out


def structure_scan_items(obj: dict, source: str = "<text>", where: str = "StructureScan") -> list[MissionItem]:
    """The items QGC uploads for a StructureScan complex item (QGC stores none in the plan: it
    regenerates them from the structure polygon, StructureScanComplexItem::appendMissionItems):
    the flight polygon is the structure polygon offset outwards by CameraCalc.DistanceToSurface;
    an entrance waypoint at its vertex 0 (EntranceAltitude), DO_SET_ROI_WPNEXT_OFFSET (gimbal
    pitch, yaw offset 90 deg), then per layer the polygon's vertices and back to the first (the
    camera triggering every AdjustedFootprintSide metres from the first vertex on), the trigger
    stopped; DO_SET_ROI_NONE and the exit waypoint at the entrance. Layers as QGC recomputes them
    on load: ceil((StructureHeight - ScanBottomAlt) / AdjustedFootprintFrontal), at least 1.
    All waypoints are relative to home (frame 3)."""
    calc = obj.get("CameraCalc")
    if not isinstance(calc, dict):
        raise _plan_error(source, where, 'missing the "CameraCalc" object')
    dist = _plan_number(calc, "DistanceToSurface", source, f"{where}.CameraCalc")
    frontal = _plan_number(calc, "AdjustedFootprintFrontal", source, f"{where}.CameraCalc")
    side = _plan_number(calc, "AdjustedFootprintSide", source, f"{where}.CameraCalc")
    entrance = _plan_number(obj, "EntranceAltitude", source, where)
    bottom = _plan_number(obj, "ScanBottomAlt", source, where)
    height = _plan_number(obj, "StructureHeight", source, where)
    pitch = _plan_number(obj, "GimbalPitch", source, where)
    from_top = obj.get("StartFromTop")
    if not isinstance(from_top, bool):
        raise _plan_error(source, f"{where}.StartFromTop", f"{from_top!r}: must be true or false")
    if frontal <= 0:
        raise _plan_error(source, f"{where}.CameraCalc.AdjustedFootprintFrontal", f"{frontal} m: the layer height must be > 0")
    poly = obj.get("polygon")
    if not isinstance(poly, list) or len(poly) < 3:
        raise _plan_error(source, f"{where}.polygon", "the structure scan is empty: it needs a polygon of at least 3 vertices")
    verts = [_latlon(v, source, f"{where}.polygon[{k}]") for k, v in enumerate(poly)]
    lat0, lon0 = verts[0][0] / 1e7, verts[0][1] / 1e7
    en = [tuple(frames.geodetic_to_enu(la / 1e7, lo / 1e7, 0.0, lat0, lon0, 0.0)[:2]) for la, lo in verts]
    try:
        flight = _offset_polygon(en, dist)
    except ValueError as e:
        raise _plan_error(source, f"{where}.polygon", f"cannot offset the polygon by {dist} m: {e}") from None
    flight_ll = [frames.enu_to_geodetic((e, n, 0.0), lat0, lon0, 0.0)[:2] for e, n in flight]
    layers = max(math.ceil(max(height - bottom, 0.0) / frontal), 1)
    out: list[MissionItem] = []

    def wp(lat, lon, alt):
        out.append(global_item(len(out), Cmd.NAV_WAYPOINT, lat, lon, alt, params=(0.0, 0.0, 0.0, math.nan),
                               frame=Frame.GLOBAL_RELATIVE_ALT))

    def cmd(command, p1=0.0, p2=0.0, p3=0.0, p4=0.0, x=0, y=0, z=0.0):
        out.append(MissionItem(len(out), int(Frame.MISSION), int(command), 0, 1, _f32(p1), _f32(p2), _f32(p3), _f32(p4),
                               x=int(round(x)), y=int(round(y)), z=_f32(z)))
    wp(*flight_ll[0], entrance)
    cmd(Cmd.DO_SET_ROI_WPNEXT_OFFSET, x=pitch, y=0, z=90.0)
    half = frontal / 2.0
    alt = height - half if from_top else bottom + half
    for _ in range(layers):
        for k in range(len(flight_ll) + 1):
            wp(*flight_ll[k % len(flight_ll)], alt)
            if k == 0:
                cmd(Cmd.DO_SET_CAM_TRIGG_DIST, side, 0.0, 1.0)
        cmd(Cmd.DO_SET_CAM_TRIGG_DIST, 0.0, 0.0, 0.0)
        alt += -frontal if from_top else frontal
    cmd(Cmd.DO_SET_ROI_NONE)
    wp(*flight_ll[0], entrance)
    return out


def _latlon(v, source: str, where: str) -> tuple[int, int]:
    if not isinstance(v, list) or len(v) < 2:
        raise _plan_error(source, where, "must be [lat, lon]")
    lat, lon = (_plan_float(c, source, where) for c in v[:2])
    if not (math.isfinite(lat) and math.isfinite(lon)):
        raise _plan_error(source, where, "lat/lon must be numbers")
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def _plan_fence_items(fence, source: str) -> list[MissionItem]:
    if not isinstance(fence, dict):
        raise _plan_error(source, "geoFence", "must be an object")
    items: list[MissionItem] = []

    def add(cmd, p1, x, y):
        items.append(MissionItem(len(items), int(Frame.GLOBAL), int(cmd), 0, 1, float(p1), 0.0, 0.0, 0.0,
                                 x=x, y=y, z=0.0, mission_type=int(MissionType.FENCE)))
    for i, poly in enumerate(fence.get("polygons") or []):
        where = f"geoFence.polygons[{i}]"
        if not isinstance(poly, dict) or not isinstance(poly.get("polygon"), list):
            raise _plan_error(source, where, 'must be an object with "polygon": [[lat, lon], ...]')
        verts = poly["polygon"]
        if len(verts) < 3:
            raise _plan_error(source, where, f"a polygon needs at least 3 vertices, has {len(verts)}")
        cmd = Cmd.NAV_FENCE_POLYGON_VERTEX_INCLUSION if poly.get("inclusion", True) else Cmd.NAV_FENCE_POLYGON_VERTEX_EXCLUSION
        for k, v in enumerate(verts):
            add(cmd, len(verts), *_latlon(v, source, f"{where}.polygon[{k}]"))
    for i, circ in enumerate(fence.get("circles") or []):
        where = f"geoFence.circles[{i}]"
        c = circ.get("circle") if isinstance(circ, dict) else None
        if not isinstance(c, dict):
            raise _plan_error(source, where, 'must be an object with "circle": {"center": [lat, lon], "radius": r}')
        radius = _plan_float(c.get("radius"), source, f"{where}.circle.radius")
        if not radius > 0:
            raise _plan_error(source, f"{where}.circle.radius", f"{radius} must be > 0")
        cmd = Cmd.NAV_FENCE_CIRCLE_INCLUSION if circ.get("inclusion", True) else Cmd.NAV_FENCE_CIRCLE_EXCLUSION
        add(cmd, _f32(radius), *_latlon(c.get("center"), source, f"{where}.circle.center"))
    return items


def _plan_rally_items(rally, source: str) -> list[MissionItem]:
    if not isinstance(rally, dict):
        raise _plan_error(source, "rallyPoints", "must be an object")
    items = []
    for i, pt in enumerate(rally.get("points") or []):
        where = f"rallyPoints.points[{i}]"
        if not isinstance(pt, list) or len(pt) != 3:
            raise _plan_error(source, where, "must be [lat, lon, alt]")
        x, y = _latlon(pt, source, where)
        alt = _plan_float(pt[2], source, where)
        items.append(MissionItem(len(items), int(Frame.GLOBAL_RELATIVE_ALT), int(Cmd.NAV_RALLY_POINT), 0, 1,
                                 0.0, 0.0, 0.0, 0.0, x=x, y=y, z=_f32(alt), mission_type=int(MissionType.RALLY)))
    return items


def _json_num(v):
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def _plan_params(it: MissionItem) -> list:
    if it.frame in GLOBAL_FRAMES:
        x, y = int(it.x) / 1e7, int(it.y) / 1e7
    else:
        x, y = it.x, it.y
    return [_json_num(float(v)) for v in it.params] + [_json_num(x), _json_num(y), _json_num(float(it.z))]


def _fence_to_plan(items: Sequence[MissionItem]) -> dict:
    polygons, circles, i = [], [], 0
    while i < len(items):
        it = items[i]
        if it.frame not in GLOBAL_FRAMES:
            raise MissionFileError(f"fence item {it.seq}: a .plan geoFence needs a global frame, got {it.frame}")
        if it.command in (Cmd.NAV_FENCE_POLYGON_VERTEX_INCLUSION, Cmd.NAV_FENCE_POLYGON_VERTEX_EXCLUSION):
            n = max(1, int(it.param1))
            polygons.append({"inclusion": it.command == Cmd.NAV_FENCE_POLYGON_VERTEX_INCLUSION, "version": 1,
                             "polygon": [[v.x / 1e7, v.y / 1e7] for v in items[i:i + n]]})
            i += n
            continue
        if it.command in (Cmd.NAV_FENCE_CIRCLE_INCLUSION, Cmd.NAV_FENCE_CIRCLE_EXCLUSION):
            circles.append({"inclusion": it.command == Cmd.NAV_FENCE_CIRCLE_INCLUSION, "version": 1,
                            "circle": {"center": [it.x / 1e7, it.y / 1e7], "radius": float(it.param1)}})
        else:
            raise MissionFileError(f"fence item {it.seq}: command {it.command} cannot be written to a .plan geoFence")
        i += 1
    return {"version": 2, "polygons": polygons, "circles": circles}


def _default_home(mission: Sequence[MissionItem]) -> list[float]:
    for it in mission:
        if it.frame in GLOBAL_FRAMES and it.command in FLY_TO_CMDS and (it.x or it.y):
            return [it.x / 1e7, it.y / 1e7, 0.0]
    return [0.0, 0.0, 0.0]


def _plan_simple_item(it: MissionItem) -> dict:
    """A mission item as QGC's SimpleMissionItem saves it: doJumpId = seq + 1 and a DO_JUMP's
    param1 naming its target's doJumpId; the altitude keys for items with a global position
    (AltitudeMode 1 relative for frames 3/6, 2 AMSL for 0/5)."""
    params = _plan_params(it)
    if it.command == Cmd.DO_JUMP and math.isfinite(it.param1):
        params[0] = float(it.param1) + 1
    obj = {"type": "SimpleItem", "autoContinue": bool(it.autocontinue), "command": int(it.command),
           "doJumpId": it.seq + 1, "frame": int(it.frame), "params": params}
    if is_positional(it) and it.frame in GLOBAL_FRAMES:
        obj["AltitudeMode"] = ALT_MODE_RELATIVE if it.frame in RELATIVE_ALT_FRAMES else ALT_MODE_AMSL
        obj["Altitude"] = _json_num(float(it.z))
        obj["AMSLAltAboveTerrain"] = None
    return obj


def format_plan(by_type: dict[int, list[MissionItem]], home: Home | None = None) -> str:
    """A QGC .plan of these lists, with the keys and versions QGC's reader requires (top level
    version 1, mission version 2 for PX4 multicopters, geoFence version 2, rallyPoints version 2);
    plannedHomePosition from ``home`` (else the first global waypoint, altitude 0)."""
    mission = by_type.get(int(MissionType.MISSION), [])
    for t in by_type:
        if t not in (0, 1, 2):
            raise MissionFileError(f"mission type {t} cannot be written to a .plan file")
    items = [_plan_simple_item(it) for it in mission]
    planned_home = [home.lat, home.lon, home.alt] if home else _default_home(mission)
    for it in by_type.get(int(MissionType.RALLY), []):
        if it.frame not in GLOBAL_FRAMES:
            raise MissionFileError(f"rally item {it.seq}: a .plan rally point needs a global frame, got {it.frame}")
    doc = {
        "fileType": "Plan", "version": 1, "groundStation": "quadgp",
        "mission": {"version": 2, "firmwareType": 12, "vehicleType": 2, "cruiseSpeed": 15, "hoverSpeed": 5,
                    "globalPlanAltitudeMode": 1, "plannedHomePosition": planned_home, "items": items},
        "geoFence": _fence_to_plan(by_type.get(int(MissionType.FENCE), [])),
        "rallyPoints": {"version": 2, "points": [[it.x / 1e7, it.y / 1e7, float(it.z)]
                                                 for it in by_type.get(int(MissionType.RALLY), [])]},
    }
    return json.dumps(doc, indent=4, allow_nan=False) + "\n"
