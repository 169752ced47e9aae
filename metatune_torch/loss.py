"""Per-step loss ``ℓ`` (paper §IV-A, Objective Function), diagonal weights.

    ℓ = ‖x − x_d‖²_{W_x} + ‖x̂ − x‖²_{W_x̂} + λ_u ‖u − u_hover‖²

* tracking error (12, weights ``w_x``): ``p − p_d``, ``v − v_d`` (m, m/s, world),
  ``e_R = ½ vee(R_refᵀ R − Rᵀ R_ref)`` (rad), ``Ω − Ω_d`` (rad/s, body);
* estimation error (18, weights ``w_xh``): ``p̂ − p``, ``v̂ − v``, ``d̂_f − d*_f`` (N),
  ``½ vee(Rᵀ R̂ − R̂ᵀ R)``, ``Ω̂ − Ω``, ``d̂_τ − d*_τ`` (N·m). The targets ``d*`` are the
  *lumped* disturbances the ESO actually sees: what the true plant (per-task parameters
  in the state's PAR block) does beyond the observer's nominal model (the vehicle's
  ``m_n, J_n, c_v,n, c_W,n``), in force / torque units of that model::

      d*_f = (m_n/m)(d_f − c_v v) + c_v,n v + (1 − m_n/m) f_a R e3
      d*_τ = (J_n/J)∘(τ_a + d_τ − Ω × JΩ − c_W Ω) − (τ_a − Ω × J_nΩ − c_W,n Ω)

  (``f_a, τ_a``: the actuated wrench in the state). With the nominal plant they reduce
  to the wind ``d_f, d_τ``; the motor-lag mismatch is not part of them;
* effort: thrust relative to hover ``f − m g`` and torque ``τ``, so that λ_u regularises
  effort without biasing the vehicle to sink.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from . import layout as L
from .so3 import attitude_error, attitude_error_vjp
from .vehicles import VehicleParams


@dataclass(frozen=True)
class LossWeights:
    """Diagonal weights: ``w_x`` (12), ``w_xh`` (18), scalar ``lambda_u``; all >= 0."""

    w_x: tuple = (1.0,) * 3 + (0.05,) * 3 + (0.0,) * 3 + (0.0,) * 3
    w_xh: tuple = (0.0,) * 6 + (0.01,) * 3 + (0.0,) * 6 + (1.0,) * 3
    lambda_u: float = 1e-4

    def __post_init__(self):
        for name, n in (("w_x", 12), ("w_xh", 18)):
            w = tuple(float(v) for v in getattr(self, name))
            object.__setattr__(self, name, w)
            if len(w) != n:
                raise ValueError(f"loss.{name} must have {n} entries, got {len(w)}")
            for i, v in enumerate(w):
                if not (math.isfinite(v) and v >= 0):
                    raise ValueError(f"loss.{name}[{i}] must be finite and >= 0, got {v}")
        if not (math.isfinite(self.lambda_u) and self.lambda_u >= 0):
            raise ValueError(f"loss.lambda_u must be finite and >= 0, got {self.lambda_u}")

    def without_observer_terms(self) -> "LossWeights":
        """The DiffTune baseline's loss: estimation weights zero."""
        return LossWeights(self.w_x, (0.0,) * 18, self.lambda_u)


