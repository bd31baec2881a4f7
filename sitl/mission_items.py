"""How the vehicle's MISSION mode flies each stored item: one small handler per command.

The navigator (sitl.navigator) owns the mission run and calls `fly(nav, item, limits)` every tick
for the current item. A handler returns the position controller's (target, limits), or None when
the item finished at once (the navigator then goes straight on to the next item, in the same tick).
What a handler needs of the navigator is the `Nav` protocol below. Internal ENU/FLU, time in us.

As PX4's navigator (mission.cpp, mission_block.cpp) where the issue is silent:
- a DO_JUMP is never the current item and never "reached": it sends the mission to its target
  (param1, a seq) while its own jump count is below its repeat count (param2), counting each jump;
  the counts belong to the run (a new upload or a restart of a finished mission resets them);
- NAV_LOITER_UNLIM is never reached: the vehicle stays there until the current item is set or the
  mode changes;
- items that are not navigation (camera, gimbal, servo, ...) are passed on, not flown: reported as a
  STATUSTEXT and as the COMMAND_LONG a camera / gimbal / servo component gets, then the next item.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from models import frames
from models.mission import FLY_TO_CMDS, INERT_CMDS, PASSED_ON_CMDS, Home, item_position_enu, item_yaw, roi_kind
from models.px4 import Cmd, Severity

from .position_controller import Limits, Target

TAKEOFF_DONE_M = 0.15           # within this of the take-off altitude: take-off complete
ALT_ACC_RAD = 0.8               # m, PX4 NAV_MC_ALT_RAD: vertical acceptance of a multicopter waypoint
YAW_ACC_RAD = math.radians(12)  # PX4 MIS_YAW_ERR: a waypoint's heading counts as reached within this
TURN_DONE = math.radians(3)     # CONDITION_YAW: the turn is done within this of the goal
DEFAULT_YAW_RATE = 45.0         # deg/s, PX4 MPC_YAWRAUTO_MAX: CONDITION_YAW with param2 = 0
LOITER_LAT_ACC = 1.0            # m/s^2: LOITER_TURNS circles at min(cruise, sqrt(this * radius))
MAX_JUMP_CHAIN = 10             # PX4 _max_jump_iteration: DO_JUMPs followed in a row in one tick

# MAV_COMPONENT ids payload commands are addressed to (common.xml)
COMP_CAMERA = 100
COMP_SERVO = 140
COMP_GIMBAL = 154
GIMBAL_CMDS = frozenset({195, 196, 197, 201, 204, 205, 1000, 1001})     # ROI, mount, gimbal manager
SERVO_CMDS = frozenset({181, 182, 183, 184, 187})                      # relay, servo, actuator


@dataclass
class MissionRun:
    """Progress through the stored mission (the current item index lives in the MissionServer)."""
    started: bool = False
    complete: bool = False
    item_seq: int = -1                 # the item the fields below belong to
    target: np.ndarray | None = None
    reached_at_us: int | None = None   # position reached (hold timers run from here)
    started_us: int = 0                # when the current item became current
    phase: str = ""                    # "takeoff" (implicit, from the ground), "approach", ...
    cruise: float | None = None        # DO_CHANGE_SPEED overrides, m/s (None: the parameters)
    climb: float | None = None
    descent: float | None = None
    heading: float | None = None       # the last commanded yaw (rad, ENU): NaN-yaw items keep it
    roi: np.ndarray | None = None      # DO_SET_ROI_LOCATION point (ENU): the vehicle faces it
    jumps: dict[int, int] = field(default_factory=dict)   # DO_JUMP seq -> jumps done
    turn: tuple = ()                   # per-item state (CONDITION_YAW ramp, LOITER_TURNS angles)


@dataclass(frozen=True)
class PassedOn:
    """A payload item passed on: the COMMAND_LONG for the component that does it."""
    seq: int
    command: int
    target_component: int
    params: tuple[float, ...]          # param1..7 (5..7: lat, lon in deg or x, y; z)


class Flight(Protocol):
    t_us: int
    meas: object
    landed: bool
    took_off: bool

    def here(self) -> Target: ...

    def event(self, severity: int, text: str) -> None: ...


class Nav(Protocol):
    """What a handler uses of the navigator."""
    flight: Flight
    run: MissionRun
    home: Home
    hold: Target | None
    passed_on: list[PassedOn]
    mission_items: list

    def param(self, name: str) -> float: ...

    def advance(self, seq: int, report: bool = True) -> None: ...

    def jump(self, seq: int) -> None: ...

    def after_instant(self, lim: Limits, default: Target | None = None): ...

    def descend(self, over: Target) -> tuple[Target | None, Limits]: ...

    def start_rtl(self) -> None: ...

    def rtl(self) -> tuple[Target | None, Limits]: ...

    @property
    def current_seq(self) -> int: ...


def command_name(cmd: int) -> str:
    try:
        return Cmd(int(cmd)).name
    except ValueError:
        return f"command {int(cmd)}"


# -- item start and heading --------------------------------------------------------------------
def start(nav: Nav, item) -> None:
    """The item just became current: its target position (NaN parts: where the vehicle is)."""
    run, here = nav.run, nav.flight.meas.p
    run.item_seq = nav.current_seq
    run.reached_at_us = None
    run.started_us = nav.flight.t_us
    run.phase = ""
    run.turn = ()
    pos = item_position_enu(item, nav.home) if int(item.command) in FLY_TO_CMDS else None
    if pos is not None:
        pos = np.where(np.isnan(pos), here, pos)
    run.target = pos


YAW_ITEMS = frozenset({Cmd.NAV_WAYPOINT, Cmd.NAV_TAKEOFF, Cmd.NAV_LAND, Cmd.NAV_LOITER_UNLIM})


def heading(nav: Nav, item) -> float:
    """The yaw to command for this item now: towards the ROI if one is set (not while taking off
    or landing), else the item's own heading (param4, for the items where it is one), else the
    last commanded heading."""
    run, p = nav.run, nav.flight.meas.p
    if run.heading is None:
        run.heading = nav.flight.here().yaw
    cmd = int(item.command)
    if run.roi is not None and cmd not in (Cmd.NAV_TAKEOFF, Cmd.NAV_LAND):
        d = run.roi[:2] - p[:2]
        if math.hypot(*d) > 1.0:            # right above the ROI its bearing is meaningless: keep
            run.heading = math.atan2(d[1], d[0])
        return run.heading
    yaw = item_yaw(item) if cmd in YAW_ITEMS else math.nan
    if math.isfinite(yaw):
        run.heading = yaw
    return run.heading


def _yaw_error(a: float, b: float) -> float:
    return abs(math.atan2(math.sin(a - b), math.cos(a - b)))


def _hold_point(nav: Nav) -> np.ndarray:
    return np.array(nav.hold.p if nav.hold is not None else nav.flight.here().p, dtype=float)


# -- navigation handlers -----------------------------------------------------------------------
def waypoint(nav: Nav, item, lim: Limits):
    """WAYPOINT (hold param1 s, acceptance radius param2, yaw param4), LOITER_TIME (param1 s),
    LOITER_UNLIM (never reached): reached within the radius horizontally and ALT_ACC_RAD
    vertically (and within MIS_YAW_ERR of a commanded heading), then held for the hold time."""
    run, f, p = nav.run, nav.flight, nav.flight.meas.p
    cmd = int(item.command)
    yaw = heading(nav, item)
    tgt = Target(run.target, yaw)
    if cmd == Cmd.NAV_LOITER_UNLIM:
        return tgt, lim
    radius = float(item.param2) if cmd == Cmd.NAV_WAYPOINT and float(item.param2) > 0 else nav.param("NAV_ACC_RAD")
    yaw_set = run.roi is not None or (cmd == Cmd.NAV_WAYPOINT and math.isfinite(item_yaw(item)))
    if (run.reached_at_us is None and math.hypot(*(run.target[:2] - p[:2])) < radius
            and abs(run.target[2] - p[2]) < ALT_ACC_RAD
            and (not yaw_set or _yaw_error(f.here().yaw, yaw) < YAW_ACC_RAD)):
        run.reached_at_us = f.t_us
    if run.reached_at_us is not None:
        hold_s = max(float(item.param1), 0.0) if cmd in (Cmd.NAV_WAYPOINT, Cmd.NAV_LOITER_TIME) else 0.0
        if f.t_us - run.reached_at_us >= hold_s * 1e6:
            nav.hold = tgt
            nav.advance(nav.current_seq)
            return nav.after_instant(lim, default=nav.hold)
    return tgt, lim


def loiter_to_alt(nav: Nav, item, lim: Limits):
    """LOITER_TO_ALT: to the point at the current altitude, then climb or descend to the item's."""
    run, p = nav.run, nav.flight.meas.p
    yaw = heading(nav, item)
    if run.phase == "":
        run.phase = "approach"
        run.turn = (float(p[2]),)
    if run.phase == "approach":
        over = np.array([run.target[0], run.target[1], run.turn[0]])
        if math.hypot(*(over[:2] - p[:2])) < nav.param("NAV_ACC_RAD"):
            run.phase = "altitude"
        return Target(over, yaw), lim
    if abs(run.target[2] - p[2]) < 2 * TAKEOFF_DONE_M:
        nav.hold = Target(run.target, yaw)
        nav.advance(nav.current_seq)
        return nav.after_instant(lim, default=nav.hold)
    return Target(run.target, yaw), lim


