"""When the control ticks of an OFFBOARD loop run: on the bridge's clock or on the vehicle's.

Both loops (the companion's ``offboard.OffboardLoop`` and ``stock.StockPX4``) tick every
``dt`` and index their reference by the tick count, so the reference runs on whichever
clock paces the ticks. :class:`TickPacer` holds that schedule and the late-tick accounting
(a tick more than ``dt`` late is an overrun; more than ``max_late_fraction`` of the last
second's ticks late: :class:`offboard.CannotKeepUp`).

``pace = "bridge"``: tick k at ``t_0 + k dt`` on the bridge clock (``clock.py``). Right for a
vehicle whose clock is real time; when telemetry stops, the loop goes on (the ESO coasts).

``pace = "vehicle"``: tick k when the *vehicle's* clock reaches ``τ_0 + k dt``. The vehicle's
clock is read from the estimates: ``now − offset`` (``telemetry.SampleAge.offset``: the
bridge-minus-vehicle offset of the fastest recent delivery), but never more than
``pace_ahead_max`` s past the newest estimate's own time. A PX4 SITL in lockstep (SIH)
stops its clock, its physics and its estimator whenever it is starved of CPU; measured on
this project's 2-core host: 70–110 ms at a time, the vehicle clock 275 ms behind the bridge's
after one 10 s task, with the estimates arriving on time in vehicle time. Paced by the
bridge clock, the reference ran 0.3–0.4 m ahead of the frozen vehicle at 4 m/s and the ESO
coasted 280 ms; the flight's RMSE went from 0.09 to 0.56 m. Paced by the vehicle's clock the
loop waits while the vehicle is stopped, so reference, estimate and command stay on one
time base. On real hardware the two clocks agree and only a telemetry gap longer than
``pace_ahead_max`` differs: the loop then holds its last setpoint (PX4 keeps flying it, and
its own offboard-loss failsafe, COM_OF_LOSS_T, covers a gap that lasts) instead of coasting.

The tick's instant ``t_tick`` is on the pacing clock; :meth:`TickPacer.age` is how old an
estimate is at that instant (what it is extrapolated by), on the same clock.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass

from .telemetry import SampleAge

PACES = ("bridge", "vehicle")
_POLL_S = 0.001       # s between looks for a newer estimate while the vehicle's clock stands still
_REANCHOR_S = 0.1     # s behind the schedule: take the time as it comes, never burst to catch up


@dataclass(frozen=True)
class Tick:
    now: float      # bridge clock at the tick's start, s
    t_tick: float   # the tick's instant on the pacing clock (bridge or vehicle), s
    late: float     # s the tick started after it was due (bridge clock), >= 0


class TickPacer:
    """The tick schedule of one flight (see the module docstring); ``cfg`` an
    ``OffboardConfig`` (``pace``, ``pace_ahead_max``, ``max_late_fraction``,
    ``telemetry_timeout``), ``on_late(n_late, n_window)`` raises the abort for a loop that
    cannot keep up."""

    def __init__(self, link, cfg, dt: float, on_late):
        self.link, self.cfg, self.dt, self.on_late = link, cfg, float(dt), on_late
        self.ages = SampleAge()
        self.t_next = None
        self.overruns = 0
        self.late_s = []   # per tick, bridge seconds
        self._window = collections.deque(maxlen=max(1, int(round(1.0 / self.dt))))
        self._recent = collections.deque(maxlen=16)   # (t_vehicle, t_rx) of the estimates seen

    def age(self, est, t_tick: float) -> float:
        """Seconds from ``est``'s instant to the tick's (bridge: ``SampleAge``; vehicle: exact)."""
        self.ages.update(est)
        if self.cfg.pace == "vehicle":
            return t_tick - est.t_vehicle
        return self.ages.age(est, t_tick)

    def wait(self) -> Tick:
        """Sleep until the next tick is due and return it (raises through ``on_late``)."""
        clock = self.link.clock
        if self.cfg.pace == "vehicle":
            if self.link.estimate is None:   # no vehicle clock to read: the tick's link check reports it
                now = clock.now()
                return Tick(now, now, 0.0)
            now, t_tick, late = self._wait_vehicle(clock)
        else:
            if self.t_next is None:
                self.t_next = clock.now()
            clock.sleep_until(self.t_next)
            now = clock.now()
            late = now - self.t_next
            t_tick = now if late > _REANCHOR_S else self.t_next
        self.t_next = t_tick + self.dt
        self._account(late)
        return Tick(now, t_tick, max(late, 0.0))

    def _vehicle_now(self, now: float, est) -> float:
        return min(now - self.ages.offset, est.t_vehicle + self.cfg.pace_ahead_max)

    def _seen(self, est):
        self.ages.update(est)
        if not self._recent or self._recent[-1] != (est.t_vehicle, est.t_rx):
            self._recent.append((est.t_vehicle, est.t_rx))

    def _wait_vehicle(self, clock):
        link, cap = self.link, self.cfg.pace_ahead_max
        est = link.estimate
        self._seen(est)
        if self.t_next is None:
            self.t_next = self._vehicle_now(clock.now(), est)
        while True:
            now = clock.now()
            est = link.estimate
            self._seen(est)
            if est.t_vehicle + cap < self.t_next:
                # the vehicle's clock has not been seen to reach this tick: it may stand still
                if now - est.t_rx > self.cfg.telemetry_timeout:
                    return now, self.t_next, 0.0   # no estimate at all: the tick's link check reports it
                clock.sleep(_POLL_S)
                continue
            # due when the clock says the vehicle is there and an estimate has shown it (after a
            # stop the window's offset is the old, smaller one until it ages out)
            shown = min(t_rx for t_v, t_rx in self._recent if t_v + cap >= self.t_next)
            due = max(self.t_next + self.ages.offset, shown)
            if now < due:
                clock.sleep_until(due)
                continue
            late = now - due
            t_tick = self._vehicle_now(now, est) if late > _REANCHOR_S else self.t_next
            return now, t_tick, late

    def _account(self, late: float):
        self._window.append(late > self.dt)
        self.late_s.append(self.link.clock.wall(max(late, 0.0)))
        if late > self.dt:
            self.overruns += 1
            w = self._window
            if len(w) == w.maxlen and sum(w) > self.cfg.max_late_fraction * w.maxlen:
                self.on_late(sum(w), w.maxlen)
