"""Per-step loss ``ℓ`` for one task and the crash flag (mirrors ``metatune_torch/loss.py``
and ``CrashCriteria.flags`` of ``metatune_torch/closed_loop.py``).

    ℓ = Σ w_x e_x² + Σ w_xh e_x̂² + λ_u |(f − m_n g, τ)|²

* ``e_x`` (12): p − p_d, v − v_d (world), ½ vee(R_refᵀR − RᵀR_ref) (rad), Ω − Ω_d (body);
* ``e_x̂`` (18): p̂ − p, v̂ − v, d̂_f − d*_f (N), ½ vee(RᵀR̂ − R̂ᵀR), Ω̂ − Ω, d̂_τ − d*_τ (N·m),
  with the lumped disturbances the ESO sees (true plant from PAR vs the nominal model)::

      d*_f = (m_n/m)(d_f − c_v v) + c_v,n v + (1 − m_n/m) f_a R e3
      d*_τ = (J_n/J)∘(τ_a + d_τ − Ω × JΩ − c_Ω Ω) − (τ_a − Ω × J_nΩ − c_Ω,n Ω)
"""
from __future__ import annotations

import jax.numpy as jnp

from metatune_torch import layout as L

from .constants import const
from .so3 import attitude_error, cross


def lumped(c, x, d):
    """``(d*_f (3,) N world, d*_τ (3,) N·m body)`` of the state ``x`` (95,) and wind ``d`` (6,)."""
    J_n = const(c.inertia, x)
    m, J = x[L.X_MASS][0], x[L.X_INERTIA]
    cv, cw = x[L.X_DRAG][0], x[L.X_ANGDAMP][0]
    v, W, b3 = x[L.X_V], x[L.X_W], x[L.X_R].reshape(3, 3)[:, 2]
    f_a, tau_a = x[L.X_U][0], x[L.X_U][1:]
    rho, kap = c.mass / m, J_n / J
    q = tau_a + d[L.D_TAU] - cross(W, J * W) - cw * W
    d_f = rho * (d[L.D_F] - cv * v) + c.drag * v + (1 - rho) * f_a * b3
    d_t = kap * q - (tau_a - cross(W, J_n * W) - c.angular_damping * W)
    return d_f, d_t


def step_loss(c, x, xh, u, r, d):
    """``ℓ(x, x̂, u, r, d)`` (scalar): ``(95,), (28,), (4,), (25,), (6,)``."""
    R, Rh, R_ref = x[L.X_R].reshape(3, 3), xh[L.XH_R].reshape(3, 3), r[L.R_RREF].reshape(3, 3)
    e_x = jnp.concatenate((x[L.X_P] - r[L.R_P], x[L.X_V] - r[L.R_V], attitude_error(R, R_ref),
                           x[L.X_W] - r[L.R_W]))
    d_f, d_t = lumped(c, x, d)
    e_xh = jnp.concatenate((xh[L.XH_P] - x[L.X_P], xh[L.XH_V] - x[L.X_V], xh[L.XH_DF] - d_f,
                            attitude_error(Rh, R), xh[L.XH_W] - x[L.X_W], xh[L.XH_DT] - d_t))
    e_u = jnp.concatenate(((u[0] - c.hover)[None], u[1:]))
    return ((const(c.w_x, x) * e_x * e_x).sum() + (const(c.w_xh, x) * e_xh * e_xh).sum()
            + c.lambda_u * (e_u * e_u).sum())


def crash_flag(c, x, p_ref):
    """Whether the state ``x`` counts as diverged against the reference position ``p_ref``
    (3,): non-finite, tilt beyond the limit (R[2,2] = e3·Re3 below its cosine), or position
    error beyond ``max_pos_error`` m."""
    err = x[L.X_P] - p_ref
    return (~jnp.isfinite(x).all()) | (x[14] < c.cos_tilt_min) | (jnp.sqrt((err * err).sum()) > c.max_pos_error)
