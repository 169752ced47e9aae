"""Where the gains come from inside a rollout: a fixed schedule or a policy on live features.

* a tensor ``Θ`` of shape ``(B, J, 18)``: interval ``j(k) = ⌊k J / N⌋`` (J = 1: fixed gains);
* :class:`PolicyGains`: a module evaluated every ``period_steps`` control steps on
  features of the live closed loop (measurement, estimate, reference, task features,
  time). The features are *detached* (exogenous, as in the paper) so the gradient reaches
  the policy weights only through the gains it outputs, by the chain rule.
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

    def __post_init__(self):
        if int(self.period_steps) < 1:
            raise ValueError(f"policy.period_steps must be >= 1, got {self.period_steps}")

    def n_intervals(self, n_steps: int) -> int:
        return -(-n_steps // self.period_steps)

    def index(self, n_steps: int, device=None) -> torch.Tensor:
        return torch.arange(n_steps, device=device) // self.period_steps

    def params(self) -> tuple:
        return tuple(p for p in self.policy.parameters() if p.requires_grad)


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
