"""The MetaTune policy path: one rollout, gradient to the policy weights by the chain rule,
equal to autograd through an explicit policy-in-the-loop rollout with detached features."""
from __future__ import annotations

import torch

from conftest import make_inputs
from metatune_torch.adjoint import adjoint_loss
from metatune_torch.gain_sources import PolicyGains
from metatune_torch.policy import GainPolicy, metatune_features
from metatune_torch.rollout import autograd_loss


def make_policy(seed=0, rate_limit=2e-6):
    """A policy source with the rate limiter on (small enough to bind: the limiter is part of
    the map the gradient goes through)."""
    torch.manual_seed(seed)
    pol = GainPolicy(init_scale=0.05).double()
    return PolicyGains(pol, metatune_features, period_steps=10, max_step=rate_limit * pol.span.double())


def test_policy_gradient_equals_autograd_with_detached_features(loop):
    x0, xh0, ref, dist, noise = make_inputs(B=3, N=95, kind="double_eight", speed=2.0)
    src = make_policy()
    params = src.params()
    la, ro = adjoint_loss(loop, src, x0, xh0, ref, dist, noise)
    ga = torch.autograd.grad(la.sum(), params)
    lb = autograd_loss(loop, src, x0, xh0, ref, dist, noise)
    gb = torch.autograd.grad(lb.sum(), params)
    assert not ro.crashed.any()
    assert ro.gains.shape == (3, 10, 18)  # ceil(95 / 10) intervals
    assert ro.gains.std(1).max() > 0  # the policy really varies the gains over time
    step = (ro.gains[:, 1:] - ro.gains[:, :-1]).abs()
    assert (step <= src.max_step + 1e-12).all()  # the rate limit holds
    raw = src.policy(ro.features.reshape(-1, ro.features.shape[-1])).reshape(ro.gains.shape)
    assert (raw - ro.gains).abs().max() > 1e-3 * src.max_step.min()  # ... and it binds
    assert torch.allclose(la, lb, rtol=1e-12, atol=0)
    for a, b in zip(ga, gb):
        assert ((a - b).abs().max() / b.abs().max()) < 1e-9


def reference_only_features(t, y, xh, r, task_k):
    """Features that do not depend on the closed-loop state, so detaching them changes
    nothing and the detached gradient must equal finite differences of the whole loop."""
    return torch.cat((r[:, :10], torch.full_like(r[:, :1], t), r.new_zeros(r.shape[0], 51)), dim=-1)


def test_policy_gradient_matches_finite_differences_with_exogenous_features(loop):
    x0, xh0, ref, dist, noise = make_inputs(B=1, N=12)
    torch.manual_seed(1)
    src = PolicyGains(GainPolicy(init_scale=0.05).double(), reference_only_features, period_steps=4)
    bias = src.policy.net[2].bias
    loss, _ = adjoint_loss(loop, src, x0, xh0, ref, dist, noise)
    g = torch.autograd.grad(loss.sum(), bias)[0]
    b0, eps = bias.detach().clone(), 1e-6

    def loss_at(b):
        with torch.no_grad():
            bias.copy_(b)
            return adjoint_loss(loop, src, x0, xh0, ref, dist, noise)[0].sum().item()

    for i in (0, 6, 12, 17):
        e = torch.zeros_like(b0)
        e[i] = eps
        fd = (loss_at(b0 + e) - loss_at(b0 - e)) / (2 * eps)
        assert abs(fd - g[i].item()) <= 1e-9 + 1e-6 * abs(fd), (i, fd, g[i].item())


def test_policy_gains_stay_in_bounds(loop):
    x0, xh0, ref, dist, noise = make_inputs(B=2, N=40)
    src = make_policy()
    with torch.no_grad():
        src.policy.net[2].weight.mul_(1e3)  # drive the sigmoid to saturation
    _, ro = adjoint_loss(loop, src, x0, xh0, ref, dist, noise)
    lo, hi = src.policy.bounds.tensors(ro.gains)
    assert (ro.gains >= lo).all() and (ro.gains <= hi).all()


def test_rate_limiter_stays_between_previous_and_target():
    """Θ_j moves toward η_j by at most ρ and never past it, so bounded gains stay bounded."""
    from metatune_torch.gain_sources import rate_limited
    g = torch.Generator().manual_seed(0)
    prev, target = torch.rand(1000, 18, generator=g, dtype=torch.float64), 10 * torch.randn(1000, 18, generator=g, dtype=torch.float64)
    rho = 0.1 + torch.rand(18, generator=g, dtype=torch.float64)
    out = rate_limited(prev, target, rho)
    tol = 1e-12  # round-off of prev + ρ·tanh(·) where tanh has saturated to 1
    assert ((out - prev).abs() <= rho + tol).all()
    lo, hi = torch.minimum(prev, target), torch.maximum(prev, target)
    assert ((out >= lo - tol) & (out <= hi + tol)).all()
