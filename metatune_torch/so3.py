"""SO(3) helpers: hat/vee, a Taylor-safe exponential map, and its transposed Jacobian.

All functions are batched over leading dimensions. ``exp_so3(phi)`` is
Rodrigues' formula ``I + A(θ) φ^ + B(θ) φ^²`` with ``θ = |φ|``,
``A = sin θ / θ`` and ``B = (1 − cos θ) / θ²``; below ``θ² < _SMALL`` both (and their
derivatives in ``θ²``) use their Taylor series so values *and* autograd gradients are
finite at ``φ = 0`` (hover, zero body rate).
"""
from __future__ import annotations

import functools

import torch

_SMALL = 1e-2  # θ² threshold: the 6-term series is exact to ~1e-22 there, and float32's
# cancellation in (cos θ − A)/θ² stays out of the range where it would cost digits


def hat(w: torch.Tensor) -> torch.Tensor:
    """``(..., 3) -> (..., 3, 3)`` skew matrix with ``hat(a) @ b = a × b``."""
    z = torch.zeros_like(w[..., 0])
    x, y, zz = w[..., 0], w[..., 1], w[..., 2]
    return torch.stack((z, -zz, y, zz, z, -x, -y, x, z), dim=-1).reshape(*w.shape[:-1], 3, 3)


def vee(M: torch.Tensor) -> torch.Tensor:
    """Inverse of :func:`hat` on the skew part convention ``(M32, M13, M21)``."""
    return torch.stack((M[..., 2, 1], M[..., 0, 2], M[..., 1, 0]), dim=-1)


# Taylor coefficients of (A, B, dA/dθ², dB/dθ²) in powers (θ²)⁰..(θ²)⁵; the derivative
# columns are the exact derivatives of the value columns, so the hand VJP and autograd
# through the series agree to round-off. First omitted terms at θ² = _SMALL: ~1e-22.
_SERIES = (
    (1.0, 0.5, -1.0 / 6, -1.0 / 24),
    (-1.0 / 6, -1.0 / 24, 1.0 / 60, 1.0 / 360),
    (1.0 / 120, 1.0 / 720, -1.0 / 1680, -1.0 / 13440),
    (-1.0 / 5040, -1.0 / 40320, 1.0 / 90720, 1.0 / 907200),
    (1.0 / 362880, 1.0 / 3628800, -1.0 / 7983360, -1.0 / 95800320),
    (-1.0 / 39916800, -1.0 / 479001600, 0.0, 0.0),
)


@functools.lru_cache(maxsize=None)
def _series_table_cached(dtype, device):
    # built outside inference mode: a cached inference tensor would later break autograd
    with torch.inference_mode(False):
        return torch.tensor(_SERIES, dtype=dtype, device=device)


def _series_table(dtype, device):
    # eager: cached, so no host-to-device copy per call; torch.compile folds it into a graph
    # constant instead (dynamo does not honour lru_cache and warns about it)
    if torch.compiler.is_compiling():
        return torch.tensor(_SERIES, dtype=dtype, device=device)
    return _series_table_cached(dtype, device)


def _coeffs(t2: torch.Tensor):
    """A, B and their derivatives dA/d(θ²), dB/d(θ²), Taylor-safe near θ² = 0.

    Evaluated as one stacked ``(..., 4)`` tensor (a handful of kernels instead of ~70).
    """
    small = t2 < _SMALL
    t2s = torch.where(small, 1.0, t2)  # keeps the unused branch (and its gradient) finite
    t = torch.sqrt(t2s)
    s, c = torch.sin(t), torch.cos(t)
    A = s / t
    B = (1 - c) / t2s
    big = torch.stack((A, B, (c - A) / (2 * t2s), (A - 2 * B) / (2 * t2s)), dim=-1)
    C = _series_table(t2.dtype, t2.device)
    x = t2.unsqueeze(-1)
    ser = C[-1].expand_as(big)
    for k in range(C.shape[0] - 2, -1, -1):  # Horner over the 6 rows, all 4 series at once
        ser = torch.addcmul(C[k], ser, x)
    return torch.where(small.unsqueeze(-1), ser, big).unbind(-1)


def _exp_parts(phi: torch.Tensor):
    t2 = (phi * phi).sum(-1)
    A, B, dA, dB = _coeffs(t2)
    K = hat(phi)
    return A[..., None, None], B[..., None, None], dA, dB, K, K @ K


def _exp_from_parts(A, B, K, K2):
    return torch.eye(3, dtype=K.dtype, device=K.device) + A * K + B * K2


def _exp_vjp_from_parts(phi, G, A, B, dA, dB, K, K2):
    # Kᵀ = −K, so G Kᵀ + Kᵀ G = −(G K + K G)
    gK = A * G - B * (G @ K + K @ G)
    s = dA * (G * K).sum((-1, -2)) + dB * (G * K2).sum((-1, -2))
    return vee(gK - gK.transpose(-1, -2)) + 2 * s[..., None] * phi


def exp_so3(phi: torch.Tensor) -> torch.Tensor:
    """Rotation matrix ``exp(phi^)`` for a rotation vector ``phi`` (rad), ``(..., 3) -> (..., 3, 3)``."""
    A, B, _, _, K, K2 = _exp_parts(phi)
    return _exp_from_parts(A, B, K, K2)


def exp_so3_vjp(phi: torch.Tensor, G: torch.Tensor) -> torch.Tensor:
    """Transposed Jacobian of :func:`exp_so3`: ``dL/dphi`` (units of L per rad) given ``G = dL/dexp(phi)``, ``(...,3,3)``.

    With ``E = I + A K + B K²`` and ``K = phi^``:
    ``dL/dphi = A vee*(G) + B vee*(G Kᵀ + Kᵀ G) + 2 phi (A' <G, K> + B' <G, K²>)``,
    where ``vee*`` is the adjoint of ``hat`` (``vee*(M) = vee(M − Mᵀ)``) and ``'`` is d/dθ².
    ``G`` is the ambient gradient w.r.t. the 9 matrix entries.
    """
    return _exp_vjp_from_parts(phi, G, *_exp_parts(phi))


def exp_so3_and_vjp(phi: torch.Tensor, G: torch.Tensor):
    """``(exp_so3(phi), exp_so3_vjp(phi, G))`` sharing one evaluation of the coefficients.

    For backward passes where ``G`` does not depend on ``exp(phi)`` (e.g. ``R⁺ = R exp(phi^)``,
    where ``G = Rᵀ dL/dR⁺`` but ``dL/dR = dL/dR⁺ exp(phi^)ᵀ`` needs the matrix too).
    """
    A, B, dA, dB, K, K2 = _exp_parts(phi)
    return _exp_from_parts(A, B, K, K2), _exp_vjp_from_parts(phi, G, A, B, dA, dB, K, K2)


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
