"""Hand-written ``QuadrotorDynamics.vjp`` (float64).

Every case is compared with autograd; finite differences (``gradcheck``, the slow part)
run on one batch whose rows are the special cases side by side.
"""
import math

import pytest
import torch
from vjp_check import check_vjp

from metatune_torch import layout as L
from metatune_torch.dynamics import QuadrotorDynamics
from metatune_torch.so3 import _SMALL, exp_so3
from metatune_torch.vehicles import SIH_QUADX, VehicleParams

B = 5
DT = torch.float64
STEP_DT = 0.02  # s
THETA_SMALL = math.sqrt(_SMALL)  # |dt Ω⁺| where exp_so3 switches branch
# distinct principal inertias so every term of Ω × JΩ is exercised
ASYM = VehicleParams(name="asym", mass=1.3, inertia=(0.021, 0.034, 0.052))


def _dirs(gen):
    v = torch.randn(B, 3, generator=gen, dtype=DT)
    return v / v.norm(dim=-1, keepdim=True)


def _torque_holding(W, dtau, J):
    """Body torque (N·m) that makes Ω⁺ = Ω exactly in the model, given d_τ."""
    return torch.cross(W, J * W, dim=-1) - dtau


def _case(kind, veh, gen):
    m, g = veh.mass, veh.gravity
    J = torch.tensor(veh.inertia, dtype=DT)
    p = torch.randn(B, 3, generator=gen, dtype=DT)
    v = torch.randn(B, 3, generator=gen, dtype=DT)
    R = exp_so3(1.5 * torch.randn(B, 3, generator=gen, dtype=DT))
    W = 2.0 * torch.randn(B, 3, generator=gen, dtype=DT)
    f = m * g + torch.randn(B, 1, generator=gen, dtype=DT)
    tau = 0.1 * torch.randn(B, 3, generator=gen, dtype=DT)
    d = torch.randn(B, 6, generator=gen, dtype=DT) * torch.tensor([1.0] * 3 + [0.05] * 3, dtype=DT)
    target = None  # wanted |dt Ω⁺|, reached by choosing Ω ∥ Ω⁺ and the holding torque
    if kind == "random":
        pass
    elif kind == "zero_rate":  # Ω = 0 exactly, Ω⁺ ≠ 0
        W = torch.zeros(B, 3, dtype=DT)
    elif kind == "zero_rate_and_step":  # Ω = Ω⁺ = 0 exactly: exp_so3 at phi = 0
        W = torch.zeros(B, 3, dtype=DT)
        tau = torch.zeros(B, 3, dtype=DT)
        d[:, L.D_TAU] = 0.0
    elif kind == "hover":  # R = I, v = 0, f = m g, no rate, torque or disturbance
        R = torch.eye(3, dtype=DT).expand(B, 3, 3).clone()
        v, W, tau, d = torch.zeros(B, 3, dtype=DT), torch.zeros(B, 3, dtype=DT), torch.zeros(B, 3, dtype=DT), torch.zeros(B, 6, dtype=DT)
        f = torch.full((B, 1), m * g, dtype=DT)
    elif kind in ("yaw_pi", "yaw_minus_pi"):
        s = 1.0 if kind == "yaw_pi" else -1.0
        R = exp_so3(torch.tensor([0.0, 0.0, s * math.pi], dtype=DT)).expand(B, 3, 3).clone()
    elif kind == "tiny_step":
        target = 1e-8
    elif kind == "below_threshold":
        target = THETA_SMALL * (1 - 1e-6)
    elif kind == "above_threshold":
        target = THETA_SMALL * (1 + 1e-6)
    else:
        raise ValueError(kind)
    if target is not None:
        W = (target / STEP_DT) * _dirs(gen)
        tau = _torque_holding(W, d[:, L.D_TAU], J)
    u = torch.cat((f, tau), dim=-1)
    # the actuated wrench state: equal to the command where a case needs the command to
    # reach the body exactly (targets above); off it in the random case, so the lag is exercised
    u_a = u + 0.3 * torch.randn(B, 4, generator=gen, dtype=DT) if kind == "random" else u.clone()
    x = torch.cat((p, v, R.reshape(B, 9), W, u_a), dim=-1)
    return x, u, d, target


KINDS = ["random", "zero_rate", "zero_rate_and_step", "hover", "yaw_pi", "yaw_minus_pi",
         "tiny_step", "below_threshold", "above_threshold"]


@pytest.mark.parametrize("veh", [SIH_QUADX, ASYM], ids=lambda v: v.name)
@pytest.mark.parametrize("kind", KINDS)
def test_dynamics_vjp(kind, veh):
    dyn = QuadrotorDynamics(veh, STEP_DT)
    x, u, d, target = _case(kind, veh, torch.Generator().manual_seed(0))
    if target is not None:  # the case really sits on the intended side of the series switch
        t2 = ((STEP_DT * dyn.step(x, u, d)[:, L.X_W]) ** 2).sum(-1)
        # (rtol: τ is built to cancel Ω × JΩ + d_τ, which leaves ~1e-17 rad/s of round-off)
        assert torch.allclose(t2.sqrt(), torch.full_like(t2, target), rtol=1e-6, atol=0)
        if kind == "below_threshold":
            assert (t2 < _SMALL).all()
        if kind == "above_threshold":
            assert (t2 >= _SMALL).all()
    check_vjp(dyn.step, dyn.vjp, [x, u, d], gradcheck=False)


FD_KINDS = ["hover", "zero_rate_and_step", "yaw_minus_pi", "below_threshold", "above_threshold"]


def test_dynamics_vjp_finite_differences():
    dyn = QuadrotorDynamics(ASYM, STEP_DT)
    cases = [_case(k, ASYM, torch.Generator().manual_seed(0)) for k in FD_KINDS]
    x, u, d = (torch.cat([c[j][i : i + 1] for i, c in enumerate(cases)]) for j in range(3))
    check_vjp(dyn.step, dyn.vjp, [x, u, d])
