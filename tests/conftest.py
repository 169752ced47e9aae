"""Shared fixtures: small batches of closed-loop inputs built from the real modules."""
from __future__ import annotations

import pytest
import torch

from metatune_torch.closed_loop import ClosedLoop
from metatune_torch.reference import flat_reference, initial_states
from metatune_torch.trajectories import sample_trajectory


def make_inputs(B=2, N=20, kind="circle_3d", speed=3.0, dist_scale=0.5, noise_scale=0.01, seed=0,
                dtype=torch.float64, perturb_start=True):
    """(x0, xh0, ref, dist, noise) for B tasks; disturbance and sensor noise on, start perturbed
    off the reference so that every gain is excited from step 0."""
    g = torch.Generator().manual_seed(seed)
    speeds = torch.linspace(speed, speed + 1.0, B, dtype=torch.float64)
    ref = flat_reference(sample_trajectory(kind, speeds, 0.005, N)).to(dtype)
    x0, xh0 = initial_states(ref)
    if perturb_start:
        x0 = x0.clone()
        x0[:, :3] += 0.1 * torch.randn(B, 3, generator=g, dtype=torch.float64).to(dtype)
    dist = (dist_scale * torch.randn(B, N, 6, generator=g, dtype=torch.float64)).to(dtype)
    dist[..., 3:] *= 0.05
    noise = (noise_scale * torch.randn(B, N + 1, 9, generator=g, dtype=torch.float64)).to(dtype)
    return x0, xh0, ref, dist, noise


@pytest.fixture
def loop():
    return ClosedLoop.default()
