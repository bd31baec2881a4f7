"""Landed detection, a module of its own as PX4's land_detector is: the commander (sitl.vehicle)
reads its verdict and decides what follows (the "Landing detected" text, auto-disarm).

The simulator says when the airframe rests on the ground; "landed" waits for that to hold for
LANDED_DEBOUNCE_US, so a bounce on touchdown does not count, while leaving the ground counts at once.
"""
from __future__ import annotations

LANDED_DEBOUNCE_US = 300_000   # on the ground this long before "landed"


class LandDetector:
    def __init__(self):
        self.landed = True
        self.landed_since_us = 0
        self._ground_since_us: int | None = -LANDED_DEBOUNCE_US

    def update(self, t_us: int, on_ground: bool) -> str:
        """"landed" or "airborne" when the verdict changed at t_us, else ""."""
        if on_ground:
            if self._ground_since_us is None:
                self._ground_since_us = t_us
            if not self.landed and t_us - self._ground_since_us >= LANDED_DEBOUNCE_US:
                self.landed = True
                self.landed_since_us = t_us
                return "landed"
            return ""
        self._ground_since_us = None
        if self.landed:
            self.landed = False
            return "airborne"
        return ""
