"""Measurement ``g``: position, attitude and body rate with additive sensor noise.

``y = [p + n_p,  R exp(n_R^),  Ω + n_Ω]`` (layout in ``layout.py``). The noise sequence
is part of the task (fixed per seed), so ``g`` is deterministic given ``(x, n)``.
"""
from __future__ import annotations

import torch

from . import layout as L
from .so3 import exp_so3, exp_so3_and_vjp


class NoisyMeasurement:
    """Measurement role: ``step(x, n) -> y``, ``(B,22), (B,9) -> (B,15)``."""

    def step(self, x: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        R_m = L.mat(x[:, L.X_R]) @ exp_so3(n[:, L.N_R])
        return torch.cat((x[:, L.X_P] + n[:, L.N_P], R_m.reshape(-1, 9), x[:, L.X_W] + n[:, L.N_W]), dim=-1)

    def vjp(self, x: torch.Tensor, n: torch.Tensor, g_out: torch.Tensor):
        """Transposed Jacobian of :meth:`step`: ``(gx, gn)`` given ``g_out = dL/dy``.

        Shapes ``(B,22), (B,9), (B,15) -> (B,22), (B,9)``, in the layouts of ``x`` and ``n``
        (``layout.py``); ``dL/dR`` is w.r.t. the 9 raw matrix entries, ``dL/dn_R`` w.r.t. the
        rotation vector (rad). The velocity is not measured, so its gradient is zero.
        """
        R, n_R = L.mat(x[:, L.X_R]), n[:, L.N_R]
        gp, gRm, gW = g_out[:, L.Y_P], L.mat(g_out[:, L.Y_R]), g_out[:, L.Y_W]
        # R_m = R E with E = exp(n_R^): dL/dR = G Eᵀ, dL/dE = Rᵀ G
        E, gnR = exp_so3_and_vjp(n_R, R.transpose(-1, -2) @ gRm)
        gR = gRm @ E.transpose(-1, -2)
        # velocity and the actuated wrench are not measured
        gx = torch.cat((gp, torch.zeros_like(gp), gR.reshape(-1, 9), gW,
                        x.new_zeros(x.shape[0], x.shape[1] - L.X_BODY_DIM)), dim=-1)
        gn = torch.cat((gp, gnR, gW), dim=-1)
        return gx, gn
