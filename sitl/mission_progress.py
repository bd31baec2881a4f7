"""Mission progress while a companion flies the stored mission in OFFBOARD.

PX4 reports mission progress (MISSION_CURRENT seq, MISSION_ITEM_REACHED) only while its own
navigator flies the mission in MISSION mode. A companion that flies the stored mission itself in
OFFBOARD (quadgp's offboard process: the mission as a smooth reference) would leave QGC's plan
view and MAVSDK's ``mission_progress`` standing at item 0. The vehicle knows where it is and
where the items are, so it reports progress as if in MISSION mode (where PX4 is silent we do
better, docs/sitl.md):

- the tracker starts at item 0 when the vehicle enters OFFBOARD armed with a mission stored (a
  companion flies the whole mission), and runs until the last item is done (the mission is then
  reported complete until the next OFFBOARD entry), the vehicle is disarmed before that, enters
  MISSION (the navigator's progress from then on) or the mission changes (then it starts again
  from item 0 if still in OFFBOARD);
- the current item (MissionServer.current_seq) advances when it is done: a positional item
  when the vehicle comes within its acceptance radius (WAYPOINT param2 if > 0, else
  NAV_ACC_RAD) and has stayed there for its hold time (WAYPOINT / LOITER_TIME param1); a
  NAV_TAKEOFF when the vehicle is at least at its altitude (less the radius); NAV_LAND and
  NAV_RETURN_TO_LAUNCH once it has landed (the companion hands the landing to the vehicle's LAND
  mode, so this is also watched in the modes that follow OFFBOARD); an item without a position
  (DO_CHANGE_SPEED, payload commands) at once. Each done item is reported reached (the app
  broadcasts MISSION_ITEM_REACHED and MISSION_CURRENT); after the last one the mission is
  complete. At most one positional item advances per tick, as in PX4.

Internal ENU, simulated time in us; positions through the mission-frame boundary
(models.mission.item_position_enu).
"""
from __future__ import annotations

import math

import numpy as np

from models import px4
from models.mission import Cmd, Home, item_position_enu
from models.px4 import Severity

from .link import as_floats, mavlink as mav

LANDING_CMDS = (Cmd.NAV_LAND, Cmd.NAV_RETURN_TO_LAUNCH)
HOLD_CMDS = (Cmd.NAV_WAYPOINT, Cmd.NAV_LOITER_TIME)


