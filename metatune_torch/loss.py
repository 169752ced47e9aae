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
from .so3 import attitude_error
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

    def errors(self, x, xh, u, r, d):
        """The three error vectors ``(B,12), (B,18), (B,4)`` the weights apply to."""
        R = L.mat(x[:, L.X_R])
        e_x = torch.cat((x[:, L.X_P] - r[:, L.R_P], x[:, L.X_V] - r[:, L.R_V],
                         attitude_error(R, L.mat(r[:, L.R_RREF])), x[:, L.X_W] - r[:, L.R_W]), dim=-1)
        e_xh = torch.cat((xh[:, L.XH_P] - x[:, L.X_P], xh[:, L.XH_V] - x[:, L.X_V],
                          xh[:, L.XH_DF] - d[:, L.D_F], attitude_error(L.mat(xh[:, L.XH_R]), R),
                          xh[:, L.XH_W] - x[:, L.X_W], xh[:, L.XH_DT] - d[:, L.D_TAU]), dim=-1)
        e_u = torch.cat((u[:, L.U_F] - self.hover, u[:, L.U_TAU]), dim=-1)
        return e_x, e_xh, e_u

    def step(self, x, xh, u, r, d):
        w = self.weights
        e_x, e_xh, e_u = self.errors(x, xh, u, r, d)
        return ((x.new_tensor(w.w_x) * e_x * e_x).sum(-1) + (x.new_tensor(w.w_xh) * e_xh * e_xh).sum(-1)
                + w.lambda_u * (e_u * e_u).sum(-1))
