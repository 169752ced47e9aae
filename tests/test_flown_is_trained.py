"""The loop that flies is the loop that was trained: an exported policy artefact, run by the
companion-side ``OnlineController`` (what ``evaluate.py`` and the PX4 bridge fly) on the
training model's own plant, reproduces the training rollout — the same gains at every
policy update (rate limiter, controller limits, drag feed-forward, observer lag model all
rebuilt from the artefact's ``loop`` settings) and the same trajectory."""
from __future__ import annotations

import torch

from metatune_torch.artefact import Artefact, load_artefact
from metatune_torch.closed_loop import ClosedLoop, loop_settings
from metatune_torch.controller import ControllerLimits
from metatune_torch.disturbances import WindProfile
from metatune_torch.gains import GainBounds
from metatune_torch.online import OnlineController
from metatune_torch.rollout import rollout
from metatune_torch.tasks import DomainRandomisation, SensorNoise, make_tasks
from metatune_torch.training.tunables import PolicyTunable
from metatune_torch.vehicles import SIH_QUADX

F64 = torch.float64


def test_online_controller_flies_the_training_rollout(tmp_path):
    N, B = 240, 3
    # noise-free sensors: the flown controller builds x̂_0 from y_0, the rollout takes the
    # task's x̂_0, and the two agree exactly when y_0 is the (on-reference) start state
    tasks = make_tasks(["circle_2d", "figure8", "circle_3d"], [2.0, 3.5, 4.0],
                       [WindProfile(force=1.0, force_dir=(1.0, 0.0, 0.0), gust_count=1, gust_force=0.5)] * B,
                       N, noise=SensorNoise(0, 0, 0), seed=3, randomise=DomainRandomisation())
    # non-default limits, so that a flown controller with the defaults would differ
    loop = ClosedLoop.default(limits=ControllerLimits(tilt_max_deg=40.0, yaw_torque_max=0.05))
    torch.manual_seed(0)
    tun = PolicyTunable(GainBounds.default(), init_scale=0.3, rate_limit=1e-3).double()
    ro = rollout(loop, tun.source(B, N), *tasks.inputs(), task_features=tasks.task_features)
    assert not ro.crashed.any()
    steps = (ro.gains[:, 1:] - ro.gains[:, :-1]).abs().amax((0, 1))
    assert (steps > 0.5 * 1e-3 * tun.policy.span.double()).any()  # the limiter binds somewhere

    art = Artefact(mode="metatune", vehicle=SIH_QUADX, dt=loop.dt, eso=loop.observer.shape, policy=tun.policy,
                   period_steps=tun.period_steps, feature_scales=tun.scales, loop=loop_settings(loop, tun))
    art.save(str(tmp_path / "artefact.pt"))
    art = load_artefact(str(tmp_path / "artefact.pt"))   # through the file, as evaluate.py does
    ctrl = OnlineController(art, B, N)
    x, xs, gains = tasks.x0, [tasks.x0], []
    y = loop.measurement.step(x, tasks.noise[:, 0])
    for k in range(N):
        u = ctrl.step(y, tasks.ref[:, k], tasks.task_features[:, k])
        if k % tun.period_steps == 0:
            gains.append(ctrl.gains)
        x = loop.dynamics.step(x, u, tasks.dist[:, k])   # the training model's plant, task by task
        y = loop.measurement.step(x, tasks.noise[:, k + 1])
        xs.append(x)
    flown_gains = torch.stack(gains, 1)
    torch.testing.assert_close(flown_gains, ro.gains.to(F64), rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(torch.stack(xs, 1), ro.x, rtol=1e-9, atol=1e-9)
