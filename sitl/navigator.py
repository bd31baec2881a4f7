"""The vehicle's navigator, split from the commander (sitl.vehicle) as PX4 splits them: where to
fly in the AUTO modes (HOLD, TAKEOFF, LAND, RTL) and the execution of the stored mission's items.

The commander decides the mode, arms, detects landing and runs the failsafes. On a mode change it
calls `enter(mode)`; every tick in an AUTO mode it asks `target()` for the position controller's
target and limits. What the navigator needs of the commander is the small `Flight` protocol.
Internal ENU/FLU, simulated time in us.
"""
from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from models import px4
from models.mission import Home
from models.px4 import Cmd

from . import mission_items
from .link import mavlink as mav
from .mission_items import MissionRun, PassedOn
from .parameters import ParameterStore
from .position_controller import Limits, Target
from .sensors import Measurement

TAKEOFF_DONE_M = mission_items.TAKEOFF_DONE_M
LAND_SPEED_NEAR_GROUND = 0.5    # m/s in the last metre


class Flight(Protocol):
    """What the navigator reads of the commander, and the one thing it asks of it."""
    t_us: int
    meas: Measurement | None    # the latest measurement (ENU/FLU)
    mode: px4.Mode
    armed: bool
    landed: bool
    took_off: bool

    def here(self) -> Target: ...

    def event(self, severity: int, text: str) -> None: ...

    def enter(self, mode: px4.Mode, quiet: bool = False) -> None: ...