def loiter_turns(nav: Nav, item, lim: Limits):
    """LOITER_TURNS: param1 turns about the point at radius |param3| (> 0 clockwise seen from above,
    as MAVLink says), entered where the vehicle meets the circle, at min(cruise, sqrt(1 m/s^2 r))."""
    run, f, p = nav.run, nav.flight, nav.flight.meas.p
    c, r = run.target, abs(float(item.param3))
    turns = max(float(item.param1), 0.0)
    yaw = heading(nav, item)
    if r < 0.1 or turns == 0.0:
        return waypoint(nav, item, lim)
    if run.phase == "":
        d = p[:2] - c[:2]
        run.turn = (math.atan2(d[1], d[0]) if math.hypot(*d) > 0.1 else math.pi / 2,)
        run.phase = "approach"
    theta0 = run.turn[0]
    entry = np.array([c[0] + r * math.cos(theta0), c[1] + r * math.sin(theta0), c[2]])
    if run.phase == "approach":
        if math.hypot(*(entry[:2] - p[:2])) < 0.5 and abs(entry[2] - p[2]) < ALT_ACC_RAD:
            run.phase = "circle"
            run.turn = (theta0, f.t_us)
        return Target(entry, yaw), lim
    direction = -1.0 if float(item.param3) > 0 else 1.0       # clockwise = decreasing ENU angle
    v = min(lim.xy, math.sqrt(LOITER_LAT_ACC * r))
    swept = (f.t_us - run.turn[1]) / 1e6 * v / r
    total = 2 * math.pi * turns
    if swept >= total:
        nav.hold = Target(_on_circle(c, r, theta0 + direction * total), yaw)
        nav.advance(nav.current_seq)
        return nav.after_instant(lim, default=nav.hold)
    th = theta0 + direction * swept
    v_ff = direction * v * np.array([-math.sin(th), math.cos(th), 0.0])
    return Target(_on_circle(c, r, th), yaw, v_ff), lim


