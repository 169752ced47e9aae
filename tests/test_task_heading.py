"""``task.heading_deg``: the same tasks seen from another heading (issue 26, item 4: does the x/y
asymmetry of the tuned gains follow the tasks' geometry?)."""
from __future__ import annotations

import math

import pytest
import torch

from metatune_torch import layout as L
from metatune_torch.tasks import TaskDistribution


def test_a_heading_turns_path_and_yaw_and_nothing_else():
    base = TaskDistribution(kinds=("circle_2d", "figure8", "min_snap"), duration=0.5)
    a = base.sample(6, seed=3)
    b = TaskDistribution(kinds=base.kinds, duration=0.5, heading_deg=90.0).sample(6, seed=3)
    pa, pb = a.ref[..., L.R_P], b.ref[..., L.R_P]
    # NED, +90 deg: north goes east, east goes south
    torch.testing.assert_close(pb[..., 0], -pa[..., 1], rtol=0, atol=1e-12)
    torch.testing.assert_close(pb[..., 1], pa[..., 0], rtol=0, atol=1e-12)
    torch.testing.assert_close(pb[..., 2], pa[..., 2], rtol=0, atol=1e-12)
    assert not torch.allclose(pa, pb)
    # same winds, noise and plants; the start state turned with the reference
    torch.testing.assert_close(a.dist, b.dist, rtol=0, atol=0)
    torch.testing.assert_close(a.noise, b.noise, rtol=0, atol=0)
    torch.testing.assert_close(a.x0[:, L.X_PAR], b.x0[:, L.X_PAR], rtol=0, atol=1e-12)
    torch.testing.assert_close(b.x0[:, 0], -a.x0[:, 1], rtol=0, atol=1e-12)


def test_a_full_turn_is_the_identity():
    base = TaskDistribution(kinds=("circle_3d",), duration=0.3)
    a, b = base.sample(2, seed=1), TaskDistribution(kinds=base.kinds, duration=0.3, heading_deg=360.0).sample(2, seed=1)
    torch.testing.assert_close(a.ref[..., L.R_P], b.ref[..., L.R_P], rtol=0, atol=1e-12)


@pytest.mark.parametrize("bad", [400.0, float("nan"), "east"])
def test_a_bad_heading_names_the_field(bad):
    with pytest.raises(ValueError, match=r"task.heading_deg must be a number of degrees in \[-360, 360\]"):
        TaskDistribution(heading_deg=bad)
