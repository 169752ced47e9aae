"""Controller ``h``: geometric tracking controller on SE(3) (Lee, Leok, McClamroch 2010).

Acts on the observer's estimate ``x̂`` with axis-wise gains θ = (k_p, k_v, k_R, k_Ω) and
compensates the estimated disturbances. NED world, FRD body, thrust along −b3::

    e_p = p̂ − p_d,  e_v = v̂ − v_d
    F   = k_p∘e_p + k_v∘e_v + m g e3 − m a_d + d̂_f        (desired f R e3, N)
    b3d = F/|F|,  b2d = b3d × b1c / |b3d × b1c|,  b1d = b2d × b3d,  b1c = (cos ψ_d, sin ψ_d, 0)
    R_d = [b1d b2d b3d],  f = F · R̂ e3
    e_R = ½ vee(R_dᵀ R̂ − R̂ᵀ R_d),  Ω_c = R̂ᵀ R_d Ω_d,  e_Ω = Ω̂ − Ω_c
    τ   = −k_R∘e_R − k_Ω∘e_Ω + Ω̂ × JΩ̂ − J(Ω̂ × Ω_c − R̂ᵀ R_d Ω̇_d) − d̂_τ

The feed-forward ``Ω_d, Ω̇_d`` comes from differential flatness of the reference alone
(jerk and snap, see ``reference.py``) and is expressed in the reference body frame; it
is an exogenous input here, so the loop does not differentiate through the flatness map.
"""
from __future__ import annotations

import torch

from . import layout as L
from .so3 import attitude_error
from .vehicles import VehicleParams


class GeometricController:
    """Controller role: ``step(xh, r, theta) -> u``, ``(B,24),(B,25),(B,12) -> (B,4)``."""

    def __init__(self, vehicle: VehicleParams):
        self.vehicle = vehicle
        self.m, self.g, self.J = vehicle.mass, vehicle.gravity, vehicle.inertia

    def step(self, xh, r, theta):
        m = self.m
        J = xh.new_tensor(self.J)
        ge3 = xh.new_tensor((0.0, 0.0, self.g))
        p, v, df = xh[:, L.XH_P], xh[:, L.XH_V], xh[:, L.XH_DF]
        R, W, dtau = L.mat(xh[:, L.XH_R]), xh[:, L.XH_W], xh[:, L.XH_DT]
        kp, kv, kR, kW = theta[:, L.G_KP], theta[:, L.G_KV], theta[:, L.G_KR], theta[:, L.G_KW]
        yaw = r[:, L.R_YAW]

        F = kp * (p - r[:, L.R_P]) + kv * (v - r[:, L.R_V]) + m * (ge3 - r[:, L.R_A]) + df
        b3 = F / F.norm(dim=-1, keepdim=True)
        b1c = torch.cat((torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw)), dim=-1)
        c = torch.cross(b3, b1c, dim=-1)
        b2 = c / c.norm(dim=-1, keepdim=True)
        b1 = torch.cross(b2, b3, dim=-1)
        Rd = torch.stack((b1, b2, b3), dim=-1)
        f = (F * R[:, :, 2]).sum(-1, keepdim=True)

        e_R = attitude_error(R, Rd)
        RtRd = R.transpose(-1, -2) @ Rd
        W_c = (RtRd @ r[:, L.R_W, None])[..., 0]
        dW_c = (RtRd @ r[:, L.R_DW, None])[..., 0]
        tau = (-kR * e_R - kW * (W - W_c) + torch.cross(W, J * W, dim=-1)
               - J * (torch.cross(W, W_c, dim=-1) - dW_c) - dtau)
        return torch.cat((f, tau), dim=-1)