def _on_circle(c: np.ndarray, r: float, th: float) -> np.ndarray:
    return np.array([c[0] + r * math.cos(th), c[1] + r * math.sin(th), c[2]])


def takeoff(nav: Nav, item, lim: Limits):
    run, p = nav.run, nav.flight.meas.p
    lim = Limits(lim.xy, min(lim.up, nav.param("MPC_TKO_SPEED")), lim.down)
    yaw = heading(nav, item)
    if abs(p[2] - run.target[2]) < TAKEOFF_DONE_M * 2:
        nav.hold = Target(run.target, yaw)
        nav.advance(nav.current_seq)
    return Target(run.target, yaw), lim


def land(nav: Nav, item, lim: Limits):
    run, f, p = nav.run, nav.flight, nav.flight.meas.p
    yaw = heading(nav, item)
    if run.phase == "":
        run.phase = "approach"
        run.target = np.array([run.target[0], run.target[1], p[2]])
    if run.phase == "approach":
        if math.hypot(*(run.target[:2] - p[:2])) < 0.3:
            run.phase = "descend"
        return Target(run.target, yaw), lim
    if f.landed:
        nav.advance(nav.current_seq)
        return None, lim
    return nav.descend(Target(run.target, yaw))


def return_to_launch(nav: Nav, item, lim: Limits):
    run, f = nav.run, nav.flight
    if run.phase == "":
        run.phase = "rtl"
        nav.start_rtl()
    if f.landed and f.took_off:
        nav.advance(nav.current_seq)
        return None, lim
    return nav.rtl()


