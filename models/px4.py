"""PX4's MAVLink vocabulary, in one place for both wings: flight modes and their custom_mode
packing, every MAV_CMD number quadgp knows (commands and mission items), MAV_RESULT words, landed states.

No pymavlink here: the numbers are the MAVLink common dialect's and PX4's (px4_custom_mode.h),
written once, so the vehicle (sitl/) and the companion (offboard/) cannot spell them differently.
pymavlink 2.4.50's bundled dialect lacks some newer names (MAV_RESULT_UNSUPPORTED_MAV_FRAME is 9
in the current common.xml), which is one more reason not to look them up there.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128
MAV_STATE_CRITICAL = 5       # HEARTBEAT.system_status: a failsafe is active
MAV_STATE_EMERGENCY = 6      # HEARTBEAT.system_status: crashed or flight terminated (PX4 on failure)


class Main(IntEnum):
    """PX4 main modes (px4_custom_mode.h)."""
    MANUAL = 1
    ALTCTL = 2
    POSCTL = 3
    AUTO = 4
    ACRO = 5
    OFFBOARD = 6
    STABILIZED = 7


class AutoSub(IntEnum):
    """PX4 AUTO sub modes."""
    READY = 1
    TAKEOFF = 2
    LOITER = 3
    MISSION = 4
    RTL = 5
    LAND = 6


@dataclass(frozen=True)
class Mode:
    """A PX4 flight mode: main and sub mode, packed on the wire as main << 16 | sub << 24."""
    main: int
    sub: int = 0

    @property
    def custom_mode(self) -> int:
        return pack(self.main, self.sub)

    @property
    def name(self) -> str:
        return MODE_NAMES.get(self, f"main {self.main} sub {self.sub}")

    @staticmethod
    def of(custom_mode: int) -> "Mode":
        return Mode(*unpack(custom_mode))


def pack(main: int, sub: int = 0) -> int:
    """PX4's custom_mode: main << 16 | sub << 24."""
    return (int(main) << 16) | (int(sub) << 24)


def unpack(custom_mode: int) -> tuple[int, int]:
    """(main, sub) of a PX4 custom_mode."""
    return (int(custom_mode) >> 16) & 0xFF, (int(custom_mode) >> 24) & 0xFF


TAKEOFF = Mode(Main.AUTO, AutoSub.TAKEOFF)
HOLD = Mode(Main.AUTO, AutoSub.LOITER)
MISSION = Mode(Main.AUTO, AutoSub.MISSION)
RTL = Mode(Main.AUTO, AutoSub.RTL)
LAND = Mode(Main.AUTO, AutoSub.LAND)
OFFBOARD = Mode(Main.OFFBOARD)
MANUAL_MAINS = (Main.MANUAL, Main.ALTCTL, Main.POSCTL, Main.ACRO, Main.STABILIZED)

MODE_NAMES: dict[Mode, str] = {
    TAKEOFF: "TAKEOFF", HOLD: "HOLD", MISSION: "MISSION", RTL: "RTL", LAND: "LAND", OFFBOARD: "OFFBOARD",
    Mode(Main.POSCTL): "POSCTL", Mode(Main.ALTCTL): "ALTCTL", Mode(Main.STABILIZED): "STABILIZED",
    Mode(Main.MANUAL): "MANUAL", Mode(Main.ACRO): "ACRO",
}


def mode_name(custom_mode: int | None) -> str:
    """A custom_mode as PX4 names it ("unknown" for None)."""
    if custom_mode is None:
        return "unknown"
    mode = Mode.of(custom_mode)
    return MODE_NAMES.get(mode, f"custom_mode {int(custom_mode):#010x}")


