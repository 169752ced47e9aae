"""Per-step loss ``ℓ`` (paper §IV-A, Objective Function), diagonal weights.

    ℓ = ‖x − x_d‖²_{W_x} + ‖x̂ − x‖²_{W_x̂} + λ_u ‖u − u_hover‖²

* tracking error (12, weights ``w_x``): ``p − p_d``, ``v − v_d`` (m, m/s, world),
  ``e_R = ½ vee(R_refᵀ R − Rᵀ R_ref)`` (rad), ``Ω − Ω_d`` (rad/s, body);
* estimation error (18, weights ``w_xh``): ``p̂ − p``, ``v̂ − v``, ``d̂_f − d_f`` (N),
  ``½ vee(Rᵀ R̂ − R̂ᵀ R)``, ``Ω̂ − Ω``, ``d̂_τ − d_τ`` (N·m) — the true disturbance is
  known in simulation, so the observer is asked to estimate it;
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
        e_xh = torch.cat((xh[:, L.XH_P] - x[:, L.X_P], xh[:, L.XH_V] - x[:, L.X_V],
                          xh[:, L.XH_DF] - d[:, L.D_F], e_att[:, 1],
                          xh[:, L.XH_W] - x[:, L.X_W], xh[:, L.XH_DT] - d[:, L.D_TAU]), dim=-1)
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

        Shapes ``(B,18), (B,24), (B,4), (B,25), (B,6), (B,) -> (B,18), (B,24), (B,4), (B,25),
        (B,6)``; each gradient uses the layout, frames and units of its input (``L`` per unit
        of it), rotation matrices w.r.t. their 9 raw entries (ambient), matching autograd.
        ``a_d``, ``yaw`` and ``dW_d`` do not enter ℓ (their gradient is zero).
        """
        w_x, w_xh = self._w(x)
        e_x, e_xh, e_u, Ra, Rb = self._errors(x, xh, u, r, d)
        B = x.shape[0]
        G = 2 * g_out[:, None]
        gx, gxh, gu = (w_x * G) * e_x, (w_xh * G) * e_xh, (self.weights.lambda_u * G) * e_u
        gRa, gRb = attitude_error_vjp(Ra, Rb, torch.stack((gx[:, 6:9], gxh[:, 9:12]), dim=1))
        # the true R appears in both errors: as the attitude of e_x and as the reference of e_xh
        # the loss does not read the actuated wrench x[:, X_U]
        g_x = torch.cat((gx[:, :6] - gxh[:, :6], (gRa[:, 0] + gRb[:, 1]).reshape(B, 9),
                         gx[:, 9:12] - gxh[:, 12:15], x.new_zeros(B, x.shape[1] - L.X_BODY_DIM)), dim=-1)
        g_xh = torch.cat((gxh[:, :9], gRa[:, 1].reshape(B, 9), gxh[:, 12:18]), dim=-1)
        zero = gx.new_zeros(B, 4)  # a_d (3) + yaw (1), then dW_d (3)
        g_r = torch.cat((-gx[:, :6], zero, -gx[:, 9:12], zero[:, :3], gRb[:, 0].reshape(B, 9)), dim=-1)
        g_d = -torch.cat((gxh[:, 6:9], gxh[:, 15:18]), dim=-1)
        return g_x, g_xh, gu, g_r, g_d
