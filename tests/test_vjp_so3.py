"""Hand-written VJPs of ``so3.exp_so3`` and ``so3.attitude_error`` (float64).

Every case is compared with autograd; finite differences (``gradcheck``, the slow part)
run once per function on a batch whose rows are the special cases side by side.
"""
import math

import pytest
import torch
from vjp_check import check_vjp

from metatune_torch import so3
from metatune_torch.so3 import (_SMALL, attitude_error, attitude_error_vjp, exp_so3, exp_so3_and_vjp,
                                exp_so3_vjp, hat)

B = 5
DT = torch.float64
THETA_SMALL = math.sqrt(_SMALL)  # |phi| where exp_so3 switches from series to closed form


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


def _dirs(n, gen):
    v = torch.randn(n, 3, generator=gen, dtype=DT)
    return v / v.norm(dim=-1, keepdim=True)


def _phi(kind, gen):
    if kind == "random":
        return 1.5 * torch.randn(B, 3, generator=gen, dtype=DT)
    if kind == "zero":
        return torch.zeros(B, 3, dtype=DT)
    if kind == "tiny":
        return 1e-8 * _dirs(B, gen)
    if kind == "below_threshold":
        return THETA_SMALL * (1 - 1e-6) * _dirs(B, gen)
    if kind == "above_threshold":
        return THETA_SMALL * (1 + 1e-6) * _dirs(B, gen)
    if kind in ("yaw_pi", "yaw_minus_pi"):
        s = 1.0 if kind == "yaw_pi" else -1.0
        return torch.tensor([[0.0, 0.0, s * math.pi]], dtype=DT).expand(B, 3).clone()
    if kind == "mixed":  # one batch straddling both branches and phi = 0
        t = torch.tensor([0.0, 1e-8, THETA_SMALL * (1 - 1e-6), THETA_SMALL * (1 + 1e-6), 2.0], dtype=DT)
        return t[:, None] * _dirs(B, gen)
    raise ValueError(kind)


PHI_KINDS = ["random", "zero", "tiny", "below_threshold", "above_threshold", "yaw_pi", "yaw_minus_pi", "mixed"]


def _exp_vjp(p, g):
    return (exp_so3_vjp(p, g),)


@pytest.mark.parametrize("kind", PHI_KINDS)
def test_exp_so3_vjp(kind):
    check_vjp(exp_so3, _exp_vjp, [_phi(kind, _gen())], gradcheck=(kind == "mixed"))


@pytest.mark.parametrize("kind", PHI_KINDS)
def test_exp_so3_and_vjp(kind):
    phi, G = _phi(kind, _gen()), torch.randn(B, 3, 3, generator=_gen(1), dtype=DT)
    E, g = exp_so3_and_vjp(phi, G)
    assert torch.equal(E, exp_so3(phi)) and torch.equal(g, exp_so3_vjp(phi, G))


@pytest.mark.parametrize("kind", PHI_KINDS)
def test_exp_so3_value_and_autograd_finite(kind):
    # Taylor-safe: values match the matrix exponential on both sides of the switch, and
    # autograd through the forward (not just the hand VJP) stays finite at phi = 0
    phi = _phi(kind, _gen()).requires_grad_(True)
    E = exp_so3(phi)
    assert torch.allclose(E, torch.linalg.matrix_exp(hat(phi.detach())), rtol=0, atol=1e-14)
    (g,) = torch.autograd.grad(E.sum(), phi)
    assert torch.isfinite(g).all()


def test_exp_so3_vjp_leading_dims():
    gen = _gen(1)
    phi = torch.cat((_phi("random", gen), _phi("mixed", gen)))[: 2 * 4].reshape(2, 4, 3)
    check_vjp(exp_so3, _exp_vjp, [phi], gradcheck=False)


def _attitudes(kind, gen):
    R = exp_so3(_phi("random", gen))
    if kind == "random":
        return R, exp_so3(_phi("random", gen))
    if kind == "equal":  # e_R = 0
        return R, R.clone()
    if kind == "identity":
        eye = torch.eye(3, dtype=DT).expand(B, 3, 3).clone()
        return eye, eye.clone()
    if kind in ("yaw_pi", "yaw_minus_pi"):  # R and Rd differ by ±π about z
        return R, R @ exp_so3(_phi(kind, gen))
    if kind == "tiny":
        return R, R @ exp_so3(_phi("tiny", gen))
    raise ValueError(kind)


ATT_KINDS = ["random", "equal", "identity", "yaw_pi", "yaw_minus_pi", "tiny"]


@pytest.mark.parametrize("kind", ATT_KINDS)
def test_attitude_error_vjp(kind):
    R, Rd = _attitudes(kind, _gen())
    check_vjp(attitude_error, attitude_error_vjp, [R, Rd], gradcheck=False)


def test_attitude_error_vjp_finite_differences():
    pairs = [_attitudes(k, _gen()) for k in ATT_KINDS[1:]]  # 5 special cases, one row each
    R = torch.cat([r[i : i + 1] for i, (r, _) in enumerate(pairs)])
    Rd = torch.cat([rd[i : i + 1] for i, (_, rd) in enumerate(pairs)])
    check_vjp(attitude_error, attitude_error_vjp, [R, Rd])


def test_exp_so3_autograd_after_inference_mode():
    # the series table is cached; one first built under inference_mode must not poison autograd
    so3._series_table_cached.cache_clear()
    with torch.inference_mode():
        exp_so3(torch.zeros(B, 3, dtype=DT))
    phi = _phi("mixed", _gen()).requires_grad_(True)
    (g,) = torch.autograd.grad(exp_so3(phi).sum(), phi)
    assert torch.isfinite(g).all()
