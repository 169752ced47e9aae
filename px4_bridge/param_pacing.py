"""When the bridge may send a PARAM_SET: in short bursts that cannot meet PX4's parameter autosave.

PX4 saves its parameters by itself after a change (``src/lib/parameters/autosave.cpp``,
v1.16): the first change schedules a save 300 ms later, and saves are rate-limited to one
per 2 s (a change 0.3–2 s after the last save is saved 2 s after that save); changes made
while a save is scheduled join it. A parameter write that arrives *while* the save runs
makes the save's check fail, and PX4 retries it: on a lockstep PX4 v1.16 SITL that retry
hung the simulator (it froze after the bridge restored its parameters at AUTO.LAND). On
boards that save to flash, a save requested while armed is deferred until disarm
(re-checked every second).

So every write goes out in a *burst* (:class:`WritePacer`):

* a burst starts only when ``quiet_s`` (default 2.5 s) have passed since the previous
  burst's first write, and all its writes go out within ``burst_s`` (default 0.2 s) of its
  first one; a write that would go later waits for the gap and starts the next burst (the
  burst is cut, the rest resumes after the gap);
* ``burst_s`` < 300 ms: every write of a burst reaches the vehicle before the save its first
  write scheduled begins: a write joins a burst only if, sent now, it lands (``lead``: the
  recent round trip) within ``burst_s`` of the first; 0.1 s is left for delivery and
  processing jitter beyond that (a vehicle that stalls for longer after taking a burst's
  first write can still take the last one inside the save: nothing on the sending side can
  see that coming);
* ``quiet_s`` >= 2.5 s: that save starts 0.3–2.0 s after the burst's first write (the
  rate limit: the previous save was at least 0.5 s before it, so it waits at most 1.5 s
  more) and has 0.5 s to finish before the next write. Reads (PARAM_REQUEST_READ) change
  nothing and go out at any time.
* after a write made while the vehicle was armed, the first write after the disarm is seen
  waits ``quiet_s`` from then (the deferred flash save runs within ~1 s of the disarm).

Times are on the clock the caller gives (``clock.now()``, vehicle seconds: the bridge's
``Clock``, scaled by its ``time_scale`` for a lockstep SITL at PX4_SIM_SPEED_FACTOR, or a
vehicle clock read from its telemetry); the waits sleep with ``sleep`` (vehicle seconds of
the bridge's clock) in steps, and a vehicle clock that stands still for ``stall_s`` of
sleeping raises :class:`PacingStalled` (a frozen vehicle may be frozen in its save).
"""
from __future__ import annotations

import threading
from typing import Callable, List, Optional

BURST_S = 0.2    # s, longest span of one burst's writes (PX4's save starts 0.3 s after the first)
QUIET_S = 2.5    # s from a burst's first write to the next write (save at <= 2.0 s, + 0.5 s to finish)
_STEP_S = 0.05   # s, longest single sleep while waiting for the vehicle's clock
_MIN_STEP_S = 0.002


class PacingStalled(RuntimeError):
    """The vehicle's clock did not advance while a write was waiting for the quiet gap."""


class WritePacer:
    """The burst schedule of the parameter writes to one vehicle (module docstring).

    ``clock``: ``now()`` in vehicle seconds; ``sleep(dt)``: sleeps ``dt`` seconds of the
    bridge's clock (default ``clock.sleep``). ``history`` keeps the last ``keep`` bursts as
    lists of write times (for logs and tests). Thread-safe."""

    def __init__(self, clock, burst_s: float = BURST_S, quiet_s: float = QUIET_S,
                 sleep: Optional[Callable[[float], None]] = None, stall_s: float = 10.0, keep: int = 64):
        if not 0.0 < burst_s < 0.3:
            raise ValueError(f"burst_s must be in (0, 0.3) s (PX4 saves 0.3 s after a change), got {burst_s}")
        if not quiet_s >= 2.3:
            raise ValueError(f"quiet_s must be >= 2.3 s (PX4's save may start 2.0 s after a burst's first write "
                             f"and must then finish), got {quiet_s}")
        if not stall_s > 0:
            raise ValueError(f"stall_s must be > 0 s, got {stall_s}")
        self.clock, self.burst_s, self.quiet_s, self.stall_s = clock, float(burst_s), float(quiet_s), float(stall_s)
        self._sleep = sleep or clock.sleep
        self.first: Optional[float] = None   # vehicle time of the current/last burst's first write
        self.history: List[List[float]] = []
        self.keep = keep
        self.waits = 0                       # writes that waited for the quiet gap (a burst cut or a new one)
        self._open = False                   # whether the burst of ``first`` takes more writes
        self._wrote_armed = False
        self._lock = threading.RLock()

    def before_write(self, armed: bool = False, lead: float = 0.0) -> float:
        """Block until a write may go out now (it must be sent right after); returns its
        vehicle time. ``armed``: whether the vehicle is armed now (a write while armed is
        saved after the disarm on boards that save to flash). ``lead``: s the write takes to
        reach the vehicle and be taken (e.g. the round trip of the last confirmations): a
        write joins the burst only if it lands within ``burst_s`` of the burst's first
        (at most ``burst_s`` / 2 is counted, so a burst always takes a few writes)."""
        with self._lock:
            if self._wrote_armed and not armed:
                self._wrote_armed = False
                self.hold()  # its deferred save runs after the disarm: keep the gap from now
            now = self.clock.now()
            lead = min(max(float(lead), 0.0), self.burst_s / 2)
            if self.first is not None and (not self._open or now + lead - self.first > self.burst_s):
                if now - self.first < self.quiet_s:
                    self.waits += 1
                now = self.wait_until(self.first + self.quiet_s)
                self.first = None
            if self.first is None:  # a new burst
                self.first, self._open = now, True
                self.history.append([])
                del self.history[:-self.keep]
            self.history[-1].append(now)
            self._wrote_armed |= bool(armed)
            return now

    def hold(self):
        """A save may be pending from now (as after a write): the next write waits ``quiet_s``."""
        with self._lock:
            self.first, self._open = self.clock.now(), False

    def settle(self):
        """Block until the quiet gap after the last burst has passed (so that whatever writes
        next, this bridge or another tool, cannot meet the save it started)."""
        with self._lock:
            if self.first is not None:
                self.wait_until(self.first + self.quiet_s)

    def wait_until(self, t: float) -> float:
        """Sleep until the vehicle clock reads ``t``; returns the time it reads then. Raises
        :class:`PacingStalled` once ``stall_s`` of sleeping passed without the clock moving."""
        stalled, last = 0.0, self.clock.now()
        while True:
            now = self.clock.now()
            if now >= t:
                return now
            if now > last:
                stalled, last = 0.0, now
            elif stalled >= self.stall_s:
                raise PacingStalled(f"the vehicle's clock stood still at {now:.3f} s for {stalled:.3g} s while a "
                                    f"parameter write waited for PX4's autosave to finish")
            step = min(max(t - now, _MIN_STEP_S), _STEP_S)  # a slower vehicle clock: never a vanishing step
            self._sleep(step)
            stalled += step
