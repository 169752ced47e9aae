"""The JAX port of the default loop (``benchmarks/jax_loop``, used by ``benchmarks/vs_jax.py``)
gives ``adjoint_loss``'s per-task loss and gain gradient in float64.

Skipped without jax (CI does not install it; ``pip install -e ".[bench]"`` does). One tiny
batch: B = 4 randomised tasks of N = 50 steps, two of them started off the reference so
the controller's and the mixer's limits bind, random time-varying gains (J = 5).
"""
from __future__ import annotations

import os
import sys

import numpy as np
import pytest
import torch

jax = pytest.importorskip("jax")
jax.config.update("jax_enable_x64", True)

from conftest import ROOT  # noqa: E402
from metatune_torch import layout as L  # noqa: E402
from metatune_torch import so3 as torch_so3  # noqa: E402
from metatune_torch.adjoint import adjoint_loss  # noqa: E402
from metatune_torch.closed_loop import ClosedLoop  # noqa: E402
from metatune_torch.gain_sources import schedule_index as torch_schedule_index  # noqa: E402
from metatune_torch.gains import default_gains  # noqa: E402
from metatune_torch.tasks import TaskDistribution  # noqa: E402

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
from jax_loop import JaxLoop, LoopConstants, schedule_index  # noqa: E402
from jax_loop import so3 as jax_so3  # noqa: E402

B, N, J = 4, 50, 5
RTOL = 1e-10


def rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.abs(a - b).max() / np.abs(b).max())


def test_constants_match_torch():
    """The pieces the port re-derives: Taylor coefficients and the gain schedule index."""
    table = torch_so3._SERIES
    assert jax_so3.SERIES_A == tuple(row[0] for row in table)
    assert jax_so3.SERIES_B == tuple(row[1] for row in table)
    for n, j in ((50, 1), (50, 5), (37, 7)):
        assert (schedule_index(n, j) == torch_schedule_index(n, j).numpy()).all()


def test_port_matches_adjoint_float64():
    loop = ClosedLoop.default()
    tb = TaskDistribution(duration=N * 0.005).sample(B, seed=4, dtype=torch.float64)
    x0 = tb.x0.clone()
    x0[B // 2:, L.X_P] += torch.tensor((1.0, -1.0, 0.5), dtype=torch.float64)
    inputs = (x0, tb.xh0, tb.ref, tb.dist, tb.noise)
    g = torch.Generator().manual_seed(0)
    gains0 = default_gains(B, J) * (0.8 + 0.4 * torch.rand(B, J, L.GAIN_DIM, generator=g, dtype=torch.float64))

    gains = gains0.clone().requires_grad_()
    loss, ro = adjoint_loss(loop, gains, *inputs)
    assert not bool(ro.crashed.any())
    loss.mean().backward()

    jl = JaxLoop(LoopConstants.from_closed_loop(loop))
    args = tuple(t.detach().numpy() for t in (gains0, *inputs))
    # XLA's backend at optimisation level 0 compiles the gradient in about half the time
    # (the benchmark keeps the defaults); the float64 results agree either way
    fn = jl.loss_and_grad.lower(*args).compile(compiler_options={"xla_backend_optimization_level": 0})
    j_loss, j_crashed, j_grad = fn(*args)
    assert j_grad.dtype == np.float64 and j_grad.shape == (B, J, L.GAIN_DIM)
    assert not bool(np.asarray(j_crashed).any())
    assert rel(j_loss, loss.detach().numpy()) <= RTOL
    assert rel(j_grad, gains.grad.numpy()) <= RTOL
