"""``pacing.TickPacer``: ticks on the bridge's clock or on the vehicle's, against a vehicle
whose clock stops (a lockstep PX4 SITL starved of CPU). Simulated clocks, no sleeping."""
from __future__ import annotations

import numpy as np
import pytest

from px4_bridge.offboard import CannotKeepUp, OffboardConfig, cannot_keep_up
from px4_bridge.pacing import TickPacer
from px4_bridge.telemetry import StateSample

DT = 0.005


class _Clock:
    """Bridge clock that only moves when slept on."""

    def __init__(self):
        self.t = 0.0

    def now(self):
        return self.t

    def sleep(self, dt):
        self.t += max(dt, 0.0)

    def sleep_until(self, t):
        self.sleep(t - self.t)

    def wall(self, dt):
        return dt


class _Vehicle:
    """A vehicle clock that runs with the bridge's except for ``freeze`` (bridge s, start and
    length), during which it stands still; an estimate every 8 ms of vehicle time, delivered
    3 ms later."""

    def __init__(self, freeze=(1.0, 0.1)):
        self.clock, self.freeze = _Clock(), freeze

    def vehicle_time(self, t_bridge):
        a, n = self.freeze
        return t_bridge - min(max(t_bridge - a, 0.0), n)

    @property
    def estimate(self):
        tv = self.vehicle_time(self.clock.t - 0.003)
        tv = np.floor(tv / 0.008 + 1e-9) * 0.008
        # arrival: when the vehicle clock reached it, plus 3 ms
        a, n = self.freeze
        t_rx = tv + 0.003 + (n if tv >= a - 1e-12 else 0.0)
        return StateSample(tv, t_rx, np.zeros(3), np.zeros(3), np.eye(3), np.zeros(3), "test")


def _ticks(pace, n=400, **cfg):
    veh = _Vehicle()
    pacer = TickPacer(veh, OffboardConfig(pace=pace, **cfg), DT, cannot_keep_up(OffboardConfig(), DT))
    out = []
    for _ in range(n):
        tick = pacer.wait()
        est = veh.estimate
        out.append((tick.now, tick.t_tick, pacer.age(est, tick.t_tick), tick.late))
        veh.clock.sleep(0.0005)   # the tick's own work
    return np.array(out), pacer


def test_vehicle_pacing_waits_while_the_vehicle_clock_stands_still():
    ticks, pacer = _ticks("vehicle")
    now, t_tick, age, late = ticks.T
    assert np.allclose(np.diff(t_tick), DT, atol=1e-12)            # evenly spaced in vehicle time
    gaps = np.diff(now)
    assert gaps.max() > 0.09                                         # one wait over the freeze
    assert (age <= OffboardConfig().pace_ahead_max + 1e-9).all() and age.max() < OffboardConfig().coast_after
    assert pacer.overruns == 0 and late.max() < 0.002                # the vehicle's pause is no overrun
    # the vehicle time each tick stands for is never more than pace_ahead_max past the vehicle's
    veh = _Vehicle()
    assert all(tt <= veh.vehicle_time(nw) + OffboardConfig().pace_ahead_max + 1e-9 for nw, tt in zip(now, t_tick))


def test_bridge_pacing_runs_on_and_reads_the_pause_as_age():
    ticks, pacer = _ticks("bridge")
    now, t_tick, age, late = ticks.T
    assert np.allclose(np.diff(t_tick), DT, atol=1e-12)            # evenly spaced in bridge time
    assert np.diff(now).max() < 0.006                                 # no wait
    assert age.max() > 0.09                                           # the stall is seen as stale estimates
    assert pacer.overruns == 0


def test_late_ticks_are_counted_and_abort_when_most_are_late():
    veh = _Vehicle(freeze=(100.0, 0.0))
    pacer = TickPacer(veh, OffboardConfig(pace="vehicle"), DT, cannot_keep_up(OffboardConfig(), DT))
    with pytest.raises(CannotKeepUp, match="cannot keep up"):
        for _ in range(400):
            pacer.wait()
            veh.clock.sleep(0.012)   # a tick that takes 12 ms of a 5 ms period
    assert pacer.overruns > 100
    with pytest.raises(ValueError, match="offboard.pace"):
        OffboardConfig(pace="wall")


def test_no_estimate_yet_leaves_the_vehicle_schedule_alone():
    """Without any estimate there is no vehicle clock: the tick comes back at once (its link
    check then reports the missing telemetry) and the schedule is not started on the bridge's
    clock, which would mix the two time bases."""
    class Silent(_Vehicle):
        live = False

        @property
        def estimate(self):
            return _Vehicle.estimate.fget(self) if self.live else None

    veh = Silent()
    pacer = TickPacer(veh, OffboardConfig(pace="vehicle"), DT, cannot_keep_up(OffboardConfig(), DT))
    tick = pacer.wait()
    assert tick.late == 0.0 and pacer.t_next is None
    veh.clock.sleep(0.5)
    veh.live = True
    first = pacer.wait()                          # with estimates: the vehicle's clock
    assert first.t_tick <= veh.vehicle_time(veh.clock.t) + OffboardConfig().pace_ahead_max
    assert first.t_tick > 0.4
