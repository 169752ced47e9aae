"""Plant ``f``: SE(3) rigid body with thrust/torque input and force/torque disturbance.

Continuous model (paper §IV, NED world, FRD body)::

    ṗ = v,   m v̇ = m g e3 − f R e3 + d_f,   Ṙ = R Ω^,   J Ω̇ = −Ω × JΩ + τ + d_τ

Discrete map (semi-implicit Euler, step ``dt``), differentiated exactly by ``vjp``::

    v⁺ = v + dt (g e3 − f R e3 / m + d_f / m)
    p⁺ = p + dt v⁺
    Ω⁺ = Ω + dt J⁻¹ (τ + d_τ − Ω × JΩ)
    R⁺ = R exp(dt Ω⁺^)                      (stays on SO(3) up to round-off)
"""
from __future__ import annotations

import torch

from . import layout as L
from .so3 import exp_so3
from .vehicles import VehicleParams


class QuadrotorDynamics:
    """Plant role: ``step(x, u, d) -> x⁺`` with shapes ``(B,18), (B,4), (B,6) -> (B,18)``."""

    def __init__(self, vehicle: VehicleParams, dt: float):
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        self.vehicle, self.dt = vehicle, float(dt)
        self.m, self.g = vehicle.mass, vehicle.gravity
        self.J = vehicle.inertia

    def step(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        dt, m = self.dt, self.m
        J = x.new_tensor(self.J)
        v, R, W = x[:, L.X_V], L.mat(x[:, L.X_R]), x[:, L.X_W]
        f, tau = u[:, L.U_F], u[:, L.U_TAU]
        ge3 = x.new_tensor((0.0, 0.0, self.g))
        v_n = v + dt * (ge3 - f * R[:, :, 2] / m + d[:, L.D_F] / m)
        p_n = x[:, L.X_P] + dt * v_n
        W_n = W + dt * (tau + d[:, L.D_TAU] - torch.cross(W, J * W, dim=-1)) / J
        R_n = R @ exp_so3(dt * W_n)
        return torch.cat((p_n, v_n, R_n.reshape(-1, 9), W_n), dim=-1)
