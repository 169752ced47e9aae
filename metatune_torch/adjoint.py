"""The discrete adjoint of the closed loop as a custom ``torch.autograd.Function``.

Public entry: :func:`adjoint_loss`. ``forward`` rolls the loop out without an autograd
graph and saves the trajectory (memory O(B·N·n)); ``backward`` runs the paper's
recursion (§III-B) from the terminal step (λ_N = 0) down to step 0::

    λ_u,k  = ∂ℓ_k/∂u_k + (∂f/∂u)ᵀ λ_x,k+1 + (∂o/∂u)ᵀ λ_x̂,k+1                  (λ_u)
    λ_x̂,k  = ∂ℓ_k/∂x̂_k + (∂o/∂x̂)ᵀ λ_x̂,k+1 + (∂h/∂x̂)ᵀ λ_u,k                 (λ_x̂)
    λ_x,k  = ∂ℓ_k/∂x_k + (∂f/∂x)ᵀ λ_x,k+1 + (∂g/∂x)ᵀ(∂o/∂y)ᵀ λ_x̂,k           (λ_x)
    ∇_θj  = Σ_{k∈j} (∂h/∂θ)ᵀ λ_u,k,     ∇_ψj = Σ_{k∈j} (∂o/∂ψ)ᵀ λ_x̂,k+1

(the measurement is explicit here, ``y_{k+1} = g(x_{k+1}, n_{k+1})``; the paper folds it
into ``o``). Every product is a module's hand-written ``vjp`` or, for a user module
without one, ``torch.func.vjp`` of its ``step``. Gains are accumulated per step and
summed per zero-order-hold interval once at the end, so time-varying gains cost the
same sweep as fixed ones. With a :class:`~metatune_torch.gain_sources.PolicyGains`
source, ``∂L/∂Θ_j`` is pulled back through the policy on the stored (detached) features
in one batched call (and the rate limiter's short recursion over the J updates):
``∇_ξ = Σ_j (∂Θ_j/∂ξ)ᵀ ∂L/∂Θ_j`` — one rollout per training step.

Crashed tasks (see ``CrashCriteria``) get zero gradient rather than NaN, so one diverged
task never poisons an optimizer step; the caller sees them in ``Rollout.crashed``.
"""
from __future__ import annotations

from typing import Optional, Union

import torch
from torch.autograd.function import once_differentiable

from . import layout as L
from .closed_loop import ClosedLoop, CrashCriteria, Rollout
from .engines import make_engine
from .gain_sources import PolicyGains, schedule_index
from .rollout import simulate, time_major_take


