"""SO(3) helpers: hat/vee, a Taylor-safe exponential map, and its transposed Jacobian.

All functions are batched over leading dimensions. ``exp_so3(phi)`` is
Rodrigues' formula ``I + A(θ) φ^ + B(θ) φ^²`` with ``θ = |φ|``,
``A = sin θ / θ`` and ``B = (1 − cos θ) / θ²``; below ``θ² < _SMALL`` both (and their
derivatives in ``θ²``) use their Taylor series so values *and* autograd gradients are
finite at ``φ = 0`` (hover, zero body rate).
"""
from __future__ import annotations

import torch

_SMALL = 1e-2  # θ² threshold: the 5-term series is exact to ~1e-16 there, and float32's
# cancellation in (cos θ − A)/θ² stays out of the range where it would cost digits


def hat(w: torch.Tensor) -> torch.Tensor:
    """``(..., 3) -> (..., 3, 3)`` skew matrix with ``hat(a) @ b = a × b``."""
    z = torch.zeros_like(w[..., 0])
    x, y, zz = w[..., 0], w[..., 1], w[..., 2]
    return torch.stack((z, -zz, y, zz, z, -x, -y, x, z), dim=-1).reshape(*w.shape[:-1], 3, 3)


def vee(M: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`hat` on the skew part convention ``(M32, M13, M21)``."""
    return torch.stack((M[..., 2, 1], M[..., 0, 2], M[..., 1, 0]), dim=-1)


def _coeffs(t2: torch.Tensor):
    """A, B and their derivatives dA/d(θ²), dB/d(θ²), Taylor-safe near θ² = 0."""
    small = t2 < _SMALL
    t2s = torch.where(small, torch.ones_like(t2), t2)  # keeps the unused branch finite
    t = torch.sqrt(t2s)
    s, c = torch.sin(t), torch.cos(t)
    A_big = s / t
    B_big = (1 - c) / t2s
    dA_big = (c - A_big) / (2 * t2s)
    dB_big = (A_big - 2 * B_big) / (2 * t2s)
    A_ser = 1 - t2 / 6 + t2 * t2 / 120 - t2 ** 3 / 5040 + t2 ** 4 / 362880
    B_ser = 0.5 - t2 / 24 + t2 * t2 / 720 - t2 ** 3 / 40320 + t2 ** 4 / 3628800
    dA_ser = -1.0 / 6 + t2 / 60 - t2 * t2 / 1680 + t2 ** 3 / 90720
    dB_ser = -1.0 / 24 + t2 / 360 - t2 * t2 / 13440 + t2 ** 3 / 907200
    pick = lambda a, b: torch.where(small, a, b)  # noqa: E731
    return pick(A_ser, A_big), pick(B_ser, B_big), pick(dA_ser, dA_big), pick(dB_ser, dB_big)


def exp_so3(phi: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``exp(phi^)`` for a rotation vector ``phi`` (rad), ``(..., 3) -> (..., 3, 3)``."""
    t2 = (phi * phi).sum(-1)
    A, B, _, _ = _coeffs(t2)
    K = hat(phi)
    eye = torch.eye(3, dtype=phi.dtype, device=phi.device)
    return eye + A[..., None, None] * K + B[..., None, None] * (K @ K)


def exp_so3_vjp(phi: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """Transposed Jacobian of :func:`exp_so3`: ``dL/dphi`` given ``G = dL/dexp(phi)``, ``(...,3,3)``.

    With ``E = I + A K + B K²`` and ``K = phi^``:
    ``dL/dphi = A vee*(G) + B vee*(G Kᵀ + Kᵀ G) + 2 phi (A' <G, K> + B' <G, K²>)``,
    where ``vee*`` is the adjoint of ``hat`` (``vee*(M) = vee(M − Mᵀ)``).
    """
    t2 = (phi * phi).sum(-1)
    A, B, dA, dB = _coeffs(t2)
    K = hat(phi)
    K2 = K @ K
    Kt = K.transpose(-1, -2)
    hat_adj = lambda M: vee(M - M.transpose(-1, -2))  # noqa: E731  adjoint of hat
    gK = A[..., None, None] * G + B[..., None, None] * (G @ Kt + Kt @ G)
    s = dA * (G * K).sum((-1, -2)) + dB * (G * K2).sum((-1, -2))
    return hat_adj(gK) + 2 * s[..., None] * phi


def attitude_error(R: torch.Tensor, Rd: torch.Tensor) -> torch.Tensor:
    """Lee's attitude error ``e_R = ½ vee(Rdᵀ R − Rᵀ Rd)`` (rad, body frame of ``R``)."""
    M = Rd.transpose(-1, -2) @ R
    return 0.5 * vee(M - M.transpose(-1, -2))


def attitude_error_vjp(R: torch.Tensor, Rd: torch.Tensor, g: torch.Tensor):
    """Transposed Jacobian of :func:`attitude_error` w.r.t. ``(R, Rd)`` given ``g = dL/de_R``."""
    # e = ½ vee(M − Mᵀ) with M = Rdᵀ R; the adjoint of M ↦ vee(M − Mᵀ) is hat, so dL/dM = ½ hat(g)
    gM = 0.5 * hat(g)
    gR = Rd @ gM
    gRd = R @ gM.transpose(-1, -2)
    return gR, gRd