class TrackingLoss:
    """Loss role: ``step(x, xh, u, r, d) -> ℓ`` of shape ``(B,)``."""

    def __init__(self, vehicle: VehicleParams, weights: LossWeights = LossWeights()):
        self.vehicle, self.weights = vehicle, weights
        self.hover = vehicle.hover_thrust
        self.m_n, self.J_n = vehicle.mass, tuple(vehicle.inertia)
        self.c_n, self.cw_n = vehicle.drag, vehicle.angular_damping
        self._cache = {}

    def _w(self, like):
        """``(w_x, w_xh)`` as tensors, cached per dtype/device (no host copy per call); built
        in place under ``torch.compile``, and outside inference mode so that a first call
        under ``torch.inference_mode`` cannot poison later autograd."""
        w = self.weights
        if torch.compiler.is_compiling():
            return like.new_tensor(w.w_x), like.new_tensor(w.w_xh)
        key = (like.dtype, like.device)
        c = self._cache.get(key)
        if c is None:
            with torch.inference_mode(False):
                c = self._cache[key] = (like.new_tensor(w.w_x), like.new_tensor(w.w_xh))
        return c

    def _lumped(self, x, d):
        """The lumped disturbances ``(d*_f (B,3) N world, d*_τ (B,3) N·m body)`` and the
        intermediates :meth:`vjp` reuses (module docstring)."""
        J_n = x.new_tensor(self.J_n)
        m, J = x[:, L.X_MASS], x[:, L.X_INERTIA]
        c, cw = x[:, L.X_DRAG], x[:, L.X_ANGDAMP]
        v, W, b3 = x[:, L.X_V], x[:, L.X_W], L.mat(x[:, L.X_R])[:, :, 2]
        f_a, tau_a = x[:, L.X_U][:, :1], x[:, L.X_U][:, 1:]
        rho, kap = self.m_n / m, J_n / J
        JW, JnW = J * W, J_n * W
        q = tau_a + d[:, L.D_TAU] - torch.cross(W, JW, dim=-1) - cw * W
        d_f = rho * (d[:, L.D_F] - c * v) + self.c_n * v + (1 - rho) * f_a * b3
        d_t = kap * q - (tau_a - torch.cross(W, JnW, dim=-1) - self.cw_n * W)
        return d_f, d_t, (m, J, c, cw, v, W, b3, f_a, rho, kap, JW, JnW, J_n, q)

    def _errors(self, x, xh, u, r, d):
        """:meth:`errors` plus the stacked rotation pairs ``(R, R̂), (R_ref, R)`` (B,2,3,3).

        Both attitude errors go through one batched ``attitude_error`` call (and one
        ``attitude_error_vjp`` call in :meth:`vjp`).
        """
        R = L.mat(x[:, L.X_R])
        Ra = torch.stack((R, L.mat(xh[:, L.XH_R])), dim=1)
        Rb = torch.stack((L.mat(r[:, L.R_RREF]), R), dim=1)
        e_att = attitude_error(Ra, Rb)
        e_x = torch.cat((x[:, L.X_P] - r[:, L.R_P], x[:, L.X_V] - r[:, L.R_V],
                         e_att[:, 0], x[:, L.X_W] - r[:, L.R_W]), dim=-1)
        d_f, d_t, _ = self._lumped(x, d)
        e_xh = torch.cat((xh[:, L.XH_P] - x[:, L.X_P], xh[:, L.XH_V] - x[:, L.X_V],
                          xh[:, L.XH_DF] - d_f, e_att[:, 1],
                          xh[:, L.XH_W] - x[:, L.X_W], xh[:, L.XH_DT] - d_t), dim=-1)
        e_u = torch.cat((u[:, L.U_F] - self.hover, u[:, L.U_TAU]), dim=-1)
        return e_x, e_xh, e_u, Ra, Rb

    def errors(self, x, xh, u, r, d):
        """The three error vectors ``(B,12), (B,18), (B,4)`` the weights apply to."""
        return self._errors(x, xh, u, r, d)[:3]

    def step(self, x, xh, u, r, d):
        w_x, w_xh = self._w(x)
        e_x, e_xh, e_u = self.errors(x, xh, u, r, d)
        return ((w_x * e_x * e_x).sum(-1) + (w_xh * e_xh * e_xh).sum(-1)
                + self.weights.lambda_u * (e_u * e_u).sum(-1))

    def vjp(self, x, xh, u, r, d, g_out):
        """Transposed Jacobian of :meth:`step`: ``(g_x, g_xh, g_u, g_r, g_d)`` given ``g_out = dL/dℓ``.

        Shapes ``(B,108), (B,28), (B,4), (B,25), (B,6), (B,) -> (B,108), (B,28), (B,4), (B,25),
        (B,6)``; each gradient uses the layout, frames and units of its input (``L`` per unit
        of it), rotation matrices w.r.t. their 9 raw entries (ambient), matching autograd.
        ``a_d``, ``yaw``, ``dW_d``, the delay line, lag, ``t_max``, delay weights and the
        estimated wrench do not enter ℓ (their gradient is zero); the plant parameters
        mass, inertia, drag and damping and the actuated wrench do, through ``d*``.
        """
        w_x, w_xh = self._w(x)
        e_x, e_xh, e_u, Ra, Rb = self._errors(x, xh, u, r, d)
        B = x.shape[0]
        G = 2 * g_out[:, None]
        gx, gxh, gu = (w_x * G) * e_x, (w_xh * G) * e_xh, (self.weights.lambda_u * G) * e_u
        gRa, gRb = attitude_error_vjp(Ra, Rb, torch.stack((gx[:, 6:9], gxh[:, 9:12]), dim=1))
        g_df, g_dt, g_xl = self._lumped_vjp(x, d, -gxh[:, 6:9], -gxh[:, 15:18])
        # the true R appears in both errors: as the attitude of e_x and as the reference of e_xh
        g_x = torch.cat((gx[:, :6] - gxh[:, :6], (gRa[:, 0] + gRb[:, 1]).reshape(B, 9),
                         gx[:, 9:12] - gxh[:, 12:15], x.new_zeros(B, x.shape[1] - L.X_BODY_DIM)), dim=-1) + g_xl
        g_xh = torch.cat((gxh[:, :9], gRa[:, 1].reshape(B, 9), gxh[:, 12:18], xh.new_zeros(B, 4)), dim=-1)
        zero = gx.new_zeros(B, 4)  # a_d (3) + yaw (1), then dW_d (3)
        g_r = torch.cat((-gx[:, :6], zero, -gx[:, 9:12], zero[:, :3], gRb[:, 0].reshape(B, 9)), dim=-1)
        g_d = torch.cat((g_df, g_dt), dim=-1)
        return g_x, g_xh, gu, g_r, g_d

    def _lumped_vjp(self, x, d, G_f, G_t):
        """Transposed Jacobian of :meth:`_lumped` given the cotangents ``G_f, G_t`` of
        ``d*_f, d*_τ``: ``(g_d_f (B,3), g_d_τ (B,3), g_x (B,X_DIM))``."""
        _, _, (m, J, c, cw, v, W, b3, f_a, rho, kap, JW, JnW, J_n, q) = self._lumped(x, d)
        cross = lambda a, b: torch.cross(a, b, dim=-1)  # noqa: E731
        gx = torch.zeros_like(x)
        # force: d*_f = ρ (d_f − c v) + c_n v + (1 − ρ) f_a b3, ρ = m_n / m
        g_rho = ((d[:, L.D_F] - c * v - f_a * b3) * G_f).sum(-1, keepdim=True)
        gx[:, L.X_MASS] = -rho / m * g_rho
        gx[:, L.X_V] = (self.c_n - rho * c) * G_f
        gx[:, L.X_DRAG] = -rho * (v * G_f).sum(-1, keepdim=True)
        # R e3 is R's third column: row-major entries 2, 5, 8 of the R slice
        gx[:, L.X_R.start + 2:L.X_R.stop:3] = (1 - rho) * f_a * G_f
        gx[:, L.X_U.start:L.X_U.start + 1] = (1 - rho) * (b3 * G_f).sum(-1, keepdim=True)
        # torque: d*_τ = κ∘q − (τ_a − Ω × J_nΩ − c_W,n Ω), κ = J_n / J, q = τ_a + d_τ − Ω × JΩ − c_W Ω
        h = kap * G_t                                   # cotangent of q
        gx[:, L.X_U.start + 1:L.X_U.stop] = h - G_t
        # d(Ω × AΩ) for diagonal A maps a cotangent k to AΩ × k − A(Ω × k) (as in dynamics.py)
        gW = (-(cross(JW, h) - J * cross(W, h)) + (cross(JnW, G_t) - J_n * cross(W, G_t))
              - cw * h + self.cw_n * G_t)
        gx[:, L.X_W] = gW
        # J enters through κ = J_n / J and through Ω × JΩ (linear in J: cotangent Ω ∘ (k × Ω) for k = −h)
        gx[:, L.X_INERTIA] = -kap / J * q * G_t + W * cross(-h, W)
        gx[:, L.X_ANGDAMP] = -(W * h).sum(-1, keepdim=True)
        return rho * G_f, h, gx
