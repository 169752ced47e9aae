"""The policy's input has nothing that grows with flight time: its gains on a flight depend
on where the flight sits in time only through what the features say."""
from __future__ import annotations

import torch

from conftest import make_inputs
from metatune_torch.closed_loop import ClosedLoop
from metatune_torch.policy import N_FEATURES, metatune_features
from metatune_torch.rollout import rollout
from metatune_torch.disturbances import WindProfile
from metatune_torch.gains import GainBounds
from metatune_torch.tasks import SensorNoise, make_tasks
from metatune_torch.training.tunables import PolicyTunable


def test_features_ignore_the_clock():
    x0, xh0, ref, dist, noise = make_inputs(B=3, N=5)
    y = ClosedLoop.default().measurement.step(x0, noise[:, 0])
    tk = torch.randn(3, 15, dtype=torch.float64)
    f0 = metatune_features(0.0, y, xh0, ref[:, 0], tk)
    assert f0.shape == (3, N_FEATURES)
    for t in (2.0, 9.5, 3600.0):
        assert torch.equal(metatune_features(t, y, xh0, ref[:, 0], tk), f0)


def test_yaw_enters_bounded():
    """Yaw through (sin, cos): a reference that has turned 100 times reads as one that has not."""
    x0, xh0, ref, dist, noise = make_inputs(B=2, N=5)
    y = ClosedLoop.default().measurement.step(x0, noise[:, 0])
    r1, r2 = ref[:, 0].clone(), ref[:, 0].clone()
    r2[:, 9] += 200 * torch.pi
    torch.testing.assert_close(metatune_features(0.0, y, xh0, r1, None), metatune_features(0.0, y, xh0, r2, None),
                               rtol=0, atol=1e-12)


def test_ten_second_flight_has_bounded_periodic_features_and_gains():
    """On a 10 s circle (period 2π r / v ≈ 4.19 s at 3 m/s) the features and the policy's gains
    one period apart agree closely at 4 s and at 8.4 s, and no feature exceeds O(1) scale."""
    speed, radius = 3.0, 2.0
    period = 2 * torch.pi * radius / speed
    tasks = make_tasks(["circle_2d"], [speed], [WindProfile()], 2000, noise=SensorNoise(0, 0, 0))
    torch.manual_seed(0)
    tun = PolicyTunable(GainBounds.default(), init_scale=0.5, rate_limit=0.0).double()
    loop = ClosedLoop.default()
    ro = rollout(loop, tun.source(1, 2000), *tasks.inputs(), task_features=tasks.task_features)
    assert not ro.crashed.any()
    F = ro.features[0]                       # (J, F), one row per 50 ms update
    assert F.abs().max() < 10.0
    j1 = 80                                  # 4 s, after the start transient
    j2 = j1 + int(round(period / 0.05))      # one period later
    torch.testing.assert_close(F[j2], F[j1], rtol=0, atol=0.05)
    span = tun.policy.span.double()
    assert ((ro.gains[0, j2] - ro.gains[0, j1]).abs() / span).max() < 0.02
