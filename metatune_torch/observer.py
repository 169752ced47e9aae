"""Observer ``o``: nonlinear extended state observer (ESO) on SE(3), 6 gains.

Predict with the model, correct with the new measurement ``y_{k+1}`` (so the map has
the paper's form ``x̂⁺ = o(x̂, u, y⁺; ψ)``). Translational part, world frame::

    e_p  = p̂ + dt v̂ − p_m                          (prediction error, m)
    p̂⁺  = p̂ + dt (v̂ − β1 e_p)
    v̂⁺  = v̂ + dt (g e3 − f R̂ e3 / m + d̂_f / m − β2 fal(e_p, α1))
    d̂_f⁺ = d̂_f − dt m β3 fal(e_p, α2)

Rotational part, analogous on SO(3), body frame::

    e_R  = ½ vee(R_mᵀ R̄ − R̄ᵀ R_m),  R̄ = R̂ exp(dt Ω̂^)   (prediction error, rad)
    R̂⁺  = R̂ exp(dt (Ω̂ − β4 e_R)^)
    Ω̂⁺  = Ω̂ + dt (J⁻¹(τ + d̂_τ − Ω̂ × JΩ̂) − β5 fal(e_R, α1))
    d̂_τ⁺ = d̂_τ − dt β6 J fal(e_R, α2)

``fal(e, α) = e ((e² + δ²)/δ²)^((α−1)/2)`` is a smooth surrogate of Han's fal, scaled to
unit slope at ``e = 0``: small errors see the linear ESO (poles set by β, see
``gains.py``), large errors a gain that falls off like ``|e|^(α−1)`` (less peaking).
The measured body rate enters only through ``R_m``'s history: like the position
channel, the rotational channel is driven by its lowest-order measurement.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from . import layout as L
from .so3 import attitude_error, exp_so3
from .vehicles import VehicleParams


@dataclass(frozen=True)
class ESOShape:
    """Fixed (not tuned) shape of the fal nonlinearity: exponents and linear zone widths."""

    alpha1: float = 0.75
    alpha2: float = 0.5
    delta_p: float = 0.05   # m
    delta_R: float = 0.05   # rad

    def __post_init__(self):
        for name in ("alpha1", "alpha2"):
            a = getattr(self, name)
            if not 0 < a <= 1:
                raise ValueError(f"eso.{name} must lie in (0, 1], got {a}")
        for name in ("delta_p", "delta_R"):
            if not getattr(self, name) > 0:
                raise ValueError(f"eso.{name} must be > 0, got {getattr(self, name)}")


def fal(e: torch.Tensor, alpha: float, delta: float) -> torch.Tensor:
    """Smooth unit-slope fal, elementwise."""
    return e * (1 + (e / delta) ** 2) ** (0.5 * (alpha - 1))


class ExtendedStateObserver:
    """Observer role: ``step(xh, u, y, psi) -> xh⁺``, ``(B,24),(B,4),(B,15),(B,6) -> (B,24)``."""

    def __init__(self, vehicle: VehicleParams, dt: float, shape: ESOShape = ESOShape()):
        if not dt > 0:
            raise ValueError(f"dt must be > 0 s, got {dt}")
        self.vehicle, self.dt, self.shape = vehicle, float(dt), shape
        self.m, self.g, self.J = vehicle.mass, vehicle.gravity, vehicle.inertia

    def step(self, xh, u, y, psi):
        dt, m, s = self.dt, self.m, self.shape
        J = xh.new_tensor(self.J)
        ge3 = xh.new_tensor((0.0, 0.0, self.g))
        p, v, df = xh[:, L.XH_P], xh[:, L.XH_V], xh[:, L.XH_DF]
        R, W, dtau = L.mat(xh[:, L.XH_R]), xh[:, L.XH_W], xh[:, L.XH_DT]
        f, tau = u[:, L.U_F], u[:, L.U_TAU]
        b1, b2, b3, b4, b5, b6 = psi.unbind(-1)
        col = lambda t: t[:, None]  # noqa: E731

        e_p = p + dt * v - y[:, L.Y_P]
        p_n = p + dt * (v - col(b1) * e_p)
        v_n = v + dt * (ge3 - f * R[:, :, 2] / m + df / m - col(b2) * fal(e_p, s.alpha1, s.delta_p))
        df_n = df - dt * m * col(b3) * fal(e_p, s.alpha2, s.delta_p)

        R_bar = R @ exp_so3(dt * W)
        e_R = attitude_error(R_bar, L.mat(y[:, L.Y_R]))
        R_n = R @ exp_so3(dt * (W - col(b4) * e_R))
        W_n = W + dt * ((tau + dtau - torch.cross(W, J * W, dim=-1)) / J - col(b5) * fal(e_R, s.alpha1, s.delta_R))
        dtau_n = dtau - dt * col(b6) * J * fal(e_R, s.alpha2, s.delta_R)
        return torch.cat((p_n, v_n, df_n, R_n.reshape(-1, 9), W_n, dtau_n), dim=-1)
