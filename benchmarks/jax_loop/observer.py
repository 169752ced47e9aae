"""Observer ``o`` for one task: the nonlinear extended state observer on SE(3) (mirrors
``metatune_torch/observer.py``).

Estimate ``x̂`` (28,) = (p̂, v̂, d̂_f [world, m, m/s, N], R̂, Ω̂, d̂_τ [body, rad/s, N·m], û
[f N, τ N·m]); gains ψ = (β1..β6). Nominal model: the vehicle's m, J, drag c_v, damping c_Ω
and motor lag a_n (``LoopConstants``), and with ``c.eso_saturation`` the nominal rotors'
allocation and saturation (T_max = ``c.t_max``). Predict, then correct with ``y⁺``::

    u_s = A mix(u, T_max)  (u itself without eso_saturation)
    û⁺  = lerp(û, u_s, a_n),  (f̂, τ̂) = û⁺
    e_p = p̂ + dt v̂ − p_m,   e_R = ½ vee(R_mᵀ R̄ − R̄ᵀ R_m),  R̄ = R̂ exp(dt Ω̂^)
    p̂⁺  = p̂ + dt (v̂ − β1 e_p)
    v̂⁺  = v̂ + dt (g e3 + (d̂_f − f̂ R̂ e3 − c_v v̂)/m − β2 fal(e_p, α1))
    d̂_f⁺ = d̂_f − dt m β3 fal(e_p, α2)
    R̂⁺  = R̂ exp(dt (Ω̂ − β4 e_R)^)
    Ω̂⁺  = Ω̂ + dt ((τ̂ + d̂_τ − Ω̂ × JΩ̂ − c_Ω Ω̂)/J − β5 fal(e_R, α1))
    d̂_τ⁺ = d̂_τ − dt β6 J fal(e_R, α2)

with ``fal(e, α) = e (1 + (e/δ)²)^((α−1)/2)`` (δ = δ_p for e_p, δ_R for e_R).
"""
from __future__ import annotations

import jax.numpy as jnp

from metatune_torch import layout as L

from .constants import const
from .plant import allocated, lerp
from .so3 import attitude_error, cross, exp_so3, mm


def observer_step(c, xh, u, y, psi):
    """``x̂⁺ = o(x̂, u, y⁺; ψ)``: ``(28,), (4,), (15,), (6,) -> (28,)``; ``c`` a ``LoopConstants``."""
    dt, m = c.dt, c.mass
    J = const(c.inertia, xh)
    ge3 = const((0.0, 0.0, c.gravity), xh)
    delta = const((c.delta_p,) * 3 + (c.delta_R,) * 3, xh)
    p, v, df = xh[L.XH_P], xh[L.XH_V], xh[L.XH_DF]
    R, W, dtau = xh[L.XH_R].reshape(3, 3), xh[L.XH_W], xh[L.XH_DT]
    u_s = allocated(u, c.arm, c.k_yaw, c.t_max) if c.eso_saturation else u
    uh_n = lerp(xh[L.XH_U], u_s, c.a_n)
    f, tau = uh_n[0], uh_n[1:]
    R_m = y[L.Y_R].reshape(3, 3)
    b1, b2, b3, b4, b5, b6 = (psi[i] for i in range(6))

    e_p = p + dt * v - y[L.Y_P]
    R_bar = mm(R, exp_so3(dt * W))
    e_R = attitude_error(R_bar, R_m)
    e = jnp.concatenate((e_p, e_R))
    q = (e / delta) ** 2
    fal1 = e * (1 + q) ** (0.5 * (c.alpha1 - 1))
    fal2 = e * (1 + q) ** (0.5 * (c.alpha2 - 1))
    p_n = p + dt * (v - b1 * e_p)
    v_n = v + dt * (ge3 + (df - f * R[:, 2] - c.drag * v) / m - b2 * fal1[:3])
    df_n = df - dt * m * b3 * fal2[:3]
    R_n = mm(R, exp_so3(dt * (W - b4 * e_R)))
    W_n = W + dt * ((tau + dtau - cross(W, J * W) - c.angular_damping * W) / J - b5 * fal1[3:])
    dtau_n = dtau - dt * b6 * J * fal2[3:]
    return jnp.concatenate((p_n, v_n, df_n, R_n.reshape(9), W_n, dtau_n, uh_n))
