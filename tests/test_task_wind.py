"""The task distribution's wind: turbulence, and one strength per task that scales every
magnitude together (``coupled_wind``), so that the PX4 presets' distribution (conf/task/px4.yaml)
spans the evaluation grid's wind levels and sizes its references as the grid does."""
from __future__ import annotations

import dataclasses
import os

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.utils import instantiate

from metatune_torch.evaluation.grid import GRID_REACH, WIND_LEVELS
from metatune_torch.tasks import TaskDistribution

CONF = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "conf")
MAGNITUDES = ("force", "torque", "gust_force", "gust_torque", "noise_force", "noise_torque")


def px4_tasks() -> TaskDistribution:
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(config_name="train", overrides=["experiment=px4"])
    return instantiate(cfg.task)


def test_px4_presets_wind_spans_the_grids_levels():
    dist = px4_tasks()
    assert dist.coupled_wind
    for a, level in ((0.0, 0), (0.5, 1), (1.0, 2)):
        got, want = dist.wind(a, 0.9), WIND_LEVELS[level]
        for name in MAGNITUDES:
            assert getattr(got, name) == pytest.approx(getattr(want, name)), (level, name)
        if level:
            assert (got.gust_count, got.gust_duration, got.noise_tau) == \
                (want.gust_count, want.gust_duration, want.noise_tau)


def test_px4_presets_references_are_sized_as_the_grids():
    assert px4_tasks().flyable == GRID_REACH


def test_uncoupled_wind_keeps_gusts_and_turbulence_fixed_and_draws_force_and_torque_apart():
    d = TaskDistribution(force=2.0, torque=0.04, gust_force=1.5, noise_force=0.3, noise_torque=0.01)
    w = d.wind(0.25, 0.5)
    assert (w.force, w.torque) == pytest.approx((0.5, 0.02))
    assert (w.gust_force, w.gust_torque, w.noise_force, w.noise_torque) == pytest.approx((1.5, 0.02, 0.3, 0.01))
    c = dataclasses.replace(d, coupled_wind=True).wind(0.25, 0.5)
    assert (c.torque, c.gust_force, c.noise_force) == pytest.approx((0.01, 0.375, 0.075))


def test_turbulence_reaches_the_sampled_tasks():
    calm = dict(force=0.0, torque=0.0, gusts=0, duration=2.0, kinds=("circle_2d",), randomise=None)
    still = TaskDistribution(**calm).sample(3, seed=0).dist
    rough = TaskDistribution(**calm, noise_force=0.4, noise_torque=0.008).sample(3, seed=0).dist
    assert torch.count_nonzero(still) == 0
    std = rough[..., :3].std(dim=1)                       # (B, 3) N, per task and axis
    assert bool((std > 0.1).all() and (std < 1.0).all()), std
    assert bool((rough[..., 3:].abs().amax(dim=1) > 0).all())


def test_defaults_draw_the_same_tasks_as_before_turbulence_existed():
    # no turbulence and independent draws by default: the seeds of earlier runs give their tasks
    a = TaskDistribution(duration=0.5).sample(4, seed=11)
    b = TaskDistribution(duration=0.5, noise_force=0.0, coupled_wind=False).sample(4, seed=11)
    assert torch.equal(a.dist, b.dist) and torch.equal(a.ref, b.ref)


@pytest.mark.parametrize("kw,match", [
    (dict(noise_force=-0.1), "task.noise_force"),
    (dict(noise_torque=float("nan")), "task.noise_torque"),
    (dict(noise_force=True), "task.noise_force"),
    (dict(coupled_wind="yes"), "task.coupled_wind"),
])
def test_bad_wind_settings_name_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        TaskDistribution(**kw)
