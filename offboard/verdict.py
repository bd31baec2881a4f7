"""Whether the flight the offboard process reports really happened (offboard.app's exit codes 4, 5).

The process must not report a landing the vehicle did not make, nor a flight that did not track:

- the vehicle says it crashed (STATUSTEXT "crash: impact X m/s, tilt Y deg", sent by the SITL on
  a ground contact above its speed or tilt threshold) or that its flight was terminated
  ("Flight termination", MAV_CMD_DO_FLIGHTTERMINATION), or it disarmed in the air: exit 4;
- the estimator restarted more than ``[offboard] max_estimator_restarts`` times (a storm of
  outliers or gaps: what it tracks is no longer the vehicle), or the estimated tilt went beyond
  ``[offboard] max_tilt`` deg: exit 5, after a HOLD request and the usual LAND.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from models import px4

from .link import LinkError
from .settings import OffboardSettings

EXIT_CRASH = 4          # the vehicle crashed, was terminated or disarmed in the air
EXIT_NOT_TRACKED = 5    # estimator restart storm or tilt beyond [offboard] max_tilt
FOLLOW_DOWN_S = 10.0    # simulated s to follow a vehicle without motors down for its verdict


@dataclass(frozen=True)
class Bad:
    """Why the flight must end now: the message, the exit code, and whether to request HOLD (and
    then land) or leave the vehicle alone (it has no motors)."""
    why: str
    code: int
    hold: bool


class FlightVerdict:
    """Watches the vehicle's words and the estimate; see the module docstring."""

    def __init__(self, settings: OffboardSettings):
        self.s = settings
        self.crash: str | None = None       # the vehicle's "crash: ..." text
        self.terminated = False
        self._told = False

    def on_text(self, text: str) -> None:
        """Every STATUSTEXT (as "vehicle: ...") and link note."""
        if text.startswith("vehicle: crash:") and self.crash is None:
            self.crash = text[len("vehicle: "):]
        elif text.startswith("vehicle: Flight termination"):
            self.terminated = True

    def check(self, x_est, restarts: int, armed: bool, flying: bool) -> Bad | None:
        """After every control step (``flying``: in OFFBOARD on the reference)."""
        if self.crash is not None:
            return Bad(f"the vehicle reports {self.crash!r}", EXIT_CRASH, hold=False)
        if self.terminated:
            return Bad("the vehicle's flight was terminated (motors off)", EXIT_CRASH, hold=False)
        if flying and not armed:
            return Bad("the vehicle disarmed in the air", EXIT_CRASH, hold=False)
        if restarts > self.s.max_estimator_restarts:
            return Bad(f"did not track: {restarts} estimator restarts (more than [offboard] "
                       f"max_estimator_restarts = {self.s.max_estimator_restarts})", EXIT_NOT_TRACKED, hold=True)
        tilt = math.degrees(math.acos(max(-1.0, min(1.0, 1.0 - 2.0 * (x_est[4] ** 2 + x_est[5] ** 2)))))
        if tilt > self.s.max_tilt:
            return Bad(f"did not track: estimated tilt {tilt:.0f} deg (beyond [offboard] max_tilt = "
                       f"{self.s.max_tilt:g} deg)", EXIT_NOT_TRACKED, hold=True)
        return None

    def follow_down(self, session, code: int) -> int:
        """The vehicle lost its motors in the air: idle (bounded) until it says it crashed or is on
        the ground; exit 4 for a crash, else ``code`` as it was."""
        st = session.link.status
        t_end = session.t + FOLLOW_DOWN_S
        try:
            while self.crash is None and session.t < t_end and st.landed_state != px4.LandedState.ON_GROUND:
                session.idle_tick()
        except LinkError:
            pass
        return self.final_code(code, session)

    def final_code(self, code: int, session) -> int:
        """Never 0 (nor the plain "ended early" 1) for a vehicle that crashed."""
        if self.crash is not None and code in (0, 1, EXIT_CRASH):
            if not self._told:
                self._told = True
                session.event(f"the vehicle crashed: {self.crash}")
            return EXIT_CRASH
        return code
