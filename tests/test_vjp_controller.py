"""Hand-written VJP of the geometric controller against autograd and finite differences."""
from __future__ import annotations

import math

import pytest
import torch

from vjp_check import check_vjp

from metatune_torch import layout as L
from metatune_torch.controller import GeometricController
from metatune_torch.so3 import exp_so3
from metatune_torch.vehicles import VehicleParams

B = 5
DT = torch.float64


def _rot(phi):
    return exp_so3(phi).reshape(-1, 9)


def _yaw_rot(yaw):
    """Rotation about world z (down) by ``yaw`` rad, ``(B,) -> (B,9)``."""
    z = torch.zeros_like(yaw)
    return _rot(torch.stack((z, z, yaw), dim=-1))


def _random(gen, vehicle):
    """Generic point: random estimate, reference and positive gains, all float64."""
    rn = lambda *s: torch.randn(*s, generator=gen, dtype=DT)  # noqa: E731
    xh = torch.cat((rn(B, 3), rn(B, 3), 0.5 * rn(B, 3), _rot(0.8 * rn(B, 3)), rn(B, 3),
                    0.05 * rn(B, 3)), dim=-1)
    yaw = (2 * torch.rand(B, 1, generator=gen, dtype=DT) - 1) * math.pi
    r = torch.cat((rn(B, 3), rn(B, 3), 2 * rn(B, 3), yaw, rn(B, 3), 3 * rn(B, 3),
                   _rot(rn(B, 3))), dim=-1)
    theta = 0.2 + 5 * torch.rand(B, 12, generator=gen, dtype=DT)
    return xh, r, theta


def _hover(xh, r, gen):
    # estimate exactly on the reference at rest, a_d = 0 and no disturbance: F = m g e3,
    # R_d = Rz(ψ) = R̂, so e_p = e_v = e_R = e_Ω = 0; two rows at ψ = 0 make R_d = I exactly
    yaw = r[:, L.R_YAW].clone()
    yaw[:2] = 0.0
    r[:, L.R_YAW] = yaw
    xh[:, L.XH_P] = r[:, L.R_P]
    xh[:, L.XH_V] = 0.0
    r[:, L.R_V] = 0.0
    r[:, L.R_A] = 0.0
    xh[:, L.XH_DF] = 0.0
    xh[:, L.XH_DT] = 0.0
    xh[:, L.XH_W] = 0.0
    r[:, L.R_W] = 0.0
    r[:, L.R_DW] = 0.0
    xh[:, L.XH_R] = _yaw_rot(yaw[:, 0])


def _zero_rate(xh, r, gen):
    # Ω̂ = 0 exactly while the feed-forward rate is not: gyroscopic terms vanish
    xh[:, L.XH_W] = 0.0


def _yaw_pi(xh, r, gen):
    r[:, L.R_YAW] = torch.tensor([math.pi, -math.pi] * (B // 2) + [math.pi] * (B % 2), dtype=DT)[:, None]


def _large_tilt(xh, r, gen):
    # desired thrust tilted 60°..150° from down (rows past 90° ask for inverted flight),
    # along a random horizontal direction kept away from b1c; estimate rotated by ~2.5-3 rad
    tilt = torch.linspace(math.radians(60), math.radians(150), B, dtype=DT)
    az = r[:, 9] + math.pi / 2 + 0.3 * torch.randn(B, generator=gen, dtype=DT)
    n = torch.stack((tilt.sin() * az.cos(), tilt.sin() * az.sin(), tilt.cos()), dim=-1)
    # m = 1: F ≈ m (g e3 − a_d) = 12 n with small k_p, k_v terms from the errors below
    xh[:, L.XH_P] = r[:, L.R_P] + 0.05 * torch.randn(B, 3, generator=gen, dtype=DT)
    xh[:, L.XH_V] = r[:, L.R_V] + 0.05 * torch.randn(B, 3, generator=gen, dtype=DT)
    xh[:, L.XH_DF] = 0.0
    r[:, L.R_A] = torch.tensor((0.0, 0.0, 9.81), dtype=DT) - 12.0 * n
    axis = torch.nn.functional.normalize(torch.randn(B, 3, generator=gen, dtype=DT), dim=-1)
    xh[:, L.XH_R] = _rot(axis * torch.linspace(2.5, 3.1, B, dtype=DT)[:, None])


def _fast_feedforward(xh, r, gen):
    # large Ω_d and Ω̇_d so the R̂ᵀR_d feed-forward terms dominate the torque
    r[:, L.R_W] = 5 * torch.randn(B, 3, generator=gen, dtype=DT)
    r[:, L.R_DW] = 40 * torch.randn(B, 3, generator=gen, dtype=DT)


CASES = {"generic": None, "hover": _hover, "zero_rate": _zero_rate, "yaw_pi": _yaw_pi,
         "large_tilt": _large_tilt, "fast_feedforward": _fast_feedforward}


@pytest.fixture(scope="module")
def ctrl():
    return GeometricController(VehicleParams())


@pytest.mark.parametrize("case", list(CASES))
def test_controller_vjp(ctrl, case):
    gen = torch.Generator().manual_seed(sorted(CASES).index(case) + 1)
    xh, r, theta = _random(gen, ctrl.vehicle)
    if CASES[case] is not None:
        CASES[case](xh, r, gen)
    check_vjp(ctrl.step, lambda xh, r, th, g: ctrl.vjp(xh, r, th, g), [xh, r, theta])


def test_hover_is_at_rest(ctrl):
    """Sanity of the forward map at hover: f = m g, τ = 0, and R_ref gets no gradient."""
    gen = torch.Generator().manual_seed(0)
    xh, r, theta = _random(gen, ctrl.vehicle)
    _hover(xh, r, gen)
    u = ctrl.step(xh, r, theta)
    assert torch.allclose(u[:, 0], torch.full((B,), ctrl.m * ctrl.g, dtype=DT), atol=1e-12)
    assert u[:, 1:].abs().max() < 1e-12
    _, g_r, _ = ctrl.vjp(xh, r, theta, torch.randn(B, 4, generator=gen, dtype=DT))
    assert (g_r[:, L.R_RREF] == 0).all()


def test_vjp_float32_finite(ctrl):
    gen = torch.Generator().manual_seed(7)
    xh, r, theta = (t.float() for t in _random(gen, ctrl.vehicle))
    grads = ctrl.vjp(xh, r, theta, torch.randn(B, 4, generator=gen))
    assert all(g.dtype == torch.float32 and torch.isfinite(g).all() for g in grads)
