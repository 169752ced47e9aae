"""The adjoint Function against torch.autograd.gradcheck and against plain autograd
backprop through the same rollout (float64), for fixed and time-varying gains."""
from __future__ import annotations

import pytest
import torch

from conftest import make_inputs
from metatune_torch.adjoint import adjoint_loss
from metatune_torch.closed_loop import ClosedLoop
from metatune_torch.dynamics import QuadrotorDynamics
from metatune_torch.gains import default_gains
from metatune_torch.rollout import autograd_loss


def perturbed_gains(B, J, seed=1, dtype=torch.float64):
    g = torch.Generator().manual_seed(seed)
    return default_gains(B, J, dtype) * (1 + 0.2 * torch.rand(B, J, 18, generator=g, dtype=dtype))


def rel_err(a, b):
    return ((a - b).abs().max() / b.abs().max()).item()


@pytest.mark.parametrize("J", [1, 3])
def test_gradcheck_whole_function_gains(loop, J):
    x0, xh0, ref, dist, noise = make_inputs(B=2, N=9)
    gains = perturbed_gains(2, J).requires_grad_()
    fn = lambda th: adjoint_loss(loop, th, x0, xh0, ref, dist, noise)[0]  # noqa: E731
    assert torch.autograd.gradcheck(fn, (gains,), eps=1e-6, atol=1e-8, rtol=1e-6)


def test_gradcheck_whole_function_sysid_inputs(loop):
    """Gradients for the initial states, disturbance, reference and noise (system identification)."""
    x0, xh0, ref, dist, noise = make_inputs(B=1, N=4)
    gains = perturbed_gains(1, 2)
    leaves = [t.clone().requires_grad_() for t in (x0, xh0, ref, dist, noise)]
    fn = lambda *a: adjoint_loss(loop, gains, *a)[0]  # noqa: E731
    assert torch.autograd.gradcheck(fn, leaves, eps=1e-6, atol=1e-8, rtol=1e-6)


@pytest.mark.parametrize("J", [1, 10])
def test_equals_autograd_500_steps(loop, J):
    x0, xh0, ref, dist, noise = make_inputs(B=3, N=500, kind="figure8")
    leaves = [t.clone().requires_grad_() for t in (perturbed_gains(3, J), x0, xh0, dist)]
    w = torch.tensor([1.0, 0.5, 2.0], dtype=torch.float64)
    loss_a, ro = adjoint_loss(loop, leaves[0], leaves[1], leaves[2], ref, leaves[3], noise)
    assert not ro.crashed.any()
    ga = torch.autograd.grad((w * loss_a).sum(), leaves)
    loss_b = autograd_loss(loop, leaves[0], leaves[1], leaves[2], ref, leaves[3], noise)
    gb = torch.autograd.grad((w * loss_b).sum(), leaves)
    assert torch.allclose(loss_a, loss_b, rtol=1e-12, atol=0)
    for name, a, b in zip(("gains", "x0", "xh0", "dist"), ga, gb):
        assert rel_err(a, b) < 1e-9, f"{name}: relative error {rel_err(a, b):.2e}"


def test_only_requested_gradients_are_computed(loop):
    x0, xh0, ref, dist, noise = make_inputs(B=1, N=5)
    gains = perturbed_gains(1, 1).requires_grad_()
    x0 = x0.clone().requires_grad_()
    loss, _ = adjoint_loss(loop, gains, x0, xh0, ref, dist, noise)
    loss.sum().backward()
    assert gains.grad is not None and x0.grad is not None
    assert xh0.grad is None and ref.grad is None and dist.grad is None


class LinearDragDynamics:
    """A user plant without a hand-written vjp: the built-in plant plus linear drag
    ``−c v`` (N) in the velocity update, so the adjoint must fall back to torch.func.vjp."""

    def __init__(self, base: QuadrotorDynamics, drag: float):
        self.base, self.drag = base, drag

    def step(self, x, u, d):
        d = d.clone()
        d[:, :3] = d[:, :3] - self.drag * x[:, 3:6]
        return self.base.step(x, u, d)


def test_user_module_without_vjp_falls_back_to_torch_func(loop):
    assert not hasattr(LinearDragDynamics, "vjp")
    user = ClosedLoop(LinearDragDynamics(loop.dynamics, 0.5), loop.measurement, loop.observer,
                      loop.controller, loop.loss, loop.dt)
    x0, xh0, ref, dist, noise = make_inputs(B=2, N=60)
    gains = perturbed_gains(2, 4).requires_grad_()
    ga = torch.autograd.grad(adjoint_loss(user, gains, x0, xh0, ref, dist, noise)[0].sum(), gains)[0]
    gb = torch.autograd.grad(autograd_loss(user, gains, x0, xh0, ref, dist, noise).sum(), gains)[0]
    assert rel_err(ga, gb) < 1e-9
    # and the drag really changes the result, so the user module was used
    g0 = torch.autograd.grad(adjoint_loss(loop, gains, x0, xh0, ref, dist, noise)[0].sum(), gains)[0]
    assert rel_err(g0, gb) > 1e-3


def test_crashed_task_gets_zero_gradient_not_nan(loop):
    x0, xh0, ref, dist, noise = make_inputs(B=2, N=200)
    gains = perturbed_gains(2, 1)
    gains[1, 0, 15] = 1e4  # rotational ESO gain far past the discrete-time stability limit
    gains.requires_grad_()
    loss, ro = adjoint_loss(loop, gains, x0, xh0, ref, dist, noise)
    assert ro.crashed.tolist() == [False, True]
    g = torch.autograd.grad(loss.nan_to_num().sum(), gains)[0]
    assert torch.isfinite(g).all()
    assert (g[1] == 0).all() and (g[0] != 0).any()
    # the healthy task's gradient is the one it has when rolled out alone
    alone = gains[:1].detach().clone().requires_grad_()
    g_alone = torch.autograd.grad(adjoint_loss(loop, alone, x0[:1], xh0[:1], ref[:1], dist[:1], noise[:1])[0].sum(),
                                  alone)[0]
    assert torch.allclose(g[0], g_alone[0], rtol=1e-10, atol=0)


def test_float32_matches_float64(loop):
    x0, xh0, ref, dist, noise = make_inputs(B=2, N=300)
    g64 = perturbed_gains(2, 3).requires_grad_()
    l64, _ = adjoint_loss(loop, g64, x0, xh0, ref, dist, noise)
    d64 = torch.autograd.grad(l64.sum(), g64)[0]
    f = lambda t: t.float()  # noqa: E731
    g32 = g64.detach().float().requires_grad_()
    l32, _ = adjoint_loss(loop, g32, f(x0), f(xh0), f(ref), f(dist), f(noise))
    d32 = torch.autograd.grad(l32.sum(), g32)[0]
    assert l32.dtype == torch.float32 and d32.dtype == torch.float32
    assert rel_err(l32.double(), l64) < 1e-4
    assert rel_err(d32.double(), d64) < 1e-2


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu(loop):
    x0, xh0, ref, dist, noise = make_inputs(B=2, N=50)
    gains = perturbed_gains(2, 2).requires_grad_()
    d_cpu = torch.autograd.grad(adjoint_loss(loop, gains, x0, xh0, ref, dist, noise)[0].sum(), gains)[0]
    c = lambda t: t.cuda()  # noqa: E731
    gc = gains.detach().cuda().requires_grad_()
    d_gpu = torch.autograd.grad(adjoint_loss(loop, gc, c(x0), c(xh0), c(ref), c(dist), c(noise))[0].sum(), gc)[0]
    assert rel_err(d_gpu.cpu(), d_cpu) < 1e-9
