"""SO(3) helpers for one task (mirrors ``metatune_torch/so3.py``).

Rotations are ``(3, 3)`` arrays mapping body to world coordinates; rotation vectors ``(3,)``
in rad. ``exp_so3`` is Rodrigues' ``I + A(θ) φ^ + B(θ) φ^²`` with ``A = sin θ/θ``,
``B = (1 − cos θ)/θ²``; below ``θ² < SMALL`` both come from their 6-term Taylor series in
θ² (Horner), so values and reverse-mode gradients are finite at ``φ = 0``. Same threshold
and coefficients as torch (its table's derivative columns are what JAX's autodiff of the
series gives, so they are not needed here).

3×3 products are written as unrolled multiply-adds (:func:`mm`), summed in the naive
order as the torch compiled engine's unrolled products are; on XLA:CPU this measured the
same as ``@`` (a batched ``dot``) at B = 64, float32 (within this shared machine's noise).
"""
from __future__ import annotations

import math

import jax.numpy as jnp

SMALL = 1e-2  # θ², as metatune_torch.so3._SMALL


def _series():
    """Taylor coefficients of A and B in powers (θ²)^0..(θ²)^5, each one correctly rounded
    fraction (the same doubles as torch's table)."""
    A = tuple((-1) ** k / math.factorial(2 * k + 1) for k in range(6))
    B = tuple((-1) ** k / math.factorial(2 * k + 2) for k in range(6))
    return A, B


SERIES_A, SERIES_B = _series()


def cross(a, b):
    """``a × b`` for (3,) vectors."""
    return jnp.stack((a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]))


def hat(w):
    """``(3,) -> (3, 3)`` skew matrix with ``hat(a) @ b = a × b``."""
    z = jnp.zeros_like(w[0])
    return jnp.stack((z, -w[2], w[1], w[2], z, -w[0], -w[1], w[0], z)).reshape(3, 3)


def vee(M):
    """Inverse of :func:`hat`: ``(M32, M13, M21)``."""
    return jnp.stack((M[2, 1], M[0, 2], M[1, 0]))


def mm(a, b):
    """``a @ b`` for small matrices ``(n, k) @ (k, m)`` as ``Σ_i a[:, i] b[i, :]``."""
    out = a[:, 0:1] * b[0:1, :]
    for i in range(1, a.shape[-1]):
        out = out + a[:, i:i + 1] * b[i:i + 1, :]
    return out


def mv(a, v):
    """``a @ v`` for a small matrix ``(n, k)`` and a vector ``(k,)``."""
    return mm(a, v[:, None])[:, 0]


def _coeffs(t2):
    """``A(θ²), B(θ²)``, Taylor series below ``SMALL`` (the unused branch kept finite)."""
    small = t2 < SMALL
    t2s = jnp.where(small, 1.0, t2)
    t = jnp.sqrt(t2s)
    A_big, B_big = jnp.sin(t) / t, (1 - jnp.cos(t)) / t2s
    A_ser, B_ser = SERIES_A[-1], SERIES_B[-1]
    for k in range(len(SERIES_A) - 2, -1, -1):
        A_ser = SERIES_A[k] + A_ser * t2
        B_ser = SERIES_B[k] + B_ser * t2
    return jnp.where(small, A_ser, A_big), jnp.where(small, B_ser, B_big)


def exp_so3(phi):
    """``exp(phi^)`` (3, 3) for a rotation vector ``phi`` (3,) in rad."""
    A, B = _coeffs((phi * phi).sum())
    K = hat(phi)
    return jnp.eye(3, dtype=phi.dtype) + A * K + B * mm(K, K)


def attitude_error(R, Rd):
    """Lee's ``e_R = ½ vee(Rdᵀ R − Rᵀ Rd)`` (rad, body frame of ``R``)."""
    M = mm(Rd.T, R)
    return 0.5 * vee(M - M.T)
