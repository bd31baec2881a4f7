"""COMMAND_LONG / COMMAND_INT handling: every command addressed to us gets exactly one COMMAND_ACK.

Commands we do not implement get MAV_RESULT_UNSUPPORTED (never silence: MAVSDK and QGC retry
and time out otherwise). NaN parameters mean "unset", as MAVSDK sends them. Messages a command
asks for (AUTOPILOT_VERSION, HOME_POSITION, any stream) follow the ACK on the same link.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

from models.px4 import ARM_FORCE_MAGIC, MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Cmd, Result

from . import link as wire
from .link import Endpoint, mavlink as mav
from .telemetry import Snapshot, Telemetry
from .vehicle import Vehicle


@dataclass(frozen=True)
class CommandArgs:
    command: int
    p: tuple[float, float, float, float, float, float, float]   # param1..param7 (x, y, z for INT)
    sender: tuple[int, int]
    is_int: bool = False        # COMMAND_INT: p[4], p[5] are degE7 integers, p[6] per `frame`
    frame: int = 0


def args_of(msg) -> CommandArgs:
    if msg.get_type() == "COMMAND_INT":
        # x, y are int32 (deg*1e7 for global frames); none of the commands below use them as positions
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
    else:
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
    hdr = msg.get_header()
    is_int = msg.get_type() == "COMMAND_INT"
    return CommandArgs(int(msg.command), tuple(float(v) for v in p), (hdr.srcSystem, hdr.srcComponent),
                       is_int, int(msg.frame) if is_int else mav.MAV_FRAME_GLOBAL)


class CommandHandler:
    def __init__(self, vehicle: Vehicle, telemetry: Telemetry, missions, snapshot: Callable[[], Snapshot],
                 sysid: int = 1, compid: int = 1):
        self.v = vehicle
        self.tel = telemetry
        self.missions = missions
        self.snapshot = snapshot
        self.sysid, self.compid = sysid, compid
        self._table = {
            Cmd.COMPONENT_ARM_DISARM: self._arm_disarm,
            Cmd.DO_SET_MODE: self._set_mode,
            Cmd.NAV_TAKEOFF: lambda a, link: self.v.takeoff(a.p[6])[0],
            Cmd.NAV_LAND: lambda a, link: self.v.land()[0],
            Cmd.NAV_RETURN_TO_LAUNCH: lambda a, link: self.v.rtl()[0],
            Cmd.MISSION_START: self._mission_start,
            Cmd.DO_SET_MISSION_CURRENT: self._set_mission_current,
            Cmd.REQUEST_MESSAGE: self._request_message,
            Cmd.REQUEST_AUTOPILOT_CAPABILITIES: self._autopilot_capabilities,
            Cmd.SET_MESSAGE_INTERVAL: self._set_message_interval,
            Cmd.GET_HOME_POSITION: self._get_home,
            Cmd.DO_REPOSITION: self._reposition,
            Cmd.DO_CHANGE_SPEED: lambda a, link: self.v.change_speed(a.p[1])[0],
            Cmd.DO_FLIGHTTERMINATION: self._flight_termination,
        }
        self.followups: list[Callable[[], None]] = []

    @property
    def commands(self) -> tuple[int, ...]:
        """The MAV_CMD numbers this vehicle handles (every other command is acked UNSUPPORTED)."""
        return tuple(self._table)

    def for_me(self, msg) -> bool:
        return msg.target_system in (self.sysid, 0) and msg.target_component in (self.compid, 0)

    def handle(self, msg, link: Endpoint) -> None:
        """A COMMAND_LONG or COMMAND_INT: act, ACK, then send what it asked for."""
        if not self.for_me(msg):
            return   # someone else's command: not ours to answer
        a = args_of(msg)
        fn = self._table.get(a.command)
        self.followups = []
        if fn is None:
            result = Result.UNSUPPORTED
        else:
            try:
                result = fn(a, link)
            except (ValueError, TypeError, OverflowError):
                # a parameter that cannot be interpreted (Inf where an int is due): refuse, keep going
                result = Result.DENIED
        link.send(link.mav.command_ack_encode(a.command, int(result), 0, 0, a.sender[0], a.sender[1]))
        for f in self.followups:
            f()

    # -- the commands --------------------------------------------------------------------------
    def _arm_disarm(self, a: CommandArgs, link) -> int:
        force = int(a.p[1]) == ARM_FORCE_MAGIC if math.isfinite(a.p[1]) else False
        if a.p[0] == 1.0:
            return self.v.arm(force)[0]
        if a.p[0] == 0.0:
            return self.v.disarm(force)[0]
        return Result.DENIED   # PX4: "Unsupported ARM_DISARM param"

    def _flight_termination(self, a: CommandArgs, link) -> int:
        """PX4: param1 > 0.5 terminates (motors off, wherever the vehicle is); lower values are
        accepted and change nothing (termination cannot be undone in flight)."""
        if not math.isfinite(a.p[0]):
            return Result.DENIED
        return self.v.fs.terminate()[0] if a.p[0] > 0.5 else Result.ACCEPTED

    def _set_mode(self, a: CommandArgs, link) -> int:
        base = a.p[0]
        # Only the custom-mode flag matters; the SAFETY_ARMED bit senders set is ignored (PX4).
        if not math.isfinite(base) or not int(base) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return Result.DENIED
        return self.v.set_mode(int(a.p[1]), int(a.p[2]) if math.isfinite(a.p[2]) else 0)[0]

    def _mission_start(self, a: CommandArgs, link) -> int:
        first = int(a.p[0]) if math.isfinite(a.p[0]) and a.p[0] >= 0 else 0
        return self.v.mission_start(first)[0]

    def _reposition(self, a: CommandArgs, link) -> int:
        lat, lon, alt = a.p[4], a.p[5], a.p[6]
        if a.is_int:
            lat, lon = lat / 1e7, lon / 1e7
            if not math.isfinite(alt) or a.frame not in wire.GLOBAL_ALT_FRAMES:
                return Result.UNSUPPORTED_MAV_FRAME if math.isfinite(alt) else Result.DENIED
        if any(math.isinf(v) for v in (lat, lon, alt)):
            return Result.DENIED
        relative = a.is_int and a.frame in wire.RELATIVE_ALT_FRAMES
        target = wire.reposition_target_enu(lat, lon, alt, relative, self.v.home)
        return self.v.reposition(target, a.p[0])[0]

    def _set_mission_current(self, a: CommandArgs, link) -> int:
        if not math.isfinite(a.p[0]) or a.p[0] < 0:
            return Result.ACCEPTED if a.p[0] == -1 else Result.DENIED    # -1: keep the current item
        if not self.missions.set_current(int(a.p[0])):
            return Result.DENIED
        self.v.nav.on_mission_set_current(int(a.p[0]))
        for ep in self.tel.links:       # PX4 broadcasts the new MISSION_CURRENT
            self._send_later(ep, mav.MAVLINK_MSG_ID_MISSION_CURRENT)
        return Result.ACCEPTED

    def _send_later(self, link: Endpoint, msg_id: int) -> None:
        self.followups.append(lambda: self.tel.send(link, msg_id, self.snapshot()))

    def _request_message(self, a: CommandArgs, link) -> int:
        msg_id = int(a.p[0])
        if not self.tel.knows(msg_id):
            return Result.DENIED
        self._send_later(link, msg_id)
        return Result.ACCEPTED

    def _autopilot_capabilities(self, a: CommandArgs, link) -> int:
        self._send_later(link, mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        return Result.ACCEPTED

    def _get_home(self, a: CommandArgs, link) -> int:
        self._send_later(link, mav.MAVLINK_MSG_ID_HOME_POSITION)
        return Result.ACCEPTED

    def _set_message_interval(self, a: CommandArgs, link) -> int:
        msg_id, interval = int(a.p[0]), a.p[1]
        if not self.tel.streamable(msg_id) or not math.isfinite(interval) or interval < -1:
            return Result.DENIED
        self.tel.set_interval(link, msg_id, int(interval), self.snapshot().t_us)
        return Result.ACCEPTED
