"""The closed loop over N steps, its per-task loss and the gradient w.r.t. the gain
schedule (mirrors ``closed_loop.closed_loop_step``, ``rollout.simulate`` and
``adjoint.adjoint_loss`` of ``metatune_torch``).

One step ``k`` (period dt), the torch package's order::

    u_k = h(x̂_k, r_k; θ_j),  ℓ_k = ℓ(x_k, x̂_k, u_k, r_k, d_k),  x_{k+1} = f(x_k, u_k, d_k),
    y_{k+1} = g(x_{k+1}, n_{k+1}),  x̂_{k+1} = o(x̂_k, u_k, y_{k+1}; ψ_j),   j = ⌊k J / N⌋

``L_b = (1/N) Σ_k ℓ_k``. The steps run in one ``lax.scan`` (time-major) whose body is the
per-task step ``vmap``-ed over the B tasks and wrapped in ``jax.checkpoint`` (the backward
pass stores the carried (x, x̂) per step and recomputes the rest, like the torch adjoint,
which stores the trajectory). Crashes: a task is crashed when any of x_0..x_N trips
``CrashCriteria`` (x_N against the last reference sample); as in ``adjoint_loss``, a crashed
task's gradient is zero (its loss is still reported), so it never poisons the others.
"""
from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from metatune_torch import layout as L

from .constants import LoopConstants
from .controller import control
from .loss import crash_flag, step_loss
from .measurement import measure
from .observer import observer_step
from .plant import plant_step


def schedule_index(n_steps: int, n_intervals: int) -> np.ndarray:
    """``j(k) = ⌊k J / N⌋`` for ``k = 0..N-1`` (zero-order hold of J gain intervals)."""
    return np.arange(n_steps) * n_intervals // n_steps


def task_step(c: LoopConstants, x, xh, r, d, n_next, gains):
    """One closed-loop step of one task: ``(x⁺, x̂⁺, ℓ, crashed(x))``."""
    u = control(c, xh, r, gains[L.G_THETA])
    ell = step_loss(c, x, xh, u, r, d)
    x_next = plant_step(c, x, u, d)
    y_next = measure(x_next, n_next)
    xh_next = observer_step(c, xh, u, y_next, gains[L.G_PSI])
    return x_next, xh_next, ell, crash_flag(c, x, r[L.R_P])


class JaxLoop:
    """The default loop in JAX for B tasks: jitted ``losses`` (forward) and
    ``loss_and_grad`` (reverse mode), both on batch-first inputs shaped like the torch
    rollout's: ``gains (B,J,18), x0 (B,95), xh0 (B,28), ref (B,N,25), dist (B,N,6),
    noise (B,N+1,9)`` (``noise[:, 0]`` measures x_0, which no loss term reads)."""

    def __init__(self, constants: LoopConstants):
        self.c = constants
        step = jax.vmap(partial(task_step, constants))

        @jax.checkpoint
        def body(carry, xs):
            x, xh = carry
            x, xh, ell, bad = step(x, xh, *xs)
            return (x, xh), (ell, bad)

        self._body = body
        self.losses = jax.jit(self._losses)
        self.loss_and_grad = jax.jit(self._loss_and_grad)

    def _losses(self, gains, x0, xh0, ref, dist, noise):
        """``(L (B,), crashed (B,) bool)``."""
        N, J = ref.shape[1], gains.shape[1]
        tm = lambda t: jnp.swapaxes(t, 0, 1)  # noqa: E731
        G = gains[:, schedule_index(N, J)]
        (xN, _), (ell, bad) = jax.lax.scan(self._body, (x0, xh0),
                                           (tm(ref), tm(dist), tm(noise[:, 1:]), tm(G)))
        crashed = bad.any(0) | jax.vmap(partial(crash_flag, self.c))(xN, ref[:, -1, L.R_P])
        return ell.mean(0), crashed

    def _objective(self, gains, x0, xh0, ref, dist, noise, weights):
        loss, crashed = self._losses(gains, x0, xh0, ref, dist, noise)
        return (jnp.where(crashed, 0.0, loss) * weights).sum(), (loss, crashed)

    def _loss_and_grad(self, gains, x0, xh0, ref, dist, noise, weights=None):
        """``(L (B,), crashed (B,), dJ/dΘ (B,J,18))`` for ``J = Σ_b weights_b L_b`` over the
        healthy tasks (weights None: 1/B each, the mean)."""
        B = gains.shape[0]
        if weights is None:
            weights = jnp.full((B,), 1.0 / B, dtype=gains.dtype)
        (_, (loss, crashed)), g = jax.value_and_grad(self._objective, has_aux=True)(
            gains, x0, xh0, ref, dist, noise, weights)
        return loss, crashed, jnp.where(crashed[:, None, None], 0.0, g)
