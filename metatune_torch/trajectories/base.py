"""What every reference trajectory returns: sampled flat outputs with derivatives.

A trajectory is sampled at the control times ``t_k = k dt`` for ``k = 0..N-1`` into
``TrajectorySamples`` (world frame NED, SI units); ``reference.py`` turns the samples
into the controller's reference tensor by differential flatness.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class TrajectorySamples:
    """Position and its derivatives up to snap, yaw and its first two derivatives.

    pos, vel, acc, jerk, snap : (B, N, 3)  m, m/s, m/s², m/s³, m/s⁴ (world NED)
    yaw, yaw_rate, yaw_acc    : (B, N)     rad, rad/s, rad/s²
    coeffs                    : (B, N, C)  polynomial coefficients of the active segment
                                 (features for the policy), see the producing function
    """

    pos: torch.Tensor
    vel: torch.Tensor
    acc: torch.Tensor
    jerk: torch.Tensor
    snap: torch.Tensor
    yaw: torch.Tensor
    yaw_rate: torch.Tensor
    yaw_acc: torch.Tensor
    coeffs: torch.Tensor

    def validate(self, field: str = "reference"):
        B, N = self.pos.shape[:2]
        for name in ("pos", "vel", "acc", "jerk", "snap"):
            t = getattr(self, name)
            if t.shape != (B, N, 3):
                raise ValueError(f"{field}.{name} must have shape (B, N, 3) = ({B}, {N}, 3), got {tuple(t.shape)}")
        for name in ("yaw", "yaw_rate", "yaw_acc"):
            t = getattr(self, name)
            if t.shape != (B, N):
                raise ValueError(f"{field}.{name} must have shape (B, N) = ({B}, {N}), got {tuple(t.shape)}")
        for name in ("pos", "vel", "acc", "jerk", "snap", "yaw", "yaw_rate", "yaw_acc", "coeffs"):
            t = getattr(self, name)
            if not bool(torch.isfinite(t).all()):
                raise ValueError(f"{field}.{name} contains NaN or inf")
        return self
