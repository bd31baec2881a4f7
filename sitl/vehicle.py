"""The vehicle's brain as PX4 would run it: arming, flight modes, failsafes, offboard setpoints and
mission execution. No sockets and no frames here: internal ENU/FLU, simulated time in us.

The main loop calls `update(t_us, measurement, on_ground)` once per sensor tick and applies the
returned `Output` to the simulator. Commands (sitl.commands) call `arm`, `disarm`, `set_mode`,
`takeoff`, `land`, `mission_start`. Things worth telling the user land in `events` (the app turns
them into STATUSTEXT and truth-log events); reached mission items in `reached`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from models.mission import Cmd
from models.params import VehicleParams

from .link import Home, RateSetpoint, mavlink as mav, mission_position_enu, yaw_ned_deg_to_enu
from .parameters import ParameterStore
from .position_controller import Limits, PositionController, Target, yaw_of

# PX4 main and sub modes (px4_custom_mode.h)
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED = 1, 2, 3, 4, 5, 6, 7
SUB_READY, SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND = 1, 2, 3, 4, 5, 6
TAKEOFF, HOLD, MISSION, RTL, LAND = ((MAIN_AUTO, s) for s in (SUB_TAKEOFF, SUB_LOITER, SUB_MISSION, SUB_RTL, SUB_LAND))
OFFBOARD = (MAIN_OFFBOARD, 0)
MODE_NAMES = {TAKEOFF: "TAKEOFF", HOLD: "HOLD", MISSION: "MISSION", RTL: "RTL", LAND: "LAND", OFFBOARD: "OFFBOARD"}
MANUAL_MODES = (MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_ACRO, MAIN_STABILIZED)

ACCEPTED = mav.MAV_RESULT_ACCEPTED
REJECTED = mav.MAV_RESULT_TEMPORARILY_REJECTED
DENIED = mav.MAV_RESULT_DENIED

LANDED_DEBOUNCE_US = 300_000   # on the ground this long before "landed"
MIN_TAKEOFF_ALT = 0.5           # m above home: lower take-off altitudes are "unset"
TAKEOFF_DONE_M = 0.15           # within this of the take-off altitude: take-off complete
LAND_SPEED_NEAR_GROUND = 0.5    # m/s in the last metre
# Not in models.mission's accepted set today; flown if a future upload carries them.
CMD_NAV_LOITER_UNLIM, CMD_DO_JUMP = 17, 177
SEV_INFO, SEV_WARNING, SEV_CRITICAL = mav.MAV_SEVERITY_INFO, mav.MAV_SEVERITY_WARNING, mav.MAV_SEVERITY_CRITICAL


def custom_mode(mode: tuple[int, int]) -> int:
    """PX4 custom_mode = main << 16 | sub << 24."""
    return (mode[0] << 16) | (mode[1] << 24)


@dataclass
class Output:
    """What the simulator gets this tick: rotors off, or collective thrust (N) + body rates (FLU)."""
    motors_on: bool
    thrust: float = 0.0
    rates: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class Event:
    t: float           # simulated s
    severity: int      # MAV_SEVERITY
    text: str


@dataclass
class Failsafe:
    action: int        # COM_OBL_RC_ACT value
    due_us: int        # when the hold ends and the action runs
    done: bool = False


@dataclass
class MissionRun:
    """Progress through the stored mission (the current item index lives in the MissionServer)."""
    started: bool = False
    complete: bool = False
    item_seq: int = -1                 # the item the fields below belong to
    target: np.ndarray | None = None
    reached_at_us: int | None = None   # position reached (hold timers run from here)
    phase: str = ""                    # "takeoff" (implicit, from the ground), "approach", "descend", ...
    cruise: float | None = None        # DO_CHANGE_SPEED override, m/s
    jumps: dict[int, int] = field(default_factory=dict)


class Vehicle:
    def __init__(self, params: VehicleParams, store: ParameterStore, missions, home: Home,
                 controller: PositionController | None = None):
        self.params = params
        self.store = store
        self.missions = missions
        self.home = home
        self.pc = controller or PositionController(params)
        self.t_us = 0
        self.meas = None
        self.armed = False
        self.mode = HOLD
        self.on_ground = True
        self._ground_since_us: int | None = -LANDED_DEBOUNCE_US
        self.landed = True
        self.took_off = False
        self.arm_t_us = 0
        self.landed_since_us = 0
        self.hold: Target | None = None
        self.mode_target: Target | None = None
        self.takeoff_alt: float | None = None
        self.rtl_phase = ""
        self.setpoint: RateSetpoint | None = None
        self.setpoint_t_us: int | None = None
        self.setpoints_accepted = 0
        self.setpoints_rejected = 0
        self._last_reject_text_us = -10**12
        self.failsafe: Failsafe | None = None
        self.run = MissionRun()
        self.events: list[Event] = []
        self.reached: list[int] = []
        self.output = Output(False)
        self._dt = 0.0

    # -- small helpers -------------------------------------------------------------------------
    def _event(self, severity: int, text: str) -> None:
        self.events.append(Event(self.t_us / 1e6, severity, text))

    def _p(self, name: str) -> float:
        return self.store[name]

    @property
    def healthy(self) -> bool:
        m = self.meas
        return (int(self._p("SIM_SENS_FAIL")) == 0 and m is not None
                and bool(np.all(np.isfinite(m.p)) and np.all(np.isfinite(m.q)) and np.all(np.isfinite(m.v))))

    def offboard_fresh(self) -> bool:
        """A setpoint younger than COM_OF_LOSS_T exists (simulated time)."""
        return (self.setpoint_t_us is not None
                and self.t_us - self.setpoint_t_us < self._p("COM_OF_LOSS_T") * 1e6)

    def _limits(self, xy: float | None = None) -> Limits:
        vmax = self._p("MPC_XY_VEL_MAX")
        return Limits(xy=min(vmax, xy if xy is not None else vmax),
                      up=self._p("MPC_Z_VEL_MAX_UP"), down=self._p("MPC_Z_VEL_MAX_DN"))

    def _here(self) -> Target:
        m = self.meas
        if m is None:
            return Target(np.zeros(3), 0.0)
        return Target(np.array(m.p, dtype=float), yaw_of(m.q))

    @property
    def mission_items(self) -> list:
        return self.missions.items(0)

    # -- commands ------------------------------------------------------------------------------
    def arm(self, force: bool = False) -> tuple[int, str]:
        if self.armed:
            return ACCEPTED, "already armed"
        if not force:
            if not self.healthy:
                return self._deny_arm("sensors unhealthy")
            if not self.landed:
                return self._deny_arm("not landed")
            if self.mode == OFFBOARD and not self.offboard_fresh():
                return self._deny_arm("no offboard signal")
            if self.mode == MISSION and not self.mission_items:
                return self._deny_arm("no mission")
        self.armed = True
        self.arm_t_us = self.t_us
        self.took_off = False
        self._event(SEV_INFO, "Armed" + (" (forced)" if force else ""))
        # re-plan the mode from here; a take-off altitude given before arming still counts
        self._enter(self.mode, quiet=True, keep_takeoff_alt=True)
        return ACCEPTED, "armed"

    def _deny_arm(self, why: str) -> tuple[int, str]:
        self._event(SEV_CRITICAL, f"Arming denied: {why}")
        return REJECTED, why

    def disarm(self, force: bool = False, why: str = "") -> tuple[int, str]:
        if not self.armed:
            return ACCEPTED, "already disarmed"
        if not force and not self.landed:
            self._event(SEV_CRITICAL, "Disarming denied: not landed")
            return REJECTED, "not landed"
        self.armed = False
        self.failsafe = None      # a disarmed vehicle is no longer in a failsafe (PX4 clears it too)
        self._event(SEV_INFO, "Disarmed" + (f": {why}" if why else " (forced)" if force else ""))
        return ACCEPTED, "disarmed"

    def set_mode(self, main: int, sub: int) -> tuple[int, str]:
        """DO_SET_MODE / SET_MODE with PX4 main and sub modes."""
        if main == MAIN_AUTO and sub == 0:
            sub = SUB_MISSION           # PX4: AUTO without a sub mode is MISSION
        mode = (int(main), int(sub) if main == MAIN_AUTO else 0)
        if main in MANUAL_MODES:
            self._event(SEV_WARNING, "Mode change denied: no manual control input in the SITL")
            return REJECTED, "no manual control"
        if mode not in MODE_NAMES:
            self._event(SEV_WARNING, f"Mode change denied: unsupported mode {main}/{sub}")
            return DENIED, "unsupported mode"
        if mode == OFFBOARD and not self.offboard_fresh():
            self._event(SEV_WARNING, "Switching to Offboard denied: no setpoint younger than COM_OF_LOSS_T")
            return REJECTED, "no offboard signal"
        if mode == MISSION and not self.mission_items:
            self._event(SEV_WARNING, "Mission denied: no mission stored")
            return REJECTED, "no mission"
        self.failsafe = None            # the user took over
        if mode != self.mode:
            self._enter(mode)
        return ACCEPTED, MODE_NAMES[mode]

    def takeoff(self, alt_amsl: float = math.nan) -> tuple[int, str]:
        """NAV_TAKEOFF: AUTO.TAKEOFF to alt_amsl; NaN (MAVSDK) or an altitude not above home
        (0 from scripts that leave param7 unset) means MIS_TAKEOFF_ALT above home."""
        if math.isfinite(alt_amsl) and alt_amsl > self.home.alt + MIN_TAKEOFF_ALT:
            self.takeoff_alt = float(alt_amsl) - self.home.alt
        else:
            self.takeoff_alt = self._p("MIS_TAKEOFF_ALT")
        self.failsafe = None
        self._enter(TAKEOFF, keep_takeoff_alt=True)
        return ACCEPTED, "takeoff"

    def land(self) -> tuple[int, str]:
        self.failsafe = None
        self._enter(LAND)
        return ACCEPTED, "land"

    def reposition(self, target_enu: np.ndarray, speed: float = math.nan) -> tuple[int, str]:
        """DO_REPOSITION: hold at a new point (NaN components keep the current ones), as PX4's
        Hold with a goto setpoint. Needs to be flying."""
        if not self.armed or self.landed:
            self._event(SEV_WARNING, "Reposition denied: not flying")
            return REJECTED, "not flying"
        here = self._here()
        p = np.where(np.isnan(target_enu), here.p, target_enu)
        self.failsafe = None
        if self.mode != HOLD:
            self._enter(HOLD)
        self.hold = Target(p, here.yaw)
        if math.isfinite(speed) and speed > 0:
            self.run.cruise = float(speed)
        return ACCEPTED, "reposition"

    def change_speed(self, speed: float) -> tuple[int, str]:
        """DO_CHANGE_SPEED: the horizontal speed of MISSION legs (capped by MPC_XY_VEL_MAX)."""
        if not (math.isfinite(speed) and speed > 0):
            return ACCEPTED, "no change"     # -1 / -2 / NaN: no change, as the spec says
        self.run.cruise = float(speed)
        return ACCEPTED, "speed"

    def rtl(self) -> tuple[int, str]:
        self.failsafe = None
        self._enter(RTL)
        return ACCEPTED, "rtl"

    def mission_start(self, first: int = 0) -> tuple[int, str]:
        """MISSION_START: from item `first`; arms first if needed, as PX4 does."""
        if not self.mission_items:
            self._event(SEV_WARNING, "Mission denied: no mission stored")
            return REJECTED, "no mission"
        if first > 0 and not self.missions.set_current(first):
            return DENIED, "first item out of range"
        if first == 0:
            self.missions.set_current(0)
        self.run = MissionRun()
        if not self.armed:
            res, why = self.arm()
            if res != ACCEPTED:
                return res, why
        self.failsafe = None
        self._enter(MISSION)
        return ACCEPTED, "mission"

    # -- offboard setpoints --------------------------------------------------------------------
    def offboard_setpoint(self, sp: RateSetpoint) -> None:
        """A valid SET_ATTITUDE_TARGET: proof of life in any mode, applied only in OFFBOARD."""
        self.setpoint = sp
        self.setpoint_t_us = self.t_us
        self.setpoints_accepted += 1

    def setpoint_rejected(self, reason: str) -> None:
        self.setpoints_rejected += 1
        # one line per simulated second at most: a NaN stream must not flood the links
        if self.t_us - self._last_reject_text_us >= 1_000_000:
            self._last_reject_text_us = self.t_us
            self._event(SEV_WARNING, f"Setpoint rejected ({self.setpoints_rejected}): {reason}"[:50])

    # -- missions (callbacks of the MissionServer) ---------------------------------------------
    def on_mission_changed(self, mission_type: int) -> None:
        if mission_type != 0:
            return
        self.run = MissionRun()
        if self.mode == MISSION:
            if self.mission_items:
                self._event(SEV_INFO, "Mission changed: restarting at item 0")
            else:
                self._event(SEV_WARNING, "Mission cleared: holding")
                self._enter(HOLD)

    def on_mission_set_current(self, seq: int) -> None:
        self.run.item_seq = -1          # re-plan the new current item
        self.run.complete = False

    # -- mode entry ----------------------------------------------------------------------------
    def _enter(self, mode: tuple[int, int], quiet: bool = False, keep_takeoff_alt: bool = False) -> None:
        changed = mode != self.mode
        self.mode = mode
        here = self._here()
        if mode == HOLD:
            self.hold = here
        elif mode == TAKEOFF:
            if not keep_takeoff_alt or self.takeoff_alt is None:
                self.takeoff_alt = self._p("MIS_TAKEOFF_ALT")
            self.mode_target = Target(np.array([here.p[0], here.p[1], self.takeoff_alt]), here.yaw)
        elif mode == LAND:
            self.mode_target = here
        elif mode == RTL:
            self.rtl_phase = "climb"
            self.mode_target = here
        elif mode == MISSION:
            if self.run.complete:
                self.missions.set_current(0)
                self.run = MissionRun()
            self.run.item_seq = -1
        if changed and not quiet:
            self._event(SEV_INFO, f"Mode: {MODE_NAMES[mode]}")

    # -- the tick ------------------------------------------------------------------------------
    def update(self, t_us: int, meas, on_ground: bool) -> Output:
        self._dt = min(max((t_us - self.t_us) / 1e6, 0.0), 0.05)
        self.t_us = t_us
        if meas is not None:
            self.meas = meas
        self._update_landed(on_ground)
        self._check_failsafes()
        self._auto_disarm()
        if not self.armed or self.meas is None:
            self.pc.reset()
            self.output = Output(False)
            return self.output
        thrust, rates = self._control()
        self.output = Output(True, thrust, rates)
        return self.output

    def command_now(self) -> Output:
        """The output for the current state without advancing anything (a fresh setpoint arrived)."""
        if not self.armed or self.meas is None:
            return Output(False)
        self.output = Output(True, *self._control())
        return self.output

    def _update_landed(self, on_ground: bool) -> None:
        self.on_ground = on_ground
        t = self.t_us
        if on_ground:
            if self._ground_since_us is None:
                self._ground_since_us = t
            if not self.landed and t - self._ground_since_us >= LANDED_DEBOUNCE_US:
                self.landed = True
                self.landed_since_us = t
                if self.armed and self.took_off:
                    self._event(SEV_INFO, "Landing detected")
        else:
            self._ground_since_us = None
            if self.landed:
                self.landed = False
                if self.armed:
                    self.took_off = True

    def _check_failsafes(self) -> None:
        if self.mode == OFFBOARD and not self.offboard_fresh():
            if self.armed:
                act = int(self._p("COM_OBL_RC_ACT"))
                self._event(SEV_CRITICAL, "Failsafe: offboard signal lost, holding")
                self._enter(HOLD, quiet=True)
                self.failsafe = Failsafe(act, self.t_us + int(self._p("COM_FAIL_ACT_T") * 1e6))
            else:
                self._event(SEV_INFO, "Offboard signal lost while disarmed: HOLD")
                self._enter(HOLD, quiet=True)
        fs = self.failsafe
        if fs is not None and not fs.done and self.t_us >= fs.due_us:
            fs.done = True
            self._failsafe_action(fs.action)

    def _failsafe_action(self, action: int) -> None:
        if action == 4:
            self._event(SEV_CRITICAL, "Failsafe: landing")
            self._enter(LAND, quiet=True)
        elif action == 3:
            self._event(SEV_CRITICAL, "Failsafe: returning to launch")
            self._enter(RTL, quiet=True)
        elif action in (6, 7):
            self._event(SEV_CRITICAL, "Failsafe: " + ("terminating" if action == 6 else "disarming"))
            self.disarm(force=True, why="failsafe")
        # 0, 1, 2 (need sticks the SITL does not have) and 5: stay in hold

    def _auto_disarm(self) -> None:
        if not (self.armed and self.landed):
            return
        t = self.t_us
        if self.took_off:
            delay = self._p("COM_DISARM_LAND")
            if delay > 0 and t - max(self.landed_since_us, self.arm_t_us) >= delay * 1e6:
                self.disarm(force=True, why="landed")
        else:
            delay = self._p("COM_DISARM_PRFLT")
            if delay > 0 and t - self.arm_t_us >= delay * 1e6 and self.mode not in (TAKEOFF, MISSION):
                self.disarm(force=True, why="no takeoff")

    # -- control per mode ----------------------------------------------------------------------
    def _control(self) -> tuple[float, tuple[float, float, float]]:
        m, pc = self.meas, self.pc
        if self.mode == OFFBOARD:
            sp = self.setpoint
            if sp.rates_flu is not None:
                return sp.thrust_n, sp.rates_flu
            return sp.thrust_n, pc.attitude_rates(m.q, np.asarray(sp.q_enu_flu), sp.yaw_rate_flu)
        target, limits = self._auto_target()
        if target is None:
            return pc.idle()
        return pc.update(m.p, m.v, m.q, target, limits, self._dt)

    def _auto_target(self) -> tuple[Target | None, Limits]:
        mode = self.mode
        if mode == HOLD:
            if self.landed or self.hold is None:
                return None, self._limits()
            return self.hold, self._limits()
        if mode == TAKEOFF:
            tgt = self.mode_target
            lim = self._limits()
            lim = Limits(lim.xy, min(lim.up, self._p("MPC_TKO_SPEED")), lim.down)
            if abs(self.meas.p[2] - tgt.p[2]) < TAKEOFF_DONE_M:
                self._event(SEV_INFO, "Takeoff complete: holding")
                self._enter(HOLD, quiet=True)
                self.hold = tgt
            return tgt, lim
        if mode == LAND:
            return self._descend(self.mode_target)
        if mode == RTL:
            return self._rtl()
        if mode == MISSION:
            return self._mission()
        return None, self._limits()

    def _descend(self, over: Target) -> tuple[Target | None, Limits]:
        """Descend at MPC_LAND_SPEED over a point; idle once landed."""
        if self.landed:
            return None, self._limits()
        speed = self._p("MPC_LAND_SPEED")
        if self.meas.p[2] < 1.0:
            speed = min(speed, LAND_SPEED_NEAR_GROUND)
        lim = self._limits()
        lim = Limits(lim.xy, lim.up, max(lim.down, speed))
        return Target(np.array([over.p[0], over.p[1], math.nan]), over.yaw, np.array([0.0, 0.0, -speed])), lim

    def _rtl(self) -> tuple[Target | None, Limits]:
        p = self.meas.p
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
        in_mission = self.mode == MISSION
        if self.run.complete:
            return mav.MISSION_STATE_COMPLETE, 1 if in_mission else 2
        if in_mission and self.armed:
            return mav.MISSION_STATE_ACTIVE, 1
        if self.run.started:
            return mav.MISSION_STATE_PAUSED, 1 if in_mission else 2
        return mav.MISSION_STATE_NOT_STARTED, 1 if in_mission else 2

    def _mission(self) -> tuple[Target | None, Limits]:
        items = self.mission_items
        run = self.run
        run.started = True
        lim_cruise = self._limits(run.cruise or self._p("MPC_XY_CRUISE"))
        if run.complete:
            if self.landed:
                return None, lim_cruise
            return self.hold, lim_cruise
        # take off first when started on the ground and the current item is not a take-off
        if self.landed and not self.took_off and run.phase != "takeoff":
            cur = items[self.missions.current_seq] if self.missions.current_seq < len(items) else None
            if cur is None or cur.command != Cmd.NAV_TAKEOFF:
                run.phase = "takeoff"
                h = self._here()
                run.target = np.array([h.p[0], h.p[1], self._p("MIS_TAKEOFF_ALT")])
        if run.phase == "takeoff":
            if abs(self.meas.p[2] - run.target[2]) < TAKEOFF_DONE_M * 2:
                run.phase = ""
                run.item_seq = -1
            else:
                lim = Limits(lim_cruise.xy, min(lim_cruise.up, self._p("MPC_TKO_SPEED")), lim_cruise.down)
                return Target(run.target, self._here().yaw), lim
        for _ in range(len(items) + 8):   # bounded: DO_JUMP loops cannot hang the tick
            seq = self.missions.current_seq
            if seq >= len(items):
                return self._mission_complete(lim_cruise)
            item = items[seq]
            if run.item_seq != seq:
                self._start_item(item)
            result = self._fly_item(item, lim_cruise)
            if result is not None:
                return result
        return self.hold or self._here(), lim_cruise

    def _start_item(self, item) -> None:
        run = self.run
        run.item_seq = self.missions.current_seq
        run.reached_at_us = None
        run.phase = ""
        pos = mission_position_enu(item, self.home)
        if pos is not None:
            here = self.meas.p
            pos = np.where(np.isnan(pos), here, pos)
            if item.command == Cmd.NAV_TAKEOFF:
                pos[:2] = here[:2] if math.isnan(float(pos[0])) else pos[:2]
        run.target = pos

    def _yaw_for(self, item) -> float:
        y = float(item.param4)
        if item.command in (Cmd.NAV_WAYPOINT, Cmd.NAV_TAKEOFF, Cmd.NAV_LAND) and math.isfinite(y):
            return yaw_ned_deg_to_enu(y)
        return self._here().yaw

    def _advance(self, seq: int) -> None:
        """Item seq is done: report it and move on (or complete the mission)."""
        self.reached.append(seq)
        items = self.mission_items
        if seq + 1 < len(items):
            self.missions.set_current(seq + 1)
        else:
            self.run.complete = True
            self._event(SEV_INFO, "Mission finished")
            self.hold = self._here()
        self.run.item_seq = -1

    def _mission_complete(self, lim: Limits) -> tuple[Target | None, Limits]:
        self.run.complete = True
        return (None if self.landed else self.hold or self._here()), lim

    def _fly_item(self, item, lim: Limits):
        """Target for the current item, or None when the item finished instantly (go on)."""
        run, p = self.run, self.meas.p
        seq = self.missions.current_seq
        cmd = int(item.command)
        if cmd == Cmd.DO_CHANGE_SPEED:
            if float(item.param2) > 0:
                run.cruise = float(item.param2)
            self._advance(seq)
            return self._after_instant(lim)
        if cmd == CMD_DO_JUMP:
            target, repeat = int(item.param1), int(item.param2)
            done = run.jumps.get(seq, 0)
            if (repeat < 0 or done < repeat) and 0 <= target < len(self.mission_items):
                run.jumps[seq] = done + 1
                self.missions.set_current(target)
                run.item_seq = -1
                return None
            self._advance(seq)
            return self._after_instant(lim)
        if run.target is None and cmd != Cmd.NAV_RETURN_TO_LAUNCH:
            self._event(SEV_WARNING, f"Mission item {seq}: command {cmd} not supported, skipped")
            self._advance(seq)
            return self._after_instant(lim)
        yaw = self._yaw_for(item)
        if cmd == Cmd.NAV_RETURN_TO_LAUNCH:
            if run.phase == "":
                run.phase = "rtl"
                self.rtl_phase = "climb"
                self.mode_target = self._here()
            if self.landed and self.took_off:
                self._advance(seq)
                return None, lim
            return self._rtl()
        if cmd == Cmd.NAV_LAND:
            if run.phase == "":
                run.phase = "approach"
                run.target = np.array([run.target[0], run.target[1], p[2]])
            if run.phase == "approach":
                if math.hypot(*(run.target[:2] - p[:2])) < 0.3:
                    run.phase = "descend"
                return Target(run.target, yaw), lim
            if self.landed:
                self._advance(seq)
                return None, lim
            return self._descend(Target(run.target, yaw))
        if cmd == Cmd.NAV_TAKEOFF:
            lim = Limits(lim.xy, min(lim.up, self._p("MPC_TKO_SPEED")), lim.down)
            if abs(p[2] - run.target[2]) < TAKEOFF_DONE_M * 2:
                self._advance(seq)
            return Target(run.target, yaw), lim
        # NAV_WAYPOINT, NAV_LOITER_TIME, NAV_LOITER_UNLIM and any other positional item
        radius = float(item.param2) if cmd == Cmd.NAV_WAYPOINT and float(item.param2) > 0 else self._p("NAV_ACC_RAD")
        if run.reached_at_us is None and float(np.linalg.norm(run.target - p)) < radius:
            run.reached_at_us = self.t_us
        if run.reached_at_us is not None:
            if cmd == CMD_NAV_LOITER_UNLIM:
                return Target(run.target, yaw), lim
            hold_s = float(item.param1) if cmd in (Cmd.NAV_WAYPOINT, Cmd.NAV_LOITER_TIME) else 0.0
            if self.t_us - run.reached_at_us >= max(hold_s, 0.0) * 1e6:
                self.hold = Target(run.target, yaw)
                self._advance(seq)
                return self._after_instant(lim, default=self.hold)
        return Target(run.target, yaw), lim

    def _after_instant(self, lim: Limits, default: Target | None = None):
        """After an item finished this tick: None lets the loop fly the next item now, unless the
        mission just completed."""
        if self.run.complete:
            return (None if self.landed else self.hold or default or self._here()), lim
        return None
