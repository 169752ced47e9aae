"""Plant ``f``: SE(3) rigid body with thrust/torque input and force/torque disturbance.

Continuous model (paper §IV, NED world, FRD body)::

    ṗ = v,   m v̇ = m g e3 − f R e3 + d_f,   Ṙ = R Ω^,   J Ω̇ = −Ω × JΩ + τ + d_τ

The commanded wrench ``u = (f, τ)`` reaches the body through the motors' first-order lag
(time constant ``vehicle.motor_tau``, identical for the four rotors, so the wrench itself
is lagged), held in the state as the actuated wrench ``u_a``. Discrete map (exact lag,
then semi-implicit Euler, step ``dt``), differentiated exactly by ``vjp``::

    u_a⁺ = u_a + a (u − u_a),   a = 1 − exp(−dt/τ_m)   (a = 1 without lag)
    (f, τ) = u_a⁺
    v⁺ = v + dt (g e3 − f R e3 / m + d_f / m)
    p⁺ = p + dt v⁺
    Ω⁺ = Ω + dt J⁻¹ (τ + d_τ − Ω × JΩ)
    R⁺ = R exp(dt Ω⁺^)                      (stays on SO(3) up to round-off)
"""
from __future__ import annotations

import math

import torch

from . import layout as L
from .so3 import exp_so3, exp_so3_and_vjp
from .vehicles import VehicleParams


class QuadrotorDynamics:
    """Plant role: ``step(x, u, d) -> x⁺`` with shapes ``(B,22), (B,4), (B,6) -> (B,22)``.

    ``motor_lag=False`` applies the command at once (``a = 1``), the textbook rigid body.
    """

    def __init__(self, vehicle: VehicleParams, dt: float, motor_lag: bool = True):
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        self.vehicle, self.dt = vehicle, float(dt)
        self.m, self.g = vehicle.mass, vehicle.gravity
        self.J = vehicle.inertia
        tau_m = vehicle.motor_tau if motor_lag else 0.0
        self.lag = 1.0 - math.exp(-self.dt / tau_m) if tau_m > 0 else 1.0

    def step(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        u_a = x[:, L.X_U] + self.lag * (u - x[:, L.X_U])
        return torch.cat((self._body_step(x, u_a, d), u_a), dim=-1)

    def vjp(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor, g_out: torch.Tensor):
        """Transposed Jacobian of :meth:`step`: ``(gx, gu, gd)`` given ``g_out = dL/dx⁺``
        (shapes ``(B,22), (B,4), (B,6), (B,22) -> (B,22), (B,4), (B,6)``)."""
        a = self.lag
        u_a = x[:, L.X_U] + a * (u - x[:, L.X_U])
        gx, gu_a, gd = self._body_vjp(x, u_a, d, g_out[:, :L.X_BODY_DIM])
        gu_a = gu_a + g_out[:, L.X_U]
        return torch.cat((gx, (1 - a) * gu_a), dim=-1), a * gu_a, gd

    def _body_step(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor) -> torch.Tensor:
        """The rigid body driven by the actuated wrench ``u``: ``-> (B, 18)``."""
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

    def _body_vjp(self, x: torch.Tensor, u: torch.Tensor, d: torch.Tensor, g_out: torch.Tensor):
        """Transposed Jacobian of :meth:`_body_step`: ``(gx, gu, gd)`` given ``g_out = dL/dx⁺``.

        Shapes ``(B,22), (B,4), (B,6), (B,18) -> (B,18), (B,4), (B,6)``; every gradient uses
        the layout (and hence the frames) of the quantity it is taken with respect to, in
        units of ``L`` per unit of that quantity. ``dL/dR`` is the gradient w.r.t. the 9 raw
        matrix entries (ambient, not a tangent vector), matching autograd through ``step``.
        Analytic: the forward intermediates are recomputed, not taken from a tape.
        """
        dt, m = self.dt, self.m
        J = x.new_tensor(self.J)
        R, W = L.mat(x[:, L.X_R]), x[:, L.X_W]
        f = u[:, L.U_F]
        JW = J * W
        W_n = W + dt * (u[:, L.U_TAU] + d[:, L.D_TAU] - torch.cross(W, JW, dim=-1)) / J

        gp, gv, gRn, gWn = g_out[:, L.X_P], g_out[:, L.X_V], L.mat(g_out[:, L.X_R]), g_out[:, L.X_W]
        # p⁺ = p + dt v⁺, so v⁺ collects its own cotangent plus dt times p⁺'s
        gv_n = gv + dt * gp
        # R⁺ = R E(phi), phi = dt Ω⁺: dL/dR = G Eᵀ and dL/dE = Rᵀ G (G = dL/dR⁺)
        E, g_phi = exp_so3_and_vjp(dt * W_n, R.transpose(-1, -2) @ gRn)
        gR = gRn @ E.transpose(-1, -2)
        gW_n = gWn + dt * g_phi
        # v⁺ reads R only through its third column R e3 (thrust axis); gR is a fresh tensor
        gR[:, :, 2] -= (dt / m) * f * gv_n
        # τ and d_τ enter Ω⁺ identically, as dt J⁻¹ (·)
        h = (dt / J) * gW_n
        # d(Ω × JΩ) = −(JΩ)^ dΩ + Ω^ J dΩ, whose transpose maps h to JΩ × h − J (Ω × h)
        gW = gW_n - torch.cross(JW, h, dim=-1) + J * torch.cross(W, h, dim=-1)
        gf = -(dt / m) * (gv_n * R[:, :, 2]).sum(-1, keepdim=True)
        gx = torch.cat((gp, gv_n, gR.reshape(-1, 9), gW), dim=-1)
        gu = torch.cat((gf, h), dim=-1)
        gd = torch.cat(((dt / m) * gv_n, h), dim=-1)
        return gx, gu, gd
