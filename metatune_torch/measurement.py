"""Measurement ``g``: delayed position, attitude and body rate with additive sensor noise.

The sensors see the measured part of the body state, ``z = (p, R, Ω)`` in ``y``'s layout
(:func:`measured_part`). The training plant's state carries a delay line of the last
``L.MAX_DELAY`` such parts and per-task delay weights ``w = x[L.X_DELAY_W]``
(``layout.py``); the measurement reads::

    z = w_0 · measured_part(x) + Σ_{i=1..MAX_DELAY} w_i · BUF slot (i−1)   (state i steps ago)
    y = [z_p + n_p,  mat(z_R) exp(n_R^),  z_Ω + n_Ω]

An integer latency of ``k`` control steps is the one-hot ``w = e_k``: ``z`` is then exactly
the measured part of the state ``k`` steps ago. Fractional weights blend the entries
linearly (a smooth interpolation between latencies for gradients w.r.t. ``w``); the blended
attitude is a weighted sum of rotation matrices, *not* a rotation, and is used as it is.

The noise sequence is part of the task (fixed per seed), so ``g`` is deterministic given
``(x, n)``. A bare rigid-body state ``(B, 18)`` (the evaluation plant's, which delays its
own states) is measured without a delay line: :func:`measure_state`.
"""
from __future__ import annotations

import torch

from . import layout as L
from .so3 import exp_so3, exp_so3_and_vjp


def measured_part(x: torch.Tensor) -> torch.Tensor:
    """``(p, R, Ω)`` of a state ``x`` (B, ≥18) in ``y``'s layout, ``-> (B, 15)`` (no noise, no delay).

    What one delay-line slot holds; the one copy of this map (``dynamics`` uses it too).
    """
    return torch.cat((x[:, L.X_P], x[:, L.X_R], x[:, L.X_W]), dim=-1)


def measured_part_vjp(x: torch.Tensor, g_z: torch.Tensor) -> torch.Tensor:
    """Transposed Jacobian of :func:`measured_part`: ``dL/dx`` (B, x.shape[1]) given ``g_z`` (B,15).

    A scatter into p, R and Ω; every other entry of ``x`` gets zero.
    """
    gx = x.new_zeros(x.shape)
    gx[:, L.X_P], gx[:, L.X_R], gx[:, L.X_W] = g_z[:, L.Y_P], g_z[:, L.Y_R], g_z[:, L.Y_W]
    return gx


def add_noise(z: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """``y = [z_p + n_p, mat(z_R) exp(n_R^), z_Ω + n_Ω]``: ``(B,15), (B,9) -> (B,15)``."""
    R_m = L.mat(z[:, L.Y_R]) @ exp_so3(n[:, L.N_R])
    return torch.cat((z[:, L.Y_P] + n[:, L.N_P], R_m.reshape(-1, 9), z[:, L.Y_W] + n[:, L.N_W]), dim=-1)


def add_noise_vjp(z: torch.Tensor, n: torch.Tensor, g_out: torch.Tensor):
    """Transposed Jacobian of :func:`add_noise`: ``(gz (B,15), gn (B,9))`` given ``g_out = dL/dy``.

    ``dL/dz_R`` is w.r.t. the 9 raw matrix entries, ``dL/dn_R`` w.r.t. the rotation vector (rad).
    """
    Rz, n_R = L.mat(z[:, L.Y_R]), n[:, L.N_R]
    gp, gRm, gW = g_out[:, L.Y_P], L.mat(g_out[:, L.Y_R]), g_out[:, L.Y_W]
    # R_m = Rz E with E = exp(n_R^): dL/dRz = G Eᵀ, dL/dE = Rzᵀ G
    E, gnR = exp_so3_and_vjp(n_R, Rz.transpose(-1, -2) @ gRm)
    gRz = gRm @ E.transpose(-1, -2)
    return torch.cat((gp, gRz.reshape(-1, 9), gW), dim=-1), torch.cat((gp, gnR, gW), dim=-1)


def _delay_entries(x: torch.Tensor) -> torch.Tensor:
    """``(B, MAX_DELAY+1, 15)``: the measured part now, then the delay-line slots (1..MAX_DELAY steps old)."""
    return torch.cat((measured_part(x)[:, None], x[:, L.X_BUF].reshape(-1, L.MAX_DELAY, L.Y_DIM)), dim=1)


def delayed_part(x: torch.Tensor) -> torch.Tensor:
    """``z = Σ_i w_i (measured part i steps ago)`` of a plant state ``x`` (B,108) ``-> (B,15)``."""
    return (x[:, L.X_DELAY_W, None] * _delay_entries(x)).sum(1)


def delayed_part_vjp(x: torch.Tensor, g_z: torch.Tensor) -> torch.Tensor:
    """Transposed Jacobian of :func:`delayed_part`: ``dL/dx`` (B,108) given ``g_z`` (B,15),
    including the delay line (slot i−1 gets ``w_i g_z``) and the weights (``<g_z, entry_i>``)."""
    w = x[:, L.X_DELAY_W]
    g_w = (_delay_entries(x) * g_z[:, None]).sum(-1)
    gx = measured_part_vjp(x, w[:, :1] * g_z)
    gx[:, L.X_BUF] = (w[:, 1:, None] * g_z[:, None]).reshape(-1, L.MAX_DELAY * L.Y_DIM)
    gx[:, L.X_DELAY_W] = g_w
    return gx


def measure_state(x: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
    """Measurement of the state ``x`` itself, no delay line: ``(B, ≥18), (B,9) -> (B,15)``.

    What the evaluation plant uses (it reads its own delayed state first)."""
    return add_noise(measured_part(x), n)


class NoisyMeasurement:
    """Measurement role: ``step(x, n) -> y``, ``(B,108), (B,9) -> (B,15)``.

    ``x`` may also be a bare rigid-body state ``(B,18)``: then it is measured as it is
    (:func:`measure_state`, no delay line).
    """

    @staticmethod
    def _delayed(x: torch.Tensor) -> bool:
        if x.shape[-1] == L.X_DIM:
            return True
        if x.shape[-1] == L.X_BODY_DIM:
            return False
        raise ValueError(f"measurement: x must have {L.X_DIM} (plant state) or {L.X_BODY_DIM} (rigid body) "
                         f"entries, got shape {tuple(x.shape)}")

    def step(self, x: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        return add_noise(delayed_part(x) if self._delayed(x) else measured_part(x), n)

    def vjp(self, x: torch.Tensor, n: torch.Tensor, g_out: torch.Tensor):
        """Transposed Jacobian of :meth:`step`: ``(gx, gn)`` given ``g_out = dL/dy``.

        Shapes ``(B,108), (B,9), (B,15) -> (B,108), (B,9)`` (or ``(B,18)`` for a bare rigid
        body), in the layouts of ``x`` and ``n`` (``layout.py``); ``dL/dR`` is w.r.t. the 9 raw
        matrix entries, ``dL/dn_R`` w.r.t. the rotation vector (rad). The velocity, the
        actuated wrench and the physical parameters are not measured (zero gradient); the
        delay line and the delay weights are.
        """
        delayed = self._delayed(x)
        z = delayed_part(x) if delayed else measured_part(x)
        gz, gn = add_noise_vjp(z, n, g_out)
        return (delayed_part_vjp(x, gz) if delayed else measured_part_vjp(x, gz)), gn