class MissionProgress:
    """Progress of an OFFBOARD flight through the stored mission (see the module docstring)."""

    def __init__(self, missions, home: Home, store):
        self.missions = missions
        self.home = home
        self.store = store
        self.active = False                 # tracking, or showing the completed mission
        self.complete = False
        self.reached: list[int] = []        # done since the app last looked (it clears the list)
        self._positions: list[np.ndarray | None] = []
        self._at_since_us: int | None = None
        self._last_mode: px4.Mode | None = None

    def reset(self) -> None:
        """Back to the navigator's progress (the mission changed, MISSION mode, a flight abandoned)."""
        self.active = False
        self.complete = False
        self._positions = []
        self._at_since_us = None

    def mission_state(self) -> tuple[int, int] | None:
        """(MISSION_STATE, mission_mode) for MISSION_CURRENT while tracking or complete, else None
        (the navigator's). mission_mode 2: not in MISSION mode."""
        if not self.active:
            return None
        return (mav.MISSION_STATE_COMPLETE if self.complete else mav.MISSION_STATE_ACTIVE), 2

    def update(self, vehicle) -> None:
        """Once per sensor tick, after the commander's update (reads mode, armed, landed, took_off,
        meas, t_us)."""
        entered = vehicle.mode != self._last_mode
        self._last_mode = vehicle.mode
        if vehicle.mode == px4.MISSION:
            if self.active:
                self.reset()
            return
        if self.active and not self.complete and not vehicle.armed:
            self.reset()                     # disarmed before the end: the flight is over
        if vehicle.mode == px4.OFFBOARD and vehicle.armed and vehicle.meas is not None \
                and (entered or not self.active) and self.missions.count(0):
            self._start()
        if not self.active or self.complete or vehicle.meas is None:
            return
        items = self.missions.items(0)
        seq = self.missions.current_seq
        for _ in range(len(items)):      # non-positional items finish at once; one positional per tick
            if seq >= len(items):
                return
            done, positional = self._done(items[seq], seq, vehicle)
            if not done:
                return
            self._advance(seq, len(items), vehicle)
            seq = self.missions.current_seq
            if self.complete or positional:
                return

    # -- internals -----------------------------------------------------------------------------
    def _start(self) -> None:
        """A companion flies the whole mission (offboard.reference.mission): progress from item 0."""
        self.active, self.complete = True, False
        self.missions.set_current(0)
        self._at_since_us = None
        self._positions = []
        for it in self.missions.items(0):
            try:
                self._positions.append(item_position_enu(it, self.home))
            except ValueError:
                self._positions.append(None)

    def _radius(self, item) -> float:
        if item.command == Cmd.NAV_WAYPOINT and float(item.param2) > 0:
            return float(item.param2)
        return float(self.store["NAV_ACC_RAD"])

    def _done(self, item, seq: int, vehicle) -> tuple[bool, bool]:
        """(is the item done, does it have a position). Every OFFBOARD tick: on Python floats, the
        same decisions as ``_done_reference`` (numpy, the definition; tests/test_sitl_tick.py)."""
        cmd = int(item.command)
        pos = self._positions[seq] if seq < len(self._positions) else None
        if cmd in LANDING_CMDS:
            return vehicle.landed and vehicle.took_off, True
        if pos is None:
            return True, False
        if vehicle.mode != px4.OFFBOARD:
            return False, True                 # in HOLD / LAND after OFFBOARD: only landings finish
        radius = self._radius(item)
        px, py, pz = as_floats(vehicle.meas.p)
        ex, ey, ez = as_floats(pos)
        if cmd == Cmd.NAV_TAKEOFF:
            return pz >= ez - radius, True
        if outside(px, py, pz, ex, ey, ez, radius):
            self._at_since_us = None
            return False, True
        return self._held(item, cmd, vehicle), True

    def _done_reference(self, item, seq: int, vehicle) -> tuple[bool, bool]:
        """The numpy form of ``_done`` (the definition)."""
        cmd = int(item.command)
        pos = self._positions[seq] if seq < len(self._positions) else None
        p = np.asarray(vehicle.meas.p, dtype=float)
        if cmd in LANDING_CMDS:
            return vehicle.landed and vehicle.took_off, True
        if pos is None:
            return True, False
        if vehicle.mode != px4.OFFBOARD:
            return False, True
        radius = self._radius(item)
        if cmd == Cmd.NAV_TAKEOFF:
            return bool(p[2] >= float(pos[2]) - radius), True
        target = np.where(np.isnan(pos), p, pos)
        if float(np.linalg.norm(target - p)) >= radius:
            self._at_since_us = None
            return False, True
        return self._held(item, cmd, vehicle), True

    def _held(self, item, cmd: int, vehicle) -> bool:
        """Inside the acceptance radius: has the vehicle stayed there for the item's hold time."""
        if self._at_since_us is None:
            self._at_since_us = vehicle.t_us
        hold = float(item.param1) if cmd in HOLD_CMDS and math.isfinite(float(item.param1)) else 0.0
        return vehicle.t_us - self._at_since_us >= max(hold, 0.0) * 1e6

    def _advance(self, seq: int, n: int, vehicle) -> None:
        self.reached.append(seq)
        self._at_since_us = None
        if seq + 1 < n:
            self.missions.set_current(seq + 1)
        else:
            self.complete = True
            vehicle.event(Severity.INFO, "Mission finished (flown in OFFBOARD)")


# The margin around the acceptance radius inside which ``outside`` asks numpy: a sum of three
# squares rounds differently from numpy's BLAS dot (which may fuse multiply-adds) by a few units
# in the last place (~1e-15 relative; the absolute term covers subnormal squares), far inside it.
_MARGIN, _MARGIN_ABS = 1e-9, 1e-150


def outside(px: float, py: float, pz: float, ex: float, ey: float, ez: float, radius: float) -> bool:
    """Whether the point p is outside the acceptance radius of the item at e (a NaN component of e:
    that axis is not checked), as ``_done_reference`` writes it:
    ``np.linalg.norm(np.where(np.isnan(e), p, e) - p) >= radius``. On floats; a distance within the
    margin of the radius, or not a number, is decided by that numpy expression itself, so the
    verdict is numpy's exactly."""
    dx = px - px if ex != ex else ex - px
    dy = py - py if ey != ey else ey - py
    dz = pz - pz if ez != ez else ez - pz
    d = math.sqrt(dx * dx + dy * dy + dz * dz)
    if abs(d - radius) > _MARGIN * abs(radius) + _MARGIN_ABS:
        return d >= radius
    return float(np.linalg.norm(np.array((dx, dy, dz)))) >= radius
