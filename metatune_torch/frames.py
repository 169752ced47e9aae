"""The desired attitude built from a thrust direction and a heading (used by the
controller and by the reference's flatness map, so both construct ``R_d`` the same way)."""
from __future__ import annotations

import torch


def attitude_from_thrust_yaw(F: torch.Tensor, yaw: torch.Tensor) -> torch.Tensor:
    """``R_d = [b1 b2 b3]`` with ``b3 = F/|F|`` (body z, NED) and heading ``yaw`` (rad).

    ``F`` (..., 3) is the desired ``f R e3`` (points down along body z); ``yaw`` (...)
    sets ``b1c = (cos ψ, sin ψ, 0)``; ``b2 = b3 × b1c / |b3 × b1c|``, ``b1 = b2 × b3``.
    Singular only when ``F`` is horizontal along ``b1c`` (beyond 90° of tilt).
    """
    b3 = F / F.norm(dim=-1, keepdim=True)
    b1c = torch.stack((torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw)), dim=-1)
    c = torch.cross(b3, b1c, dim=-1)
    b2 = c / c.norm(dim=-1, keepdim=True)
    b1 = torch.cross(b2, b3, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)
