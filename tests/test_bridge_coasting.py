"""The bridge's use of stale telemetry: ``telemetry.SampleAge`` and the ESO coasting on its
model (``OffboardConfig.coast_after``) instead of being corrected towards an old sample.
No network: the offboard loop's tick runs against a stand-in link with scripted estimates."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from metatune_torch import layout as L
from metatune_torch.artefact import Artefact
from metatune_torch.disturbances import WindProfile
from metatune_torch.evaluation.plant import EvalPlant, PlantParams
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.online import OnlineController
from metatune_torch.tasks import make_tasks
from metatune_torch.vehicles import SIH_QUADX
from px4_bridge import leadin
from px4_bridge.offboard import OffboardConfig, OffboardLoop
from px4_bridge.telemetry import SampleAge, StateSample

DT = 0.005


def _sample(t_vehicle, t_rx, p=(0.0, 0.0, -2.0), v=(0.0, 0.0, 0.0), R=None, W=(0.0, 0.0, 0.0)):
    return StateSample(t_vehicle, t_rx, np.asarray(p, float), np.asarray(v, float),
                       np.eye(3) if R is None else np.asarray(R, float), np.asarray(W, float), "test")


def test_sample_age_counts_late_delivery():
    age = SampleAge(window=1.0)
    # delivered 8-11 ms after their vehicle time, on a clock 100 s ahead of the vehicle's
    for i, lag in enumerate((0.010, 0.008, 0.011, 0.009)):
        s = _sample(0.01 * i, 100.0 + 0.01 * i + lag)
        age.update(s)
    assert age.age(s, s.t_rx) == pytest.approx(0.009 - 0.008, abs=1e-12)
    # a sample delivered 60 ms late (a burst after a stall) is 60 ms old on arrival, which
    # t_now − t_rx (0) cannot tell
    late = _sample(0.05, 100.0 + 0.05 + 0.008 + 0.060)
    age.update(late)
    assert age.age(late, late.t_rx) == pytest.approx(0.060, abs=1e-12)
    assert late.extrapolated(late.t_rx, 0.05).p[2] == late.p[2]      # receipt-based: no age
    # the minimum ages out of the window: a clock drift is followed
    for i in range(200):
        s = _sample(1.0 + 0.01 * i, 100.0 + 1.0 + 0.01 * i + 0.020)
        age.update(s)
    assert age.age(s, s.t_rx) == pytest.approx(0.0, abs=1e-12)
    # extrapolation by a given age, capped
    mv = _sample(0.0, 0.0, v=(2.0, 0.0, 0.0))
    assert mv.extrapolated(0.0, 0.05, age=0.01).p[0] == pytest.approx(0.02)
    assert mv.extrapolated(0.0, 0.05, age=0.2).p[0] == pytest.approx(0.10)


def test_sample_age_follows_a_drifting_vehicle_clock():
    """A vehicle clock 1.9 % slow (measured on PX4 SITL SIH at speed factor 1, loaded host):
    a fresh sample must not look old, or the ESO would coast on every tick."""
    age = SampleAge()
    worst = 0.0
    for i in range(500):                       # 5 s of ODOMETRY at 100 Hz
        t_rx = 0.01 * i + 0.008
        s = _sample(0.01 * i * (1 - 0.019), t_rx)
        age.update(s)
        worst = max(worst, age.age(s, t_rx))
    assert worst < 0.005 < OffboardConfig().coast_after, worst
    with pytest.raises(ValueError, match="window"):
        SampleAge(window=0.0)


class _Link:
    """What ``OffboardLoop._tick`` reads from a ``MavLink``, scripted."""

    mode_name, armed, truth = "OFFBOARD", True, None

    def __init__(self):
        self.estimate, self.sent = None, 0

    def heartbeat_age(self):
        return 0.0

    def send_attitude_target(self, *a, **k):
        self.sent += 1


def _fly(coast_after, stall=(300, 312), jump=0.0, **cfg):
    """A 4 m/s circle on the evaluation plant (no noise, no latency), flown by the offboard
    loop's tick; the plant gets each tick's command. Every 10 ms an estimate arrives, except
    for the ticks in ``stall`` (60 ms, a link or PX4 hiccup); the estimates after it are
    ``jump`` m north of the truth (what a coast's error looks like to the ESO: on PX4 SITL
    15 cm after a 215 ms stall). ``cfg``: more OffboardConfig settings. Returns (loop, max
    |d̂_f| N over the stall and the 0.1 s after it, max |d̂_f| N in the 0.5 s before it)."""
    art = Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=DT, gains=torch.tensor(DEFAULT_GAINS))
    n = stall[1] + 40
    tasks = make_tasks(["circle_2d"], [4.0], [WindProfile()], n, dt=DT)
    plant = EvalPlant(SIH_QUADX, PlantParams(physics_dt=0.001, latency=0.0), 1)
    plant.reset(tasks.x0[:, :L.X_BODY_DIM])
    link = _Link()
    loop = OffboardLoop(link, art, OffboardConfig(coast_after=coast_after, **cfg), params=None)
    loop.rate_gain = np.full(3, 0.4)
    chunk = leadin.Chunk(tasks.ref[0], tasks.task_features[0], None, "circle")
    ctl = OnlineController(art, 1)
    no_noise, zero = torch.zeros(1, 9, dtype=torch.float64), torch.zeros(1, 6, dtype=torch.float64)
    dF = []
    for k in range(n):
        t = k * DT
        if k % 2 == 0 and not (stall[0] <= k < stall[1]):
            x = plant.state[0].numpy()
            p = x[0:3] + (np.array([jump, 0.0, 0.0]) if k >= stall[1] else 0.0)
            link.estimate = _sample(t, t, p, x[3:6], x[6:15].reshape(3, 3), x[15:18])
        loop._tick(ctl, chunk, k, t, t, None)
        plant.step(ctl.u, zero, DT)
        dF.append(float(ctl.xh[0, L.XH_DF].abs().max()))
    dF = np.array(dF)
    return loop, dF[stall[0]:stall[1] + 20].max(), dF[stall[0] - 100:stall[0]].max()


def test_the_eso_coasts_through_a_telemetry_stall():
    held, worst_held, before_held = _fly(coast_after=1.0)   # never: the extrapolated, then held sample
    coasted, worst, before = _fly(coast_after=0.025)
    assert held.coasted == 0 and coasted.coasted >= 6      # the stall's ticks past 25 ms
    assert before == pytest.approx(before_held, abs=1e-12)  # nothing differs before the stall
    # corrected towards an extrapolated (then held) sample, the ESO reads the stall as a push;
    # coasting on its model, it keeps its estimate
    assert worst_held > 3 * before + 0.2 and worst < before + 0.1, (worst_held, worst, before)


def test_a_long_stall_ends_in_a_resync_not_a_disturbance():
    """After 0.2 s of coasting (PX4 SITL: 43 ticks, 15 cm of coast error), correcting the ESO
    towards the fresh sample read the error as a push (d̂_f 0.6 -> 7.7 N in 40 ms, then a
    1.5 m excursion); with ``resync_after`` its states are put on the sample instead."""
    stall = (300, 340)
    plain, worst_plain, before = _fly(0.025, stall, jump=0.15, resync_after=0.0)
    resync, worst, before_r = _fly(0.025, stall, jump=0.15)           # default resync_after 0.05 s
    assert plain.resynced == 0 and resync.resynced == 1
    assert before_r == pytest.approx(before, abs=1e-12)
    assert worst_plain > before + 2.0 and worst < before + 0.3, (worst_plain, worst, before)
    # a coast shorter than resync_after is corrected as before (the 60 ms stall of the test above)
    short, _, _ = _fly(0.025, (300, 312), jump=0.0)
    assert short.coasted > 0 and short.resynced == 0


def test_resync_puts_the_states_on_the_sample_and_skips_one_update():
    art = Artefact(mode="adj_fixed", vehicle=SIH_QUADX, dt=DT, gains=torch.tensor(DEFAULT_GAINS))
    tasks = make_tasks(["circle_2d"], [3.0], [WindProfile()], 10, dt=DT)
    r, f = tasks.ref[:, 0], tasks.task_features[:, 0]
    x = tasks.x0[:, :L.X_BODY_DIM]
    y = torch.cat((x[:, 0:3], x[:, 6:15], x[:, 15:18]), -1)
    for engine in ("torch", "cpp"):
        ctl = OnlineController(art, 1, engine=engine)
        with pytest.raises(ValueError, match="running observer"):
            ctl.resync(y, x[:, 3:6])
        ctl.step(y, r, f)
        ctl.step(y, r, f)
        xh0 = ctl.xh.clone()
        y2 = y.clone()
        y2[:, L.Y_P] += torch.tensor([0.1, -0.2, 0.05], dtype=y.dtype)
        v2 = x[:, 3:6] + 0.5
        ctl.resync(y2, v2)
        u = ctl.step(y2, r, f)
        xh = ctl.xh
        torch.testing.assert_close(xh[:, L.XH_P], y2[:, L.Y_P], rtol=0, atol=0)
        torch.testing.assert_close(xh[:, L.XH_V], v2, rtol=0, atol=0)
        torch.testing.assert_close(xh[:, L.XH_R], y2[:, L.Y_R], rtol=0, atol=0)
        for part in (L.XH_DF, L.XH_DT, L.XH_U):   # estimates of the disturbance and wrench kept
            torch.testing.assert_close(xh[:, part], xh0[:, part], rtol=0, atol=0)
        torch.testing.assert_close(u, ctl.controller.step(xh, r, ctl.gains[:, L.G_THETA]), rtol=1e-12, atol=1e-12)
        ctl.step(y2, r, f)                       # and the update is back on the tick after
        assert not torch.equal(ctl.xh[:, L.XH_DF], xh0[:, L.XH_DF]), engine