def wait(nav: Nav, item, lim: Limits):
    """NAV_DELAY / CONDITION_DELAY: hover where the last item left the vehicle for param1 s.
    NAV_DELAY with param1 < 0 (wait for a time of day, param2..4) is not supported: no wait."""
    run, f = nav.run, nav.flight
    if run.target is None:
        run.target = _hold_point(nav)
    delay = float(item.param1)
    if int(item.command) == Cmd.NAV_DELAY and delay < 0:
        f.event(Severity.WARNING, f"Mission item {nav.current_seq}: NAV_DELAY to a time of day not supported: no wait")
        delay = 0.0
    if f.t_us - run.started_us >= max(delay, 0.0) * 1e6:
        nav.advance(nav.current_seq)
        return nav.after_instant(lim)
    return Target(run.target, heading(nav, item)), lim


def condition_yaw(nav: Nav, item, lim: Limits):
    """CONDITION_YAW: turn to param1 deg (absolute heading, or relative with param4 = 1, in the
    direction param3: 1 clockwise, -1 anticlockwise, 0 the shorter way) at param2 deg/s (0: 45),
    hovering; done when the vehicle points there. Later items without a heading keep it."""
    run, f = nav.run, nav.flight
    if run.target is None:
        run.target = _hold_point(nav)
    if not run.turn:
        h0 = heading(nav, item)
        start_deg = frames.yaw_to_heading_deg(h0)
        angle, direction = float(item.param1), float(item.param3)
        if float(item.param4) == 1:                          # relative: the direction signs it
            delta = angle * (-1.0 if direction < 0 else 1.0)
        else:
            delta = (angle - start_deg) % 360.0              # clockwise way round, 0..360
            if direction < 0 or (direction == 0 and delta > 180.0):
                delta -= 360.0
            if delta == -360.0:
                delta = 0.0
        rate = float(item.param2) if float(item.param2) > 0 else DEFAULT_YAW_RATE
        run.turn = (h0, -math.radians(delta), math.radians(rate))   # heading clockwise = yaw down
    h0, dyaw, rate = run.turn
    done_frac = min(1.0, (f.t_us - run.started_us) / 1e6 * rate / abs(dyaw)) if dyaw else 1.0
    yaw = h0 + dyaw * done_frac
    run.heading = yaw
    if done_frac >= 1.0 and _yaw_error(f.here().yaw, yaw) < TURN_DONE:
        nav.advance(nav.current_seq)
        return nav.after_instant(lim, default=Target(run.target, yaw))
    return Target(run.target, yaw), lim


# -- instant items -----------------------------------------------------------------------------
def change_speed(nav: Nav, item, lim: Limits):
    """DO_CHANGE_SPEED: param1 0/1 horizontal (air/ground), 2 climb, 3 descent; param2 m/s
    (-1: no change, -2: back to the parameter's default)."""
    run, kind, v = nav.run, int(item.param1), float(item.param2)
    attr = {0: "cruise", 1: "cruise", 2: "climb", 3: "descent"}.get(kind)
    if attr is not None and (v > 0 or v == -2):
        setattr(run, attr, v if v > 0 else None)
    nav.advance(nav.current_seq)
    return nav.after_instant(lim)


