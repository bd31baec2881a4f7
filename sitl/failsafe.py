"""The commander's failsafes (sitl.vehicle), a module of their own as PX4's commander keeps its
failsafe state machine apart: offboard setpoints gone stale or lost, the loss action, crashes
and flight termination. Internal ENU/FLU, simulated time in us. docs/sitl.md "Offboard loss".

- stale: in OFFBOARD a setpoint older than COM_OF_STALE_T (> 0) is no longer flown; the vehicle
  holds a level attitude (sitl.position_controller.level_hold) until setpoints come back or
  COM_OF_LOSS_T. COM_OF_STALE_T <= 0 flies the last setpoint until the loss, as PX4 does.
  With a wall clock (the SITL process sets one) the companion must also have been silent for
  COM_OF_STALE_T / speed in wall time: a simulator that catches up after the OS descheduled it
  runs many ticks in a burst no companion can answer, which is the simulator's stall, not the
  companion's silence. In lockstep the condition changes nothing (the simulation is frozen while
  the companion computes, and waits wall seconds for a dead one).
- lost (COM_OF_LOSS_T): HOLD at the point where a brake from the current velocity ends, then
  after COM_FAIL_ACT_T the COM_OBL_RC_ACT action.
- crash (the simulator's verdict on a ground contact) and flight termination: motors off, sticky.
"""
from __future__ import annotations

from dataclasses import dataclass

from models.px4 import HOLD, LAND, OFFBOARD, RTL, Result, Severity

from .position_controller import Target, yaw_of


@dataclass
class Failsafe:
    action: int        # COM_OBL_RC_ACT value
    due_us: int        # when the hold ends and the action runs
    done: bool = False


class Failsafes:
    """The vehicle's failsafe state; ``check()`` once per tick, after the landed state."""

    def __init__(self, vehicle):
        self.v = vehicle
        self.crash = None            # the simulator's Impact once the vehicle crashed (sticky)
        self.terminated = False      # MAV_CMD_DO_FLIGHTTERMINATION (sticky, as PX4: restart to fly again)
        self.stale = False           # OFFBOARD flying the level hold of stale setpoints
        self.stale_events = 0        # times the level hold took over (0 in a healthy flight)
        self.wall = None             # wall clock (s) or None: simulated time only (tests, tools)
        self.speed = 1.0             # real-time factor of the simulation, for the wall condition
        self.setpoint_wall = 0.0

    def use_wall_clock(self, wall, speed: float = 1.0) -> None:
        self.wall, self.speed = wall, float(speed)

    def setpoint_arrived(self) -> None:
        if self.wall is not None:
            self.setpoint_wall = self.wall()

    @property
    def emergency(self) -> bool:
        """HEARTBEAT system_status MAV_STATE_EMERGENCY: crashed or terminated (PX4 on failure)."""
        return self.crash is not None or self.terminated

    def offboard_stale(self) -> bool:
        """OFFBOARD's setpoint is older than COM_OF_STALE_T (> 0; <= 0: never, as PX4)."""
        v = self.v
        stale_t = v.store["COM_OF_STALE_T"]
        if not (stale_t > 0 and v.setpoint_t_us is not None and v.t_us - v.setpoint_t_us > stale_t * 1e6):
            return False
        return self.wall is None or self.wall() - self.setpoint_wall > stale_t / self.speed

    def terminate(self) -> tuple[int, str]:
        """MAV_CMD_DO_FLIGHTTERMINATION (and the COM_OBL_RC_ACT 6 failsafe): motors off at once,
        wherever the vehicle is, as PX4's flight termination (without a parachute it falls)."""
        self.terminated = True
        self.v.event(Severity.EMERGENCY, "Flight termination: motors off")
        if self.v.armed:
            self.v.disarm(force=True, why="flight termination")
        return Result.ACCEPTED, "terminated"

    def crashed(self, impact) -> None:
        """The simulator says a ground contact was a crash: say so (never "Landing detected") and
        cut the motors (a broken vehicle; PX4's failure detector would lock it down)."""
        if self.crash is not None:
            return
        self.crash = impact
        self.v.failsafe = None
        self.v.event(Severity.EMERGENCY, impact.text)
        if self.v.armed:
            self.v.disarm(force=True, why="crash")

    def check(self) -> None:
        v = self.v
        stale = v.mode == OFFBOARD and v.armed and self.offboard_stale()
        if stale != self.stale:
            self.stale = stale
            if stale:
                self.stale_events += 1
                v.event(Severity.WARNING, f"Offboard setpoints stale ({v.store['COM_OF_STALE_T']:g} s): level hold")
            elif v.mode == OFFBOARD and v.armed:
                v.event(Severity.INFO, "Offboard setpoints back: following them")
        if v.mode == OFFBOARD and not v.offboard_fresh():
            if v.armed:
                v.event(Severity.CRITICAL, "Failsafe: offboard signal lost, holding")
                v.enter(HOLD, quiet=True)
                m = v.meas
                if m is not None and not v.landed:
                    # brake to a stop ahead, not back to where the signal was lost
                    v.nav.hold = Target(v.pc.stopping_point(m.p, m.v), yaw_of(m.q))
                v.failsafe = Failsafe(int(v.store["COM_OBL_RC_ACT"]),
                                      v.t_us + int(v.store["COM_FAIL_ACT_T"] * 1e6))
            else:
                v.event(Severity.INFO, "Offboard signal lost while disarmed: HOLD")
                v.enter(HOLD, quiet=True)
        fs = v.failsafe
        if fs is not None and not fs.done and v.t_us >= fs.due_us:
            fs.done = True
            self.act(fs.action)

    def act(self, action: int) -> None:
        v = self.v
        if action == 4:
            v.event(Severity.CRITICAL, "Failsafe: landing")
            v.enter(LAND, quiet=True)
        elif action == 3:
            v.event(Severity.CRITICAL, "Failsafe: returning to launch")
            v.enter(RTL, quiet=True)
        elif action == 6:
            v.event(Severity.CRITICAL, "Failsafe: terminating")
            self.terminate()
        elif action == 7:
            v.event(Severity.CRITICAL, "Failsafe: disarming")
            v.disarm(force=True, why="failsafe")
        # 0, 1, 2 (need sticks the SITL does not have) and 5: stay in hold
