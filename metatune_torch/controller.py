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

The map is smooth wherever ``F ≠ 0`` and ``b3d ∦ b1c``; :meth:`GeometricController.vjp`
is its exact transposed Jacobian there, derived by hand (no autograd).
"""
from __future__ import annotations

from typing import NamedTuple

import torch

from . import layout as L
from .so3 import attitude_error, hat
from .vehicles import VehicleParams


class _Fwd(NamedTuple):
    """Intermediates of :meth:`GeometricController.step` that :meth:`~GeometricController.vjp` reuses."""

    e_p: torch.Tensor    # (B,3) position error p̂ − p_d, world, m
    e_v: torch.Tensor    # (B,3) velocity error v̂ − v_d, world, m/s
    F: torch.Tensor      # (B,3) desired thrust vector f R e3, world, N
    nF: torch.Tensor     # (B,1) |F|, N
    b1c: torch.Tensor    # (B,3) heading direction, world
    nc: torch.Tensor     # (B,1) |b3d × b1c|
    Rd: torch.Tensor     # (B,3,3) desired attitude, body -> world
    R: torch.Tensor      # (B,3,3) estimated attitude, body -> world
    RtRd: torch.Tensor   # (B,3,3) R̂ᵀ R_d
    e_R: torch.Tensor    # (B,3) attitude error, rad
    W_c: torch.Tensor    # (B,3) R̂ᵀ R_d Ω_d, estimated body frame, rad/s
    dW_c: torch.Tensor   # (B,3) R̂ᵀ R_d Ω̇_d, estimated body frame, rad/s²


class GeometricController:
    """Controller role: ``step(xh, r, theta) -> u``, ``(B,24),(B,25),(B,12) -> (B,4)``."""

    def __init__(self, vehicle: VehicleParams):
        self.vehicle = vehicle
        self.m, self.g, self.J = vehicle.mass, vehicle.gravity, vehicle.inertia
        self._const_cache = {}

    def _consts(self, like):
        """``(J, g e3)`` as tensors of ``like``'s dtype/device, cached: on a GPU each
        ``new_tensor`` is a blocking host-to-device copy, and step/vjp run thousands of times."""
        key = (like.dtype, like.device, self.J, self.g)
        c = self._const_cache.get(key)
        if c is None:
            c = self._const_cache[key] = (like.new_tensor(self.J), like.new_tensor((0.0, 0.0, self.g)))
        return c

    def desired(self, xh, r, theta) -> torch.Tensor:
        """The desired attitude ``R_d`` (B,3,3) the controller steers to at this estimate
        (what an attitude setpoint to an autopilot should carry)."""
        return self._geometry(xh, r, theta).Rd

    def _geometry(self, xh, r, theta) -> _Fwd:
        m = self.m
        _, ge3 = self._consts(xh)
        p, v, df = xh[:, L.XH_P], xh[:, L.XH_V], xh[:, L.XH_DF]
        R = L.mat(xh[:, L.XH_R])
        kp, kv = theta[:, L.G_KP], theta[:, L.G_KV]
        yaw = r[:, L.R_YAW]

        e_p, e_v = p - r[:, L.R_P], v - r[:, L.R_V]
        F = kp * e_p + kv * e_v + m * (ge3 - r[:, L.R_A]) + df
        nF = F.norm(dim=-1, keepdim=True)
        b3 = F / nF
        b1c = torch.cat((torch.cos(yaw), torch.sin(yaw), torch.zeros_like(yaw)), dim=-1)
        c = torch.cross(b3, b1c, dim=-1)
        nc = c.norm(dim=-1, keepdim=True)
        b2 = c / nc
        b1 = torch.cross(b2, b3, dim=-1)
        Rd = torch.stack((b1, b2, b3), dim=-1)

        e_R = attitude_error(R, Rd)
        RtRd = R.transpose(-1, -2) @ Rd
        # Ω_d and Ω̇_d are adjacent in r (layout.py): one (3×3)(3×2) product maps both
        W_cc = RtRd @ r[:, L.R_W.start:L.R_DW.stop].reshape(-1, 2, 3).transpose(-1, -2)
        return _Fwd(e_p, e_v, F, nF, b1c, nc, Rd, R, RtRd, e_R, W_cc[..., 0], W_cc[..., 1])

    def step(self, xh, r, theta):
        """Control ``u = (f [N], τ [N·m, body FRD])``, ``(B,4)``, from the estimate ``xh``,
        reference ``r`` and gains ``theta`` (layouts in ``layout.py``)."""
        J, _ = self._consts(xh)
        fw = self._geometry(xh, r, theta)
        W, dtau = xh[:, L.XH_W], xh[:, L.XH_DT]
        kR, kW = theta[:, L.G_KR], theta[:, L.G_KW]
        f = (fw.F * fw.R[:, :, 2]).sum(-1, keepdim=True)
        tau = (-kR * fw.e_R - kW * (W - fw.W_c) + torch.cross(W, J * W, dim=-1)
               - J * (torch.cross(W, fw.W_c, dim=-1) - fw.dW_c) - dtau)
        return torch.cat((f, tau), dim=-1)

    def vjp(self, xh, r, theta, g_out):
        """Transposed Jacobian of :meth:`step`: ``g_out = dL/du (B,4) -> (dL/dxh, dL/dr, dL/dθ)``.

        Returns ``(B,24), (B,25), (B,12)`` in the layouts of ``layout.py`` (same frames and
        units as the inputs, per unit of L). ``R̂`` and ``R_ref`` are treated as free 3×3
        entries (as autograd does), not as points on SO(3); the ``R_ref`` slice of ``r``
        does not enter the controller, so its gradient is zero.
        """
        m = self.m
        J, _ = self._consts(xh)
        kR, kW = theta[:, L.G_KR], theta[:, L.G_KW]
        W = xh[:, L.XH_W]
        fw = self._geometry(xh, r, theta)
        Rd, R = fw.Rd, fw.R
        b2, b3 = Rd[:, :, 1], Rd[:, :, 2]
        cross = lambda a, b: torch.cross(a, b, dim=-1)  # noqa: E731
        g_f, g_tau = g_out[:, L.U_F], g_out[:, L.U_TAU]

        # torque τ(e_R, Ω̂, Ω_c, Ω̇_c = R̂ᵀR_dΩ̇_d); J is diagonal so J∘ is self-adjoint
        h = J * g_tau
        g_W = -kW * g_tau + cross(J * W, g_tau) + J * cross(g_tau, W) - cross(fw.W_c, h)
        g_Wc = kW * g_tau + cross(W, h)

        # Ω_c = A Ω_d, Ω̇_c = A Ω̇_d and e_R = ½ vee(Aᵀ − A) all read A = R̂ᵀR_d; fusing them
        # into one cotangent of A saves the two products attitude_error_vjp would cost.
        # The adjoint of e ↦ ½ vee(Aᵀ − A) is g ↦ −½ hat(g) (vee = (M32, M13, M21) as in so3.py),
        # and g_eR = −k_R∘g_τ.
        g_cc = torch.stack((g_Wc, h), dim=-1)  # (B,3,2): cotangents of [Ω_c Ω̇_c]
        g_A = g_cc @ r[:, L.R_W.start:L.R_DW.stop].reshape(-1, 2, 3) + hat(0.5 * kR * g_tau)
        g_R = Rd @ g_A.transpose(-1, -2)
        g_R[:, :, 2] += g_f * fw.F  # f = F · R̂e3
        g_Rd = R @ g_A

        # R_d = [b1 b2 b3] with b1 = b2 × b3, b2 = c/|c|, c = b3 × b1c, b3 = F/|F|
        g_b1 = g_Rd[:, :, 0]
        g_b2 = g_Rd[:, :, 1] + cross(b3, g_b1)
        g_c = (g_b2 - b2 * (b2 * g_b2).sum(-1, keepdim=True)) / fw.nc
        g_b3 = g_Rd[:, :, 2] + cross(g_b1, b2) + cross(fw.b1c, g_c)
        g_b1c = cross(g_c, b3)
        b1c = fw.b1c
        # db1c/dψ = (−sin ψ, cos ψ, 0)
        g_yaw = (b1c[:, :1] * g_b1c[:, 1:2] - b1c[:, 1:2] * g_b1c[:, :1])
        g_F = (g_b3 - b3 * (b3 * g_b3).sum(-1, keepdim=True)) / fw.nF + g_f * R[:, :, 2]

        # (Ω_d, Ω̇_d) cotangents Aᵀ[g_Ωc g_Ω̇c], laid out as r[10:16]
        g_Wd_dWd = (fw.RtRd.transpose(-1, -2) @ g_cc).transpose(-1, -2).reshape(-1, 6)

        g_kpv = theta[:, L.G_KP.start:L.G_KV.stop] * g_F.repeat(1, 2)  # (k_p∘g_F, k_v∘g_F)
        g_xh = torch.cat((g_kpv, g_F, g_R.reshape(-1, 9), g_W, -g_tau), dim=-1)
        g_r = torch.cat((-g_kpv, -m * g_F, g_yaw, g_Wd_dWd, g_F.new_zeros(g_F.shape[0], 9)), dim=-1)
        g_theta = torch.cat((fw.e_p * g_F, fw.e_v * g_F, -fw.e_R * g_tau,
                             -(W - fw.W_c) * g_tau), dim=-1)
        return g_xh, g_r, g_theta
