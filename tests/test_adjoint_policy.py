"""The MetaTune policy path: one rollout, gradient to the policy weights by the chain rule,
equal to autograd through an explicit policy-in-the-loop rollout with detached features."""
from __future__ import annotations

import torch

from conftest import make_inputs
from metatune_torch.adjoint import adjoint_loss
from metatune_torch.gain_sources import PolicyGains
from metatune_torch.policy import GainPolicy, metatune_features
from metatune_torch.rollout import autograd_loss


def make_policy(seed=0):
    torch.manual_seed(seed)
    pol = GainPolicy(init_scale=0.05).double()
    return PolicyGains(pol, metatune_features, period_steps=10)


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