class Cmd(IntEnum):
    """MAV_CMD numbers (common.xml), the one spelling in quadgp: the commands quadgp sends or
    handles (COMMAND_LONG / COMMAND_INT) and every mission, fence and rally item command it
    knows (accepted or refused: models.mission says which)."""
    NAV_WAYPOINT = 16
    NAV_LOITER_UNLIM = 17
    NAV_LOITER_TURNS = 18
    NAV_LOITER_TIME = 19
    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    NAV_LOITER_TO_ALT = 31
    NAV_ROI = 80                          # deprecated alias of DO_SET_ROI
    NAV_SPLINE_WAYPOINT = 82
    NAV_VTOL_TAKEOFF = 84
    NAV_VTOL_LAND = 85
    NAV_DELAY = 93
    CONDITION_DELAY = 112
    CONDITION_DISTANCE = 114
    CONDITION_YAW = 115
    DO_SET_MODE = 176
    DO_JUMP = 177
    DO_CHANGE_SPEED = 178
    DO_SET_HOME = 179
    DO_SET_SERVO = 183
    DO_FLIGHTTERMINATION = 185      # param1 > 0.5: motors off at once (PX4 accepts it from any link)
    DO_SET_ACTUATOR = 187
    DO_LAND_START = 189
    DO_REPOSITION = 192
    DO_SET_ROI_LOCATION = 195
    DO_SET_ROI_WPNEXT_OFFSET = 196
    DO_SET_ROI_NONE = 197
    DO_CONTROL_VIDEO = 200
    DO_SET_ROI = 201                      # deprecated: param1 MAV_ROI mode
    DO_DIGICAM_CONTROL = 203
    DO_MOUNT_CONFIGURE = 204
    DO_MOUNT_CONTROL = 205
    DO_SET_CAM_TRIGG_DIST = 206
    DO_GRIPPER = 211
    DO_SET_CAM_TRIGG_INTERVAL = 214
    DO_SET_MISSION_CURRENT = 224
    PREFLIGHT_REBOOT_SHUTDOWN = 246
    OBLIQUE_SURVEY = 260
    MISSION_START = 300
    COMPONENT_ARM_DISARM = 400
    GET_HOME_POSITION = 410
    SET_MESSAGE_INTERVAL = 511
    REQUEST_MESSAGE = 512
    REQUEST_AUTOPILOT_CAPABILITIES = 520
    SET_CAMERA_MODE = 530
    SET_CAMERA_ZOOM = 531
    SET_CAMERA_FOCUS = 532
    SET_CAMERA_SOURCE = 534
    DO_GIMBAL_MANAGER_PITCHYAW = 1000
    DO_GIMBAL_MANAGER_CONFIGURE = 1001
    IMAGE_START_CAPTURE = 2000
    IMAGE_STOP_CAPTURE = 2001
    DO_TRIGGER_CONTROL = 2003
    VIDEO_START_CAPTURE = 2500
    VIDEO_STOP_CAPTURE = 2501
    DO_VTOL_TRANSITION = 3000
    CONDITION_GATE = 4501
    NAV_FENCE_RETURN_POINT = 5000
    NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
    NAV_FENCE_POLYGON_VERTEX_EXCLUSION = 5002
    NAV_FENCE_CIRCLE_INCLUSION = 5003
    NAV_FENCE_CIRCLE_EXCLUSION = 5004
    NAV_RALLY_POINT = 5100
    DO_WINCH = 42600


def cmd_name(command: int) -> str:
    """A MAV_CMD number as its name ("NAV_WAYPOINT (16)"), or "command N" if quadgp has no name."""
    try:
        return f"{Cmd(int(command)).name} ({int(command)})"
    except ValueError:
        return f"command {int(command)}"


ARM_FORCE_MAGIC = 21196      # COMPONENT_ARM_DISARM param2: skip the pre-arm checks (PX4)


class Result(IntEnum):
    """MAV_RESULT (COMMAND_ACK.result)."""
    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5
    CANCELLED = 6
    COMMAND_LONG_ONLY = 7
    COMMAND_INT_ONLY = 8
    UNSUPPORTED_MAV_FRAME = 9


RESULT_WORDS = {Result.ACCEPTED: "accepted", Result.TEMPORARILY_REJECTED: "temporarily rejected",
                Result.DENIED: "denied", Result.UNSUPPORTED: "unsupported", Result.FAILED: "failed",
                Result.IN_PROGRESS: "in progress", Result.CANCELLED: "cancelled",
                Result.COMMAND_LONG_ONLY: "COMMAND_LONG only", Result.COMMAND_INT_ONLY: "COMMAND_INT only",
                Result.UNSUPPORTED_MAV_FRAME: "unsupported frame"}


def result_words(code: int) -> str:
    """A MAV_RESULT as words, for messages to people."""
    try:
        return RESULT_WORDS[Result(int(code))]
    except ValueError:
        return f"unknown result {int(code)}"


class LandedState(IntEnum):
    """MAV_LANDED_STATE (EXTENDED_SYS_STATE.landed_state)."""
    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class Severity(IntEnum):
    """MAV_SEVERITY (STATUSTEXT.severity)."""
    EMERGENCY = 0
    ALERT = 1
    CRITICAL = 2
    ERROR = 3
    WARNING = 4
    NOTICE = 5
    INFO = 6
    DEBUG = 7


MSG_ID_HOME_POSITION = 242
MSG_ID_AUTOPILOT_VERSION = 148
