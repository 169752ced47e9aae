"""Where the gains come from inside a rollout: a fixed schedule or a policy on live features.

* a tensor ``Θ`` of shape ``(B, J, 18)``: interval ``j(k) = ⌊k J / N⌋`` (J = 1: fixed gains);
* :class:`PolicyGains`: a module evaluated every ``period_steps`` control steps on
  features of the live closed loop (measurement, estimate, reference, task features).
  The features are *detached* (exogenous, as in the paper) so the gradient reaches
  the policy weights only through the gains it outputs, by the chain rule. Its outputs
  ``η_j`` pass a smooth rate limiter (:func:`rate_limited`) so that the applied gains
  ``Θ_j`` cannot chatter; the limiter is part of the differentiated map.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch

from . import layout as L


@dataclass
class PolicyGains:
    """A gain source that calls ``policy(features) -> (B, 18)`` every ``period_steps``.

    ``features(t, y, xh, r, task_k) -> (B, F)``: ``t`` time (s), ``y`` (B,15) the latest
    measurement, ``xh`` (B,24) the estimate, ``r`` (B,25) the reference sample, ``task_k``
    (B,C) the task's own features at step k (or None). ``policy`` must treat rows
    independently (no batch statistics): the backward pass re-evaluates it on all stored
    features at once.
    """

    policy: torch.nn.Module
    features: Callable
    period_steps: int
    grad_hook: Optional[Callable] = None  # applied to ∂L/∂Θ (B,J,18) before the policy's chain rule
    max_step: Optional[torch.Tensor] = None  # (18,) largest change of each gain per update (None: no limit)

    def __post_init__(self):
        if int(self.period_steps) < 1:
            raise ValueError(f"policy.period_steps must be >= 1, got {self.period_steps}")
        if self.max_step is not None and not bool((torch.as_tensor(self.max_step) > 0).all()):
            raise ValueError("policy rate limit: max_step must be > 0 for every gain")

    def next_gains(self, prev: Optional[torch.Tensor], feats: torch.Tensor) -> torch.Tensor:
        """Θ_j (B,18) from the features ``feats`` (B,F) and the previous gains ``prev`` (None
        at the first update, where Θ_0 = η_0)."""
        eta = self.policy(feats)
        if prev is None or self.max_step is None:
            return eta
        return rate_limited(prev, eta, self.max_step.to(eta))

    def gains_from_features(self, feats: torch.Tensor) -> torch.Tensor:
        """The whole schedule Θ (B,J,18) from stored features (B,J,F), differentiably in the
        policy's parameters: one batched policy call, then the limiter's short recursion."""
        B, J = feats.shape[:2]
        eta = self.policy(feats.reshape(B * J, -1)).reshape(B, J, -1)
        if self.max_step is None:
            return eta
        rho = self.max_step.to(eta)
        out = [eta[:, 0]]
        for j in range(1, J):
            out.append(rate_limited(out[-1], eta[:, j], rho))
        return torch.stack(out, 1)

    def n_intervals(self, n_steps: int) -> int:
        return -(-n_steps // self.period_steps)

    def index(self, n_steps: int, device=None) -> torch.Tensor:
        return torch.arange(n_steps, device=device) // self.period_steps

    def params(self) -> tuple:
        return tuple(p for p in self.policy.parameters() if p.requires_grad)


def rate_limit_steps(span: torch.Tensor, rate_limit: float) -> Optional[torch.Tensor]:
    """Per-gain rate limit (18,) in gain units per update from ``rate_limit``, a fraction of
    each gain's bound span ``span`` (18,); None for ``rate_limit == 0`` (no limit)."""
    return None if not rate_limit else float(rate_limit) * span


def rate_limited(prev: torch.Tensor, target: torch.Tensor, max_step: torch.Tensor) -> torch.Tensor:
    """``prev + ρ tanh((target − prev) / ρ)``: moves toward ``target`` by at most ``ρ`` per
    call, never past it (so gains inside their bounds stay inside), smoothly (its
    derivative is continuous, so the gradient through a policy is well defined)."""
    return prev + max_step * torch.tanh((target - prev) / max_step)


def schedule_index(n_steps: int, n_intervals: int, device=None) -> torch.Tensor:
    """``j(k) = ⌊k J / N⌋`` for ``k = 0..N-1`` (long, shape (N,))."""
    return torch.arange(n_steps, device=device) * n_intervals // n_steps


def validate_schedule(gains: torch.Tensor, batch: int, n_steps: int, field: str = "gains"):
    if gains.dim() != 3 or gains.shape[0] != batch or gains.shape[2] != L.GAIN_DIM:
        raise ValueError(f"{field} must have shape (B, J, {L.GAIN_DIM}) with B = {batch}, got {tuple(gains.shape)}")
    if not 1 <= gains.shape[1] <= n_steps:
        raise ValueError(f"{field}: the number of gain intervals J must lie in [1, N = {n_steps}], got {gains.shape[1]}")
    if not bool(torch.isfinite(gains).all()):
        raise ValueError(f"{field} contains NaN or inf")


def default_features(t: float, y, xh, r, task_k: Optional[torch.Tensor]) -> torch.Tensor:
    """A plain feature vector: measurement, estimate, reference, task features and time."""
    parts = [y, xh, r]
    if task_k is not None:
        parts.append(task_k)
    parts.append(torch.full_like(y[:, :1], t))
    return torch.cat(parts, dim=-1)
