"""Measurement ``g``: position, attitude and body rate with additive sensor noise.

``y = [p + n_p,  R exp(n_R^),  Ω + n_Ω]`` (layout in ``layout.py``). The noise sequence
is part of the task (fixed per seed), so ``g`` is deterministic given ``(x, n)``.
"""
from __future__ import annotations

import torch

from . import layout as L
from .so3 import exp_so3


class NoisyMeasurement:
    """Measurement role: ``step(x, n) -> y``, ``(B,18), (B,9) -> (B,15)``."""

    def step(self, x: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        R_m = L.mat(x[:, L.X_R]) @ exp_so3(n[:, L.N_R])
        return torch.cat((x[:, L.X_P] + n[:, L.N_P], R_m.reshape(-1, 9), x[:, L.X_W] + n[:, L.N_W]), dim=-1)