class Navigator:
    def __init__(self, flight: Flight, store: ParameterStore, missions, home: Home):
        self.flight = flight
        self.store = store
        self.missions = missions
        self.home = home
        self.hold: Target | None = None
        self.mode_target: Target | None = None
        self.takeoff_alt: float | None = None
        self.rtl_phase = ""
        self.run = MissionRun()
        self.reached: list[int] = []     # mission items reached since the app last looked
        self.passed_on: list[PassedOn] = []   # payload items for the app to send on (COMMAND_LONG)

    def _p(self, name: str) -> float:
        return self.store[name]

    def param(self, name: str) -> float:
        return self.store[name]

    @property
    def current_seq(self) -> int:
        return self.missions.current_seq

    def _limits(self, xy: float | None = None) -> Limits:
        vmax = self._p("MPC_XY_VEL_MAX")
        return Limits(xy=min(vmax, xy if xy is not None else vmax),
                      up=self._p("MPC_Z_VEL_MAX_UP"), down=self._p("MPC_Z_VEL_MAX_DN"))

    @property
    def mission_items(self) -> list:
        return self.missions.items(0)

    @property
    def landing(self) -> bool:
        """Descending to land in RTL (LAND mode is the commander's to know)."""
        return self.flight.mode == px4.RTL and self.rtl_phase == "land"

    # -- mode entry ----------------------------------------------------------------------------
    def enter(self, mode: px4.Mode, keep_takeoff_alt: bool = False) -> None:
        """Plan a mode the commander just switched to, from where the vehicle is."""
        here = self.flight.here()
        if mode == px4.HOLD:
            self.hold = here
        elif mode == px4.TAKEOFF:
            if not keep_takeoff_alt or self.takeoff_alt is None:
                self.takeoff_alt = self._p("MIS_TAKEOFF_ALT")
            self.mode_target = Target(np.array([here.p[0], here.p[1], self.takeoff_alt]), here.yaw)
        elif mode == px4.LAND:
            self.mode_target = here
        elif mode == px4.RTL:
            self.start_rtl()
        elif mode == px4.MISSION:
            if self.run.complete:
                self.missions.set_current(0)
                self.run = MissionRun()
            self.run.item_seq = -1

    def on_mission_set_current(self, seq: int) -> None:
        """MissionServer callback: a new current item (re-planned on the next tick)."""
        self.run.item_seq = -1
        self.run.complete = False

    # -- the AUTO modes ------------------------------------------------------------------------
    def target(self) -> tuple[Target | None, Limits]:
        """The position controller's target (None: idle on the ground) and limits this tick."""
        mode = self.flight.mode
        if mode == px4.HOLD:
            if self.flight.landed or self.hold is None:
                return None, self._limits()
            return self.hold, self._limits()
        if mode == px4.TAKEOFF:
            tgt = self.mode_target
            lim = self._limits()
            lim = Limits(lim.xy, min(lim.up, self._p("MPC_TKO_SPEED")), lim.down)
            if abs(self.flight.meas.p[2] - tgt.p[2]) < TAKEOFF_DONE_M:
                self.flight.event(px4.Severity.INFO, "Takeoff complete: holding")
                self.flight.enter(px4.HOLD, quiet=True)
                self.hold = tgt
            return tgt, lim
        if mode == px4.LAND:
            return self._descend(self.mode_target)
        if mode == px4.RTL:
            return self._rtl()
        if mode == px4.MISSION:
            return self._mission()
        return None, self._limits()

    def start_rtl(self) -> None:
        self.rtl_phase = "climb"
        self.mode_target = self.flight.here()

    def descend(self, over: Target) -> tuple[Target | None, Limits]:
        return self._descend(over)

    def rtl(self) -> tuple[Target | None, Limits]:
        return self._rtl()

    def _descend(self, over: Target) -> tuple[Target | None, Limits]:
        """Descend at MPC_LAND_SPEED over a point; idle once landed."""
        if self.flight.landed:
            return None, self._limits()
        speed = self._p("MPC_LAND_SPEED")
        if self.flight.meas.p[2] < 1.0:
            speed = min(speed, LAND_SPEED_NEAR_GROUND)
        lim = self._limits()
        lim = Limits(lim.xy, lim.up, max(lim.down, speed))
        return Target(np.array([over.p[0], over.p[1], math.nan]), over.yaw, np.array([0.0, 0.0, -speed])), lim

    def _rtl(self) -> tuple[Target | None, Limits]:
        p = self.flight.meas.p
        yaw = self.mode_target.yaw
        alt = max(float(p[2]), self._p("RTL_RETURN_ALT"))
        cruise = self._limits(self._p("MPC_XY_CRUISE"))
        if self.rtl_phase == "climb":
            self.mode_target = Target(np.array([p[0], p[1], alt]), yaw)
            self.rtl_phase = "climbing"
        if self.rtl_phase == "climbing":
            if abs(p[2] - self.mode_target.p[2]) < 0.3:
                self.rtl_phase = "return"
                self.mode_target = Target(np.array([0.0, 0.0, self.mode_target.p[2]]), yaw)
            return self.mode_target, cruise
        if self.rtl_phase == "return":
            if math.hypot(p[0], p[1]) < self._p("NAV_ACC_RAD") * 0.25:
                self.rtl_phase = "land"
                self.mode_target = Target(np.array([0.0, 0.0, p[2]]), yaw)
            return self.mode_target, cruise
        return self._descend(self.mode_target)

    # -- mission execution ---------------------------------------------------------------------
    def mission_state(self) -> tuple[int, int]:
        """(MISSION_STATE, mission_mode) for MISSION_CURRENT."""
        if not self.mission_items:
            return mav.MISSION_STATE_NO_MISSION, 0
        in_mission = self.flight.mode == px4.MISSION
        if self.run.complete:
            return mav.MISSION_STATE_COMPLETE, 1 if in_mission else 2
        if in_mission and self.flight.armed:
            return mav.MISSION_STATE_ACTIVE, 1
        if self.run.started:
            return mav.MISSION_STATE_PAUSED, 1 if in_mission else 2
        return mav.MISSION_STATE_NOT_STARTED, 1 if in_mission else 2

    def _mission(self) -> tuple[Target | None, Limits]:
        items = self.mission_items
        run, f = self.run, self.flight
        run.started = True
        lim = self._limits(run.cruise or self._p("MPC_XY_CRUISE"))
        lim = Limits(lim.xy, min(run.climb or lim.up, self._p("MPC_Z_VEL_MAX_UP")),
                     min(run.descent or lim.down, self._p("MPC_Z_VEL_MAX_DN")))
        if run.complete:
            return (None if f.landed else self.hold), lim
        # take off first when started on the ground and the current item is not a take-off
        if f.landed and not f.took_off and run.phase != "takeoff":
            cur = items[self.missions.current_seq] if self.missions.current_seq < len(items) else None
            if cur is None or cur.command != Cmd.NAV_TAKEOFF:
                run.phase = "takeoff"
                h = f.here()
                run.target = np.array([h.p[0], h.p[1], self._p("MIS_TAKEOFF_ALT")])
        if run.phase == "takeoff":
            if abs(f.meas.p[2] - run.target[2]) < TAKEOFF_DONE_M * 2:
                run.phase = ""
                run.item_seq = -1
                self.hold = Target(run.target, f.here().yaw)
            else:
                lim = Limits(lim.xy, min(lim.up, self._p("MPC_TKO_SPEED")), lim.down)
                return Target(run.target, f.here().yaw), lim
        # Each pass returns a target or finishes the current item and moves on (a DO_JUMP moves
        # back); the passes are bounded so that a chain of jumps cannot stall the tick: what is
        # left is flown from the next tick on.
        for _ in range(len(items) + mission_items.MAX_JUMP_CHAIN):
            seq = self.missions.current_seq
            if seq >= len(items):
                return self._mission_complete(lim)
            item = items[seq]
            if run.item_seq != seq:
                mission_items.start(self, item)
            result = mission_items.fly(self, item, lim)
            if result is not None:
                return result
        return self.hold or f.here(), lim

    def advance(self, seq: int, report: bool = True) -> None:
        """Item seq is done: report it (MISSION_ITEM_REACHED) and move on, or complete the mission."""
        if report:
            self.reached.append(seq)
        items = self.mission_items
        if seq + 1 < len(items):
            self.missions.set_current(seq + 1)
        else:
            self.run.complete = True
            self.flight.event(px4.Severity.INFO, "Mission finished")
            if self.hold is None or self.flight.landed:
                self.hold = self.flight.here()
        self.run.item_seq = -1

    def jump(self, seq: int) -> None:
        """A DO_JUMP: seq is the current item now."""
        self.missions.set_current(seq)
        self.run.item_seq = -1

    def _mission_complete(self, lim: Limits) -> tuple[Target | None, Limits]:
        self.run.complete = True
        return (None if self.flight.landed else self.hold or self.flight.here()), lim

    def after_instant(self, lim: Limits, default: Target | None = None):
        """After an item finished this tick: None lets the loop fly the next item now, unless the
        mission just completed."""
        if self.run.complete:
            return (None if self.flight.landed else self.hold or default or self.flight.here()), lim
        return None
