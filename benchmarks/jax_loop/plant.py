"""Plant ``f`` for one task: quad-X allocation with saturation, motor lag, rigid body with
drag and damping, measurement delay line (mirrors ``metatune_torch/allocation.py`` and
``metatune_torch/dynamics.py``).

State ``x`` (95,) in ``metatune_torch.layout``'s layout: p, v (world NED, m, m/s), R (body
FRD -> world, row-major), Ω (body, rad/s), the actuated wrench U = (f N, τ N·m), the
delay line (MAX_DELAY slots of (p, R, Ω)) and the per-task parameters PAR (m kg, J kg·m²,
c_v N/(m/s), c_Ω N·m/(rad/s), lag a per step, T_max N per rotor, delay weights). One step::

    T     = mix_quad_x(u, arm, k, T_max)       rotor thrusts in [0, T_max]
    u_a⁺  = lerp(u_a, A T, a)                  first-order motor lag of the allocated wrench
    v⁺    = (v + dt (g e3 − f R e3/m + d_f/m)) / (1 + dt c_v/m),   p⁺ = p + dt v⁺
    Ω⁺    = (Ω + dt (τ + d_τ − Ω × JΩ)/J) / (1 + dt c_Ω/J),        R⁺ = R exp(dt Ω⁺^)
    BUF⁺  = [(p, R, Ω) of x, BUF slots 0..MAX_DELAY−2],              PAR⁺ = PAR

Branches follow torch autograd's conventions so the reverse-mode gradient is the torch
adjoint's: ``clamp`` is written as nested ``where`` (the input keeps the gradient at a tie,
a bound only strictly past it); ``jnp.maximum/minimum`` split ties evenly like
``torch.maximum/minimum``; ``max/min`` reductions share ties equally like ``amax/amin``.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from metatune_torch import layout as L

from .constants import const
from .measurement import measured_part
from .so3 import cross, exp_so3, mm

# roll, pitch and yaw sign of each rotor (PX4 quad-X), as allocation._SX/_SY/_SZ
SX = (-1.0, 1.0, 1.0, -1.0)
SY = (1.0, -1.0, 1.0, -1.0)
SZ = (1.0, 1.0, -1.0, -1.0)
SZ_UP = np.array(SZ) > 0
SPREAD_FLOOR = 1e-12  # N, as allocation._SPREAD_FLOOR


def clamp(x, lo=None, hi=None):
    """``torch.clamp(x, lo, hi)`` with its gradient convention (input keeps it at ties)."""
    if lo is not None:
        x = jnp.where(x < lo, lo, x)
    if hi is not None:
        x = jnp.where(x > hi, hi, x)
    return x


def lerp(a, b, w):
    """``torch.lerp(a, b, w)``: ``a + w (b − a)`` for ``|w| < ½``, else ``b − (b − a)(1 − w)``
    (exact at ``w = 1``)."""
    if isinstance(w, float):
        return a + w * (b - a) if abs(w) < 0.5 else b - (b - a) * (1 - w)
    return jnp.where(jnp.abs(w) < 0.5, a + w * (b - a), b - (b - a) * (1 - w))


def allocation_matrix(arm, k_yaw, like):
    """``A`` (4, 4) with ``[f, τx, τy, τz] = A @ T`` (N, N·m; body FRD)."""
    return const(((1.0,) * 4, tuple(arm * s for s in SX), tuple(arm * s for s in SY),
                  tuple(k_yaw * s for s in SZ)), like)


def mix_quad_x(cmd, arm, k_yaw, t_max):
    """Rotor thrusts (4,) N for the commanded wrench ``cmd`` (4,) = [f N, τ N·m], each in
    ``[0, t_max]``, priority roll/pitch > collective > yaw (``allocation.mix_quad_x``)."""
    sx, sy, sz = (const(s, cmd) for s in (SX, SY, SZ))
    f, tx, ty, tz = cmd[0], cmd[1], cmd[2], cmd[3]
    rp = (tx / (4 * arm)) * sx + (ty / (4 * arm)) * sy
    coll = f / 4
    yaw = tz / (4 * k_yaw)
    # (1) roll/pitch alone must fit: scale its spread down, keep its direction
    spread = rp.max() - rp.min()
    rp = rp * clamp((1 / clamp(spread, lo=SPREAD_FLOOR)) * t_max, hi=1.0)
    # (2) move the collective by the least amount that keeps every rotor in range
    lo, hi = -rp.min(), t_max - rp.max()
    coll = jnp.minimum(jnp.maximum(coll, lo), hi)
    base = coll + rp
    # (3) yaw gets the headroom left
    y_hi = jnp.where(SZ_UP, t_max - base, base).min()
    y_lo = -jnp.where(SZ_UP, base, t_max - base).min()
    yaw = jnp.minimum(jnp.maximum(yaw, y_lo), y_hi)
    return clamp(base + yaw * sz, 0.0, t_max)


def allocated(u, arm, k_yaw, t_max):
    """``A mix_quad_x(u)`` (4,): the wrench [f N, τ N·m] the rotors deliver for the command ``u``."""
    return (allocation_matrix(arm, k_yaw, u) * mix_quad_x(u, arm, k_yaw, t_max)[None, :]).sum(-1)


def plant_step(c, x, u, d):
    """``x⁺ = f(x, u, d)``: ``(95,), (4,), (6,) -> (95,)``; ``u`` the commanded wrench
    [f N, τ N·m body], ``d`` = [d_f N world, d_τ N·m body]; ``c`` a ``LoopConstants``."""
    dt = c.dt
    m, J = x[L.X_MASS][0], x[L.X_INERTIA]
    c_v, c_W, a, t_max = x[L.X_DRAG][0], x[L.X_ANGDAMP][0], x[L.X_LAG][0], x[L.X_TMAX][0]
    u_a = lerp(x[L.X_U], allocated(u, c.arm, c.k_yaw, t_max), a)
    f, tau = u_a[0], u_a[1:]
    v, R, W = x[L.X_V], x[L.X_R].reshape(3, 3), x[L.X_W]
    ge3 = const((0.0, 0.0, c.gravity), x)
    v_n = (v + dt * (ge3 - f * R[:, 2] / m + d[L.D_F] / m)) / (1 + dt * c_v / m)
    p_n = x[L.X_P] + dt * v_n
    W_n = (W + dt * (tau + d[L.D_TAU] - cross(W, J * W)) / J) / (1 + dt * c_W / J)
    R_n = mm(R, exp_so3(dt * W_n))
    buf = jnp.concatenate((measured_part(x), x[L.X_BUF.start:L.X_BUF.stop - L.Y_DIM]))
    return jnp.concatenate((p_n, v_n, R_n.reshape(9), W_n, u_a, buf, x[L.X_PAR]))
