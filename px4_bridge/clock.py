"""A monotonic clock in vehicle seconds, optionally running faster or slower than wall time.

``time_scale`` is vehicle seconds per wall second (PX4's ``PX4_SIM_SPEED_FACTOR`` with
lockstep). Every period and timeout in the bridge and in the peer is written in vehicle
seconds and goes through one of these, so both sides stay consistent as long as they use
the same scale. A scale other than 1 is only meaningful against a simulator running at
that speed, and only if the companion loop keeps up (the offboard loop counts overruns).
"""
from __future__ import annotations

import threading
import time


class Clock:
    def __init__(self, time_scale: float = 1.0):
        if not (time_scale > 0 and time_scale < 1e3):
            raise ValueError(f"time_scale must be in (0, 1000) vehicle s per wall s, got {time_scale}")
        self.time_scale = float(time_scale)
        self._t0 = time.monotonic()

    def now(self) -> float:
        """Vehicle seconds since this clock was made."""
        return (time.monotonic() - self._t0) * self.time_scale

    def sleep(self, dt: float):
        if dt > 0:
            time.sleep(dt / self.time_scale)

    def sleep_until(self, t: float):
        self.sleep(t - self.now())

    def wait(self, event: threading.Event, dt: float) -> bool:
        """``event.wait`` for ``dt`` vehicle seconds."""
        return event.wait(max(dt, 0.0) / self.time_scale)

    def wall(self, dt: float) -> float:
        """Wall seconds for ``dt`` vehicle seconds."""
        return dt / self.time_scale
