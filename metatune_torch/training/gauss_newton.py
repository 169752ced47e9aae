"""Gauss–Newton attenuation of the gain gradient (paper §III-A).

``H_Θ ≈ Σ_k S_kᵀ W_k S_k`` per task comes from forward sensitivities of the same rollout
(``sensitivity.forward_sensitivity``): the fixed-gain variant for one gain vector, and
the per-interval diagonal blocks of the history variant for a schedule or the policy's
per-interval gains (a single forward pass; the blocks miss the coupling between
intervals, which is what keeps the pass linear in the horizon). The filter is applied
in the coordinates the optimizer moves — the logit ``z`` of ``Θ = lo + (hi − lo) σ(z)``,
for the direct modes and for the policy's outputs alike — where
``∂Θ/∂z = D = (Θ − lo)(hi − Θ)/(hi − lo)``: ``g_z = D g_Θ``, ``H_z = D H D``,
``g_z ← attenuate(g_z, H_z)``, and the attenuated ``g_Θ = g_z / D`` flows on.
"""
from __future__ import annotations

import torch

from ..sensitivity import attenuate, forward_sensitivity


def gauss_newton_matrix(loop, gains: torch.Tensor, tasks) -> torch.Tensor:
    """``H`` (B, J, 18, 18) for the schedule ``gains`` (B, J, 18) on ``tasks``."""
    variant = "dt_fixed" if gains.shape[1] == 1 else "dt_adaptive_history"
    res = forward_sensitivity(loop, gains.detach(), *tasks.inputs(), variant=variant, gauss_newton=True)
    return res.gauss_newton


def attenuation_hook(gains: torch.Tensor, H: torch.Tensor, bounds, rel_eps: float):
    """``g_Θ -> attenuated g_Θ`` for gains ``(B, J, 18)`` inside ``bounds`` (module docstring)."""
    lo, hi = bounds.tensors(gains)
    D = ((gains - lo) * (hi - gains) / (hi - lo)).detach().clamp_min(torch.finfo(gains.dtype).tiny)
    Hz = D.unsqueeze(-1) * H.to(gains.dtype) * D.unsqueeze(-2)

    def hook(g: torch.Tensor) -> torch.Tensor:
        return attenuate(D * g, Hz, rel_eps) / D

    return hook