def do_jump(nav: Nav, item, lim: Limits):
    run, seq = nav.run, nav.current_seq
    target, repeats = int(item.param1), int(item.param2)
    if not 0 <= target < len(nav.mission_items):
        nav.flight.event(Severity.WARNING, f"Mission item {seq}: DO_JUMP target {target} out of range, skipped")
        nav.advance(seq, report=False)
        return nav.after_instant(lim)
    done = run.jumps.get(seq, 0)
    if repeats < 0 or done < repeats:                        # negative: jump for ever
        run.jumps[seq] = done + 1
        nav.jump(target)
    else:
        nav.advance(seq, report=False)
    return nav.after_instant(lim)


def roi(nav: Nav, item, lim: Limits):
    """DO_SET_ROI_LOCATION / DO_SET_ROI_NONE (and the deprecated DO_SET_ROI / NAV_ROI, by their
    ROI mode): face the point from now on / stop; passed on to the gimbal as well (PX4's gimbal
    manager points at it)."""
    nav.run.roi = item_position_enu(item, nav.home) if roi_kind(item) == "location" else None
    return pass_on(nav, item, lim)


def pass_on(nav: Nav, item, lim: Limits):
    """A payload item: reported (STATUSTEXT) and handed to its component (COMMAND_LONG), not flown."""
    seq, cmd = nav.current_seq, int(item.command)
    comp = COMP_GIMBAL if cmd in GIMBAL_CMDS else COMP_SERVO if cmd in SERVO_CMDS else COMP_CAMERA
    if item.is_global:
        x, y = item.x / 1e7, item.y / 1e7
    else:
        x, y = float(item.x), float(item.y)
    params = (*(float(v) for v in item.params), float(x), float(y), float(item.z))
    nav.passed_on.append(PassedOn(seq, cmd, comp, params))
    args = ",".join(f"{v:g}" for v in item.params)
    text = f"Mission {seq}: {command_name(cmd)} {args}"
    if len(text) > 50:                                        # STATUSTEXT holds 50 characters
        text = f"Mission {seq}: cmd {cmd} {args}"
    nav.flight.event(Severity.INFO, text)
    nav.advance(seq)
    return nav.after_instant(lim)


HANDLERS = {
    Cmd.NAV_WAYPOINT: waypoint, Cmd.NAV_LOITER_TIME: waypoint, Cmd.NAV_LOITER_UNLIM: waypoint,
    Cmd.NAV_LOITER_TURNS: loiter_turns, Cmd.NAV_LOITER_TO_ALT: loiter_to_alt,
    Cmd.NAV_TAKEOFF: takeoff, Cmd.NAV_LAND: land, Cmd.NAV_RETURN_TO_LAUNCH: return_to_launch,
    Cmd.NAV_DELAY: wait, Cmd.CONDITION_DELAY: wait, Cmd.CONDITION_YAW: condition_yaw,
    Cmd.DO_CHANGE_SPEED: change_speed, Cmd.DO_JUMP: do_jump,
    Cmd.DO_SET_ROI_LOCATION: roi, Cmd.DO_SET_ROI_NONE: roi, Cmd.DO_SET_ROI: roi, Cmd.NAV_ROI: roi,
}


def inert(nav: Nav, item, lim: Limits):
    """A marker PX4 stores that changes nothing quadgp flies (DO_LAND_START, ...): said, not dropped."""
    seq = nav.current_seq
    nav.flight.event(Severity.INFO, f"Mission {seq}: {command_name(item.command)}: no effect")
    nav.advance(seq)
    return nav.after_instant(lim)


def unsupported(nav: Nav, item, lim: Limits):
    seq = nav.current_seq
    nav.flight.event(Severity.WARNING, f"Mission item {seq}: command {int(item.command)} not supported, skipped")
    nav.advance(seq)
    return nav.after_instant(lim)


def fly(nav: Nav, item, lim: Limits):
    """(target, limits) for the current item this tick, or None: it finished, go on to the next."""
    cmd = int(item.command)
    if cmd in HANDLERS:
        return HANDLERS[cmd](nav, item, lim)
    if cmd in INERT_CMDS:
        return inert(nav, item, lim)
    return (pass_on if cmd in PASSED_ON_CMDS else unsupported)(nav, item, lim)