class _AdjointRollout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, loop, source, crash, path, x0, xh0, ref, dist, noise, task_features, gains, *params):
        ro = simulate(loop, source if gains is None else gains, x0, xh0, ref, dist, noise, task_features, crash, path)
        feats = ro.features if ro.features is not None else ro.x.new_zeros(0)
        ctx.loop, ctx.source, ctx.path = loop, source, path
        ctx.n_params = len(params)
        ctx.save_for_backward(ro.x, ro.xh, ro.u, ro.y, ro.gains, ref, dist, noise, feats, ro.crashed)
        outs = (ro.loss, ro.x, ro.xh, ro.u, ro.y, ro.ell, ro.gains, feats, ro.crashed, ro.crash_step)
        ctx.mark_non_differentiable(*outs[1:])
        return outs

    @staticmethod
    @once_differentiable
    def backward(ctx, g_loss, *_unused):
        x, xh, u, y, gains, ref, dist, noise, feats, crashed = ctx.saved_tensors
        loop, source = ctx.loop, ctx.source
        # (loop, source, crash, path, x0, xh0, ref, dist, noise, task_features, gains, *params), minus the path
        need = ctx.needs_input_grad[:3] + ctx.needs_input_grad[4:]
        B, N = u.shape[:2]
        J = gains.shape[1]
        jidx = source.index(N, u.device) if source is not None else schedule_index(N, J, u.device)

        # diverged tasks: zero weight, and finite stand-in trajectories so no NaN/inf enters
        w = torch.where(crashed, torch.zeros_like(g_loss), g_loss) / N
        if bool(crashed.any()):
            keep = lambda t: torch.where(crashed.view(B, *[1] * (t.dim() - 1)), t[:, :1].expand_as(t), t)  # noqa: E731
            x, xh, u, y = keep(x), keep(xh), keep(u), keep(y)
            gains = torch.where(crashed[:, None, None], gains[:, :1].expand_as(gains), gains)

        # the whole backward recursion, λ_N = 0 down to step 0, in one sweep of the engine
        lam_x, lam_xh, g_theta, g_ref, g_dist, g_noise_next = make_engine(loop, ctx.path).steps_vjp(
            x[:, :N], xh[:, :N], u, y[:, 1:], x[:, 1:], ref, dist, noise[:, 1:], time_major_take(gains, jidx), w,
            x.new_zeros(B, L.X_DIM), x.new_zeros(B, L.XH_DIM))
        g_noise = torch.cat((torch.zeros_like(noise[:, :1]), g_noise_next), 1) if need[7] else None
        want_gains = need[9] or any(need[10:])

        g_gains = None
        if want_gains:
            g_gains = x.new_zeros(B, J, L.GAIN_DIM).index_add_(1, jidx, g_theta)
        g_params = (None,) * ctx.n_params
        if source is not None and any(need[10:]):
            params = source.params()
            if source.grad_hook is not None:
                g_gains = source.grad_hook(g_gains)
            with torch.enable_grad():
                out = source.gains_from_features(feats)
                grads = torch.autograd.grad(out, params, g_gains, allow_unused=True)
            g_params = tuple(torch.zeros_like(p) if g is None else g for p, g in zip(params, grads))
        g_x0 = lam_x if need[3] else None
        g_xh0 = lam_xh if need[4] else None
        return (None, None, None, None, g_x0, g_xh0, g_ref if need[5] else None, g_dist if need[6] else None,
                g_noise, None,
                g_gains if need[9] else None, *g_params)


def adjoint_loss(loop: ClosedLoop, gains: Union[torch.Tensor, PolicyGains], x0, xh0, ref, dist, noise,
                 task_features: Optional[torch.Tensor] = None, crash: CrashCriteria = CrashCriteria(),
                 path: str = "eager"):
    """Per-task loss ``L_b = (1/N) Σ_k ℓ_k`` (shape (B,)) with adjoint gradients.

    ``gains``: a schedule ``(B, J, 18)`` (J = 1 for fixed gains) or a ``PolicyGains``.
    Gradients flow to the schedule (or the policy's parameters) and, when they require
    grad, to ``x0 (B,18)``, ``xh0 (B,24)``, ``ref (B,N,25)``, ``dist (B,N,6)`` and
    ``noise (B,N+1,9)`` (system identification with the same sweep). ``task_features``
    (B,N,C) only feeds the policy and is not differentiated.

    ``path`` picks how the steps run (``engines.PATHS``: ``eager`` is the reference,
    ``compiled`` fuses the same step functions with torch.compile).

    Returns ``(loss, rollout)``; the rollout's tensors carry no gradient.
    """
    if isinstance(gains, PolicyGains):
        source, schedule, params = gains, None, gains.params()
    else:
        source, schedule, params = None, gains, ()
    loss, X, XH, U, Y, ell, G, feats, crashed, first = _AdjointRollout.apply(
        loop, source, crash, path, x0, xh0, ref, dist, noise, task_features, schedule, *params)
    ro = Rollout(x=X, xh=XH, u=U, y=Y, ell=ell, loss=loss.detach(), gains=G,
                 features=feats if source is not None else None, crashed=crashed, crash_step=first)
    return loss, ro
