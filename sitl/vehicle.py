"""The vehicle's commander as PX4 would run it: arming, flight modes, failsafes, landed detection
and offboard setpoints. Where to fly in the AUTO modes (and mission execution) is the navigator's
(sitl.navigator). No sockets and no frames here: internal ENU/FLU, simulated time in us.

The main loop calls `update(t_us, measurement, on_ground)` once per sensor tick and applies the
returned `Output` to the simulator. Commands (sitl.commands) call `arm`, `disarm`, `set_mode`,
`takeoff`, `land`, `mission_start`. Things worth telling the user land in `events` (the app turns
them into STATUSTEXT and truth-log events; it adds its own with `event`); reached mission items
in `nav.reached`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from models import px4
from models.mission import Home
from models.params import VehicleParams
from models.px4 import HOLD, LAND, MISSION, OFFBOARD, RTL, TAKEOFF, Result, Severity

from .failsafe import Failsafe, Failsafes
from .land_detector import LandDetector
from .link import RateSetpoint, as_floats
from .navigator import MissionRun, Navigator
from .parameters import ParameterStore
from .position_controller import PositionController, Target, yaw_of
from .sensors import Measurement

SUPPORTED_MODES = (TAKEOFF, HOLD, MISSION, RTL, LAND, OFFBOARD)
MIN_TAKEOFF_ALT = 0.5           # m above home: lower take-off altitudes are "unset"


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


class Vehicle:
    """The commander: the mode, arming, failsafes and the output the simulator gets each tick."""

    def __init__(self, params: VehicleParams, store: ParameterStore, missions, home: Home,
                 controller: PositionController | None = None):
        self.params = params
        self.store = store
        self.missions = missions
        self.home = home
        self.pc = controller or PositionController(params)
        self.t_us = 0
        self.meas: Measurement | None = None
        self.armed = False
        self.mode = HOLD
        self.land_detector = LandDetector()
        self.took_off = False
        self.arm_t_us = 0
        self.setpoint: RateSetpoint | None = None
        self.setpoint_t_us: int | None = None
        self.setpoints_accepted = 0
        self.setpoints_rejected = 0
        self._last_reject_text_us = -10**12
        self.failsafe: Failsafe | None = None   # the active offboard-loss failsafe
        self.events: list[Event] = []
        self.nav = Navigator(self, store, missions, home)
        self.output = Output(False)
        self._dt = 0.0
        self.fs = Failsafes(self)    # stale / lost setpoints, crash, termination (sitl.failsafe)

    # -- small helpers -------------------------------------------------------------------------
    def event(self, severity: int, text: str) -> None:
        """Something worth telling the user (STATUSTEXT, truth-log event), at simulated now."""
        self.events.append(Event(self.t_us / 1e6, severity, text))

    def _p(self, name: str) -> float:
        return self.store[name]

    @property
    def healthy(self) -> bool:
        """Sensors not failed (SIM_SENS_FAIL) and a finite measurement: in every VehicleStatus, so on
        Python floats (numpy's isfinite on three small vectors cost 10 us); the same verdict as
        ``healthy_reference`` (tests/test_sitl_tick.py)."""
        m = self.meas
        return (int(self._p("SIM_SENS_FAIL")) == 0 and m is not None
                and all(map(math.isfinite, as_floats(m.p) + as_floats(m.q) + as_floats(m.v))))

    def healthy_reference(self) -> bool:
        """The numpy form of ``healthy`` (the definition)."""
        m = self.meas
        return (int(self._p("SIM_SENS_FAIL")) == 0 and m is not None
                and bool(np.all(np.isfinite(m.p)) and np.all(np.isfinite(m.q)) and np.all(np.isfinite(m.v))))

    def offboard_fresh(self) -> bool:
        """A setpoint younger than COM_OF_LOSS_T exists (simulated time)."""
        return (self.setpoint_t_us is not None
                and self.t_us - self.setpoint_t_us < self._p("COM_OF_LOSS_T") * 1e6)

    @property
    def landed(self) -> bool:
        return self.land_detector.landed

    def here(self) -> Target:
        """Where the vehicle is and where it points (origin before the first measurement)."""
        m = self.meas
        if m is None:
            return Target(np.zeros(3), 0.0)
        return Target(np.array(m.p, dtype=float), yaw_of(m.q))

    # -- commands ------------------------------------------------------------------------------
    def arm(self, force: bool = False) -> tuple[int, str]:
        if self.armed:
            return Result.ACCEPTED, "already armed"
        if self.fs.emergency:
            return self._deny_arm("crashed" if self.fs.crash is not None else "flight terminated")
        if not force:
            if not self.healthy:
                return self._deny_arm("sensors unhealthy")
            if not self.landed:
                return self._deny_arm("not landed")
            if self.mode == OFFBOARD and not self.offboard_fresh():
                return self._deny_arm("no offboard signal")
            if self.mode == MISSION and not self.nav.mission_items:
                return self._deny_arm("no mission")
        self.armed = True
        self.arm_t_us = self.t_us
        self.took_off = False
        self.event(Severity.INFO, "Armed" + (" (forced)" if force else ""))
        # re-plan the mode from here; a take-off altitude given before arming still counts
        self.enter(self.mode, quiet=True, keep_takeoff_alt=True)
        return Result.ACCEPTED, "armed"

    def _deny_arm(self, why: str) -> tuple[int, str]:
        self.event(Severity.CRITICAL, f"Arming denied: {why}")
        return Result.TEMPORARILY_REJECTED, why

    def disarm(self, force: bool = False, why: str = "") -> tuple[int, str]:
        if not self.armed:
            return Result.ACCEPTED, "already disarmed"
        if not force and not self.landed:
            self.event(Severity.CRITICAL, "Disarming denied: not landed")
            return Result.TEMPORARILY_REJECTED, "not landed"
        self.armed = False
        self.failsafe = None      # a disarmed vehicle is no longer in a failsafe (PX4 clears it too)
        self.event(Severity.INFO, "Disarmed" + (f": {why}" if why else " (forced)" if force else ""))
        return Result.ACCEPTED, "disarmed"

    def set_mode(self, main: int, sub: int) -> tuple[int, str]:
        """DO_SET_MODE / SET_MODE with PX4 main and sub modes."""
        if main == px4.Main.AUTO and sub == 0:
            sub = px4.AutoSub.MISSION   # PX4: AUTO without a sub mode is MISSION
        mode = px4.Mode(int(main), int(sub) if main == px4.Main.AUTO else 0)
        if main in px4.MANUAL_MAINS:
            self.event(Severity.WARNING, "Mode change denied: no manual control input in the SITL")
            return Result.TEMPORARILY_REJECTED, "no manual control"
        if mode not in SUPPORTED_MODES:
            self.event(Severity.WARNING, f"Mode change denied: unsupported mode {main}/{sub}")
            return Result.DENIED, "unsupported mode"
        if mode == OFFBOARD and not self.offboard_fresh():
            self.event(Severity.WARNING, "Switching to Offboard denied: no setpoint younger than COM_OF_LOSS_T")
            return Result.TEMPORARILY_REJECTED, "no offboard signal"
        if mode == MISSION and not self.nav.mission_items:
            self.event(Severity.WARNING, "Mission denied: no mission stored")
            return Result.TEMPORARILY_REJECTED, "no mission"
        self.failsafe = None            # the user took over
        if mode != self.mode:
            self.enter(mode)
        return Result.ACCEPTED, mode.name

    def takeoff(self, alt_amsl: float = math.nan) -> tuple[int, str]:
        """NAV_TAKEOFF: AUTO.TAKEOFF to alt_amsl; NaN (MAVSDK) or an altitude not above home
        (0 from scripts that leave param7 unset) means MIS_TAKEOFF_ALT above home."""
        if math.isfinite(alt_amsl) and alt_amsl > self.home.alt + MIN_TAKEOFF_ALT:
            self.nav.takeoff_alt = float(alt_amsl) - self.home.alt
        else:
            self.nav.takeoff_alt = self._p("MIS_TAKEOFF_ALT")
        self.failsafe = None
        self.enter(TAKEOFF, keep_takeoff_alt=True)
        return Result.ACCEPTED, "takeoff"

    def land(self) -> tuple[int, str]:
        self.failsafe = None
        self.enter(LAND)
        return Result.ACCEPTED, "land"

    def reposition(self, target_enu: np.ndarray, speed: float = math.nan) -> tuple[int, str]:
        """DO_REPOSITION: hold at a new point (NaN components keep the current ones), as PX4's
        Hold with a goto setpoint. Needs to be flying."""
        if not self.armed or self.landed:
            self.event(Severity.WARNING, "Reposition denied: not flying")
            return Result.TEMPORARILY_REJECTED, "not flying"
        here = self.here()
        p = np.where(np.isnan(target_enu), here.p, target_enu)
        self.failsafe = None
        if self.mode != HOLD:
            self.enter(HOLD)
        self.nav.hold = Target(p, here.yaw)
        if math.isfinite(speed) and speed > 0:
            self.nav.run.cruise = float(speed)
        return Result.ACCEPTED, "reposition"

    def change_speed(self, speed: float) -> tuple[int, str]:
        """DO_CHANGE_SPEED: the horizontal speed of MISSION legs (capped by MPC_XY_VEL_MAX)."""
        if not (math.isfinite(speed) and speed > 0):
            return Result.ACCEPTED, "no change"     # -1 / -2 / NaN: no change, as the spec says
        self.nav.run.cruise = float(speed)
        return Result.ACCEPTED, "speed"

    def rtl(self) -> tuple[int, str]:
        self.failsafe = None
        self.enter(RTL)
        return Result.ACCEPTED, "rtl"

    def mission_start(self, first: int = 0) -> tuple[int, str]:
        """MISSION_START: from item `first`; arms first if needed, as PX4 does."""
        if not self.nav.mission_items:
            self.event(Severity.WARNING, "Mission denied: no mission stored")
            return Result.TEMPORARILY_REJECTED, "no mission"
        if first > 0 and not self.missions.set_current(first):
            return Result.DENIED, "first item out of range"
        if first == 0:
            self.missions.set_current(0)
        self.nav.run = MissionRun()
        if not self.armed:
            res, why = self.arm()
            if res != Result.ACCEPTED:
                return res, why
        self.failsafe = None
        self.enter(MISSION)
        return Result.ACCEPTED, "mission"

    # -- offboard setpoints --------------------------------------------------------------------
    def offboard_setpoint(self, sp: RateSetpoint) -> None:
        """A valid SET_ATTITUDE_TARGET: proof of life in any mode, applied only in OFFBOARD."""
        self.setpoint = sp
        self.setpoint_t_us = self.t_us
        self.fs.setpoint_arrived()
        self.setpoints_accepted += 1

    def setpoint_rejected(self, reason: str) -> None:
        self.setpoints_rejected += 1
        # one line per simulated second at most: a NaN stream must not flood the links
        if self.t_us - self._last_reject_text_us >= 1_000_000:
            self._last_reject_text_us = self.t_us
            self.event(Severity.WARNING, f"Setpoint rejected ({self.setpoints_rejected}): {reason}"[:50])

    # -- missions (callbacks of the MissionServer) ---------------------------------------------
    def on_mission_changed(self, mission_type: int) -> None:
        if mission_type != 0:
            return
        self.nav.run = MissionRun()
        if self.mode == MISSION:
            if self.nav.mission_items:
                self.event(Severity.INFO, "Mission changed: restarting at item 0")
            else:
                self.event(Severity.WARNING, "Mission cleared: holding")
                self.enter(HOLD)

    # -- mode entry ----------------------------------------------------------------------------
    def enter(self, mode: px4.Mode, quiet: bool = False, keep_takeoff_alt: bool = False) -> None:
        """Switch to `mode` (the checks are the callers'); the navigator plans it from here."""
        changed = mode != self.mode
        self.mode = mode
        self.nav.enter(mode, keep_takeoff_alt)
        if changed and not quiet:
            self.event(Severity.INFO, f"Mode: {mode.name}")

    # -- the tick ------------------------------------------------------------------------------
    def update(self, t_us: int, meas, on_ground: bool, crash=None) -> Output:
        """One tick. ``crash``: the simulator's first crash (sitl.simulator.Impact) or None."""
        self._dt = min(max((t_us - self.t_us) / 1e6, 0.0), 0.05)
        self.t_us = t_us
        if meas is not None:
            self.meas = meas
        if crash is not None:
            self.fs.crashed(crash)
        self._update_landed(on_ground)
        self.fs.check()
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
        change = self.land_detector.update(self.t_us, on_ground)
        if change == "landed" and self.armed and self.took_off and self.fs.crash is None:
            self.event(Severity.INFO, "Landing detected")
        elif change == "airborne" and self.armed:
            self.took_off = True

    def _auto_disarm(self) -> None:
        if not (self.armed and self.landed):
            return
        t = self.t_us
        if self.took_off:
            delay = self._p("COM_DISARM_LAND")
            if delay > 0 and t - max(self.land_detector.landed_since_us, self.arm_t_us) >= delay * 1e6:
                self.disarm(force=True, why="landed")
        else:
            delay = self._p("COM_DISARM_PRFLT")
            if delay > 0 and t - self.arm_t_us >= delay * 1e6 and self.mode not in (TAKEOFF, MISSION):
                self.disarm(force=True, why="no takeoff")

    # -- control per mode ----------------------------------------------------------------------
    def _control(self) -> tuple[float, tuple[float, float, float]]:
        m, pc = self.meas, self.pc
        if self.mode == OFFBOARD:
            if self.fs.offboard_stale():
                return pc.level_hold(m.q, m.v)
            sp = self.setpoint
            if sp.rates_flu is not None:
                return sp.thrust_n, sp.rates_flu
            return sp.thrust_n, pc.attitude_rates(m.q, np.asarray(sp.q_enu_flu), sp.yaw_rate_flu)
        target, limits = self.nav.target()
        if target is None:
            return pc.idle()
        return pc.update(m.p, m.v, m.q, target, limits, self._dt)
