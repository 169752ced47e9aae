"""Shared fixtures: small batches of closed-loop inputs built from the real modules."""
from __future__ import annotations

import importlib.util
import os

import pytest
import torch

from metatune_torch.closed_loop import ClosedLoop
from metatune_torch.reference import flat_reference, initial_states
from metatune_torch.tasks import DomainRandomisation
from metatune_torch.trajectories import sample_trajectory
from metatune_torch.vehicles import SIH_QUADX


def make_inputs(B=2, N=20, kind="circle_3d", speed=3.0, dist_scale=0.5, noise_scale=0.01, seed=0,
                dtype=torch.float64, perturb_start=True, randomise=True):
    """(x0, xh0, ref, dist, noise) for B tasks; disturbance and sensor noise on, start perturbed
    off the reference so that every gain is excited from step 0. ``randomise``: each task's
    plant drawn by the default ``DomainRandomisation`` (its own mass, inertia, drag, lag,
    rotor limit and a latency of 0–2 steps), so every piece of the plant model is exercised."""
    g = torch.Generator().manual_seed(seed)
    speeds = torch.linspace(speed, speed + 1.0, B, dtype=torch.float64)
    ref = flat_reference(sample_trajectory(kind, speeds, 0.005, N))
    par = DomainRandomisation().sample(B, SIH_QUADX, 0.005, g)[0] if randomise else None
    x0, xh0 = initial_states(ref, SIH_QUADX, 0.005, par)
    ref, x0, xh0 = ref.to(dtype), x0.to(dtype), xh0.to(dtype)
    if perturb_start:
        x0 = x0.clone()
        x0[:, :3] += 0.1 * torch.randn(B, 3, generator=g, dtype=torch.float64).to(dtype)
    dist = (dist_scale * torch.randn(B, N, 6, generator=g, dtype=torch.float64)).to(dtype)
    dist[..., 3:] *= 0.05
    noise = (noise_scale * torch.randn(B, N + 1, 9, generator=g, dtype=torch.float64)).to(dtype)
    return x0, xh0, ref, dist, noise


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_script(name: str):
    """The repo's top-level entry script ``name`` (``train.py``, ``evaluate.py``) as a module,
    so tests can call its functions without the Hydra app wrapper."""
    spec = importlib.util.spec_from_file_location(f"{name[:-3]}_script", os.path.join(ROOT, name))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture
def loop():
    return ClosedLoop.default()
