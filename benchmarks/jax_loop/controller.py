"""Controller ``h`` for one task: geometric SE(3) tracking control with PX4-like limits and
the drag feed-forward (mirrors ``metatune_torch/controller.py``).

Gains θ = (k_p, k_v [world, N/m, N/(m/s)], k_R, k_Ω [body, N·m/rad, N·m/(rad/s)]), on the
estimate ``x̂`` and the reference ``r`` (25,) (``metatune_torch.layout``)::

    F0  = k_p∘(p̂ − p_d) + k_v∘(v̂ − v_d) + m (g e3 − a_d) + d̂_f − c_v,ff v_d     (N, world)
    F   = limit(F0):  F_z = max(F0_z, f_min);  F_xy scaled to |F_xy| ≤ F_z tan θ_max;
                      then |F| ≤ f_max                                              (PX4 order)
    R_d = [b1 b2 b3],  b3 = F/|F|,  b2 = b3 × b1c/|b3 × b1c|,  b1 = b2 × b3,  b1c = (cos ψ, sin ψ, 0)
    f   = max(F · R̂ e3, 0)
    τ   = −k_R∘e_R − k_Ω∘(Ω̂ − Ω_c) + Ω̂ × JΩ̂ − J(Ω̂ × Ω_c − R̂ᵀR_d Ω̇_d) − d̂_τ,  Ω_c = R̂ᵀR_d Ω_d
    τ_z = clamp(τ_z, ±τz_max)

``c.limited`` False: the unlimited controller (F = F0 without the drag term, no clamps).
"""
from __future__ import annotations

import jax.numpy as jnp

from metatune_torch import layout as L

from .constants import const
from .plant import clamp
from .so3 import attitude_error, cross, mm, mv


def _norm(v):
    return jnp.sqrt((v * v).sum())


def limit(c, F0):
    """``F = limit(F0)`` (3,) N, the safe-denominator form of ``GeometricController._limit``."""
    F0_xy, F0_z = F0[:2], F0[2]
    F_z = jnp.where(F0_z > c.f_min, F0_z, c.f_min)
    cap = c.tan_tilt * F_z
    n2 = (F0_xy * F0_xy).sum()
    lt = n2 > cap * cap
    nxy = jnp.sqrt(jnp.where(lt, n2, 1.0))
    sh = jnp.where(lt, cap / nxy, 1.0)
    F1 = jnp.concatenate((sh * F0_xy, F_z[None]))
    n1 = _norm(F1)
    return jnp.where(n1 > c.f_max, c.f_max / n1, 1.0) * F1


def control(c, xh, r, theta):
    """``u = h(x̂, r; θ)`` = (f N, τ N·m body FRD): ``(28,), (25,), (12,) -> (4,)``."""
    m = c.mass
    J = const(c.inertia, xh)
    ge3 = const((0.0, 0.0, c.gravity), xh)
    R = xh[L.XH_R].reshape(3, 3)
    W = xh[L.XH_W]
    kp, kv, kR, kW = theta[L.G_KP], theta[L.G_KV], theta[L.G_KR], theta[L.G_KW]
    yaw = r[L.R_YAW][0]

    F = kp * (xh[L.XH_P] - r[L.R_P]) + kv * (xh[L.XH_V] - r[L.R_V]) + m * (ge3 - r[L.R_A]) + xh[L.XH_DF]
    if c.limited:
        if c.c_v_ff:
            F = F - c.c_v_ff * r[L.R_V]
        F = limit(c, F)
    b3 = F / _norm(F)
    b1c = jnp.stack((jnp.cos(yaw), jnp.sin(yaw), jnp.zeros_like(yaw)))
    cc = cross(b3, b1c)
    b2 = cc / _norm(cc)
    b1 = cross(b2, b3)
    Rd = jnp.stack((b1, b2, b3), axis=-1)

    e_R = attitude_error(R, Rd)
    RtRd = mm(R.T, Rd)
    W_c, dW_c = mv(RtRd, r[L.R_W]), mv(RtRd, r[L.R_DW])
    f = (F * R[:, 2]).sum()
    tau = (-kR * e_R - kW * (W - W_c) + cross(W, J * W)
           - J * (cross(W, W_c) - dW_c) - xh[L.XH_DT])
    if c.limited:
        f = jnp.where(f > 0, f, 0.0)
        tau = jnp.concatenate((tau[:2], clamp(tau[2:], -c.tau_z_max, c.tau_z_max)))
    return jnp.concatenate((f[None], tau))
