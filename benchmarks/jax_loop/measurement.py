"""Measurement ``g`` for one task: delayed (p, R, Ω) with additive sensor noise (mirrors
``metatune_torch/measurement.py``).

    z = Σ_i w_i · (measured part i steps ago),   i = 0..MAX_DELAY (w: the state's delay weights)
    y = [z_p + n_p,  mat(z_R) exp(n_R^),  z_Ω + n_Ω]                 (15,)

``n`` (9,): n_p m, n_R rad (rotation vector), n_Ω rad/s. The blended attitude of fractional
weights is used as it is (not re-orthonormalised), as in torch.
"""
from __future__ import annotations

import jax.numpy as jnp

from metatune_torch import layout as L

from .so3 import exp_so3, mm


def measured_part(x):
    """``(p, R, Ω)`` of a state (≥18,) in ``y``'s layout, (15,)."""
    return jnp.concatenate((x[L.X_P], x[L.X_R], x[L.X_W]))


def delayed_part(x):
    """``z = Σ_i w_i entry_i`` over the measured part now and the MAX_DELAY delay-line slots."""
    entries = jnp.concatenate((measured_part(x)[None], x[L.X_BUF].reshape(L.MAX_DELAY, L.Y_DIM)))
    return (x[L.X_DELAY_W][:, None] * entries).sum(0)


def measure(x, n):
    """``y = g(x, n)``: ``(95,), (9,) -> (15,)``."""
    z = delayed_part(x)
    R_m = mm(z[L.Y_R].reshape(3, 3), exp_so3(n[L.N_R]))
    return jnp.concatenate((z[L.Y_P] + n[L.N_P], R_m.reshape(9), z[L.Y_W] + n[L.N_W]))
