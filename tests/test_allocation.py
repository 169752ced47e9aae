"""Rotor allocation (allocation.py): its hand-written VJP in every regime, its priority rule,
and that the training model allocates exactly as the evaluation plant does."""
from __future__ import annotations

import pytest
import torch
from vjp_check import check_vjp

from metatune_torch import allocation
from metatune_torch import layout as L
from metatune_torch.allocation import allocation_matrix, mix_quad_x, mix_quad_x_vjp
from metatune_torch.dynamics import QuadrotorDynamics, fill_delay_line
from metatune_torch.evaluation import plant as eval_plant
from metatune_torch.evaluation.plant import EvalPlant, PlantParams
from metatune_torch.vehicles import SIH_QUADX as V

F64 = torch.float64
ARM, K = V.arm, V.max_rotor_torque / V.max_rotor_thrust
TMAX = V.max_rotor_thrust
A = allocation_matrix(ARM, K)


def _commands(regime, B, gen):
    """Commands (B,4) that put the mixer in one regime (checked by the caller)."""
    r = lambda *s: torch.randn(*s, generator=gen, dtype=F64)  # noqa: E731
    sign = torch.where(torch.rand(B, generator=gen) < 0.5, -1.0, 1.0).to(F64)
    cmd = torch.cat((10 + r(B, 1), 0.1 * r(B, 3) * torch.tensor([1, 1, 0.2], dtype=F64)), -1)
    if regime == "roll_pitch":      # roll/pitch wider than the rotor range: scaled
        cmd[:, 1] = 3.0 * sign
        cmd[:, 2] = 1.5 * r(B)
    elif regime == "collective_high":  # more than four full rotors
        cmd[:, 0] = 25.0 + r(B).abs()
    elif regime == "collective_low":   # negative thrust with torque: collective raised
        cmd[:, 0] = -2.0 - r(B).abs()
        cmd[:, 1:3] *= 5
    elif regime == "yaw":               # yaw beyond the headroom: clipped
        cmd[:, 3] = 0.5 * sign
    elif regime == "mixed":
        cmd = cmd * torch.tensor([3.0, 20.0, 20.0, 15.0], dtype=F64)
    elif regime != "fits":
        raise ValueError(regime)
    return cmd


def _check_regime(regime, cmd, t_max):
    w = mix_quad_x(cmd, ARM, K, t_max) @ A.T
    if regime == "fits":
        torch.testing.assert_close(w, cmd, rtol=0, atol=1e-12)
    elif regime == "roll_pitch":
        assert bool((w[:, 1].abs() < cmd[:, 1].abs() - 0.1).all())
        # direction kept: the roll/pitch ratio is the commanded one
        torch.testing.assert_close(w[:, 1] * cmd[:, 2], w[:, 2] * cmd[:, 1], rtol=1e-12, atol=1e-12)
    elif regime == "collective_high":
        assert bool((w[:, 0] < cmd[:, 0] - 1).all())
    elif regime == "collective_low":
        assert bool((w[:, 0] > cmd[:, 0] + 1).all())
    elif regime == "yaw":
        assert bool((w[:, 3].abs() < cmd[:, 3].abs() - 0.1).all())


REGIMES = ["fits", "roll_pitch", "collective_high", "collective_low", "yaw", "mixed"]


@pytest.mark.parametrize("regime", REGIMES)
def test_mixer_vjp_matches_autograd(regime):
    gen = torch.Generator().manual_seed(0)
    B = 32
    cmd = _commands(regime, B, gen)
    t_max = TMAX * (0.8 + 0.4 * torch.rand(B, 1, generator=gen, dtype=F64))  # per task
    _check_regime(regime, cmd, t_max)
    # per-task limits: the gradient w.r.t. t_max too
    check_vjp(lambda c, t: mix_quad_x(c, ARM, K, t), lambda c, t, g: mix_quad_x_vjp(c, ARM, K, t, g),
              [cmd, t_max], gradcheck=False)
    # one limit for all (not differentiated), and no limits
    for tm in (TMAX, None):
        check_vjp(lambda c: mix_quad_x(c, ARM, K, tm), lambda c, g: mix_quad_x_vjp(c, ARM, K, tm, g)[:1],
                  [cmd], gradcheck=False)
        assert mix_quad_x_vjp(cmd, ARM, K, tm, torch.ones(B, 4, dtype=F64))[1] is None


def test_mixer_vjp_finite_differences():
    gen = torch.Generator().manual_seed(1)
    cmd = torch.cat([_commands(r, 1, gen) for r in REGIMES])
    t_max = TMAX * (0.8 + 0.4 * torch.rand(len(REGIMES), 1, generator=gen, dtype=F64))
    check_vjp(lambda c, t: mix_quad_x(c, ARM, K, t), lambda c, t, g: mix_quad_x_vjp(c, ARM, K, t, g),
              [cmd, t_max])


def test_mixer_vjp_at_ties_matches_autograd():
    """Hover (all rotors equal), pure roll (rotors tied in pairs), at a bound exactly:
    non-differentiable points, where the VJP follows autograd's tie convention."""
    cmd = torch.tensor([[V.hover_thrust, 0, 0, 0], [10.0, 0.3, 0, 0], [10.0, 0, 0.3, 0.05],
                        [20.0, 0, 0, 0], [0.0, 0, 0, 0], [10.0, 2.0, 0, 0], [10.0, 5.0, 5.0, 1.0]], dtype=F64)
    t_max = torch.full((cmd.shape[0], 1), TMAX, dtype=F64)
    check_vjp(lambda c, t: mix_quad_x(c, ARM, K, t), lambda c, t, g: mix_quad_x_vjp(c, ARM, K, t, g),
              [cmd, t_max], gradcheck=False)


# -- the rule ---------------------------------------------------------------------------------

def test_one_copy_of_the_mixer():
    assert eval_plant.mix_quad_x is allocation.mix_quad_x
    assert eval_plant.allocation_matrix is allocation.allocation_matrix


def test_per_task_limits_are_the_scalar_rule_row_by_row():
    gen = torch.Generator().manual_seed(2)
    cmd = torch.cat([_commands(r, 2, gen) for r in REGIMES])
    tms = [3.0, 4.0, 5.0, 6.0] * 3
    T = mix_quad_x(cmd, ARM, K, torch.tensor(tms, dtype=F64)[:, None])
    for i, tm in enumerate(tms):
        assert torch.equal(T[i:i + 1], mix_quad_x(cmd[i:i + 1], ARM, K, tm))


def test_priority_roll_pitch_then_collective_then_yaw():
    cmd = torch.tensor([[19.0, 1.0, 0.5, 0.0],    # thrust + roll/pitch too much: thrust gives way
                        [2.0, 0.0, 0.0, 0.3],     # yaw beyond what 2 N of thrust allows
                        [10.0, 0.2, 0.1, 0.3],    # yaw beyond the headroom, the rest fits
                        [10.0, 5.0, 0.0, 0.0],    # roll beyond the rotor range: scaled down
                        [-1.0, 0.3, 0.0, 0.0]],   # negative thrust: raised until the torque fits
                       dtype=F64)
    T = mix_quad_x(cmd, ARM, K, TMAX)
    w = T @ A.T
    assert bool(((T >= 0) & (T <= TMAX)).all())
    torch.testing.assert_close(w[0, 1:], cmd[0, 1:])               # roll/pitch (and zero yaw) kept
    assert w[0, 0] < cmd[0, 0]
    for i in (1, 2):                                                # thrust and roll/pitch kept, yaw clipped
        torch.testing.assert_close(w[i, :3], cmd[i, :3])
        assert 0 < w[i, 3] < cmd[i, 3]
    assert w[3, 1] == pytest.approx(ARM * 2 * TMAX)                 # the largest roll torque there is
    torch.testing.assert_close(w[4, 1:], cmd[4, 1:])                # torque kept, thrust raised
    assert w[4, 0] > 0
    torch.testing.assert_close(mix_quad_x(cmd, ARM, K, None) @ A.T, cmd)


# -- the training model allocates as the plant does -------------------------------------------

@pytest.mark.parametrize("regime", REGIMES)
def test_model_allocation_is_the_plants(regime):
    """With a = 1 the model's actuated wrench after one step is exactly what the evaluation
    plant's mixer asks its rotors for."""
    gen = torch.Generator().manual_seed(3)
    B = 8
    cmd = _commands(regime, B, gen)
    dyn = QuadrotorDynamics(V, 0.005, motor_lag=False)
    x = torch.zeros(B, L.X_DIM, dtype=F64)
    x[:, L.X_R] = torch.eye(3, dtype=F64).reshape(9)
    x[:, L.X_U] = torch.randn(B, 4, generator=gen, dtype=F64)  # whatever the rotors did before
    x[:, L.X_PAR] = dyn.default_parameters(B)
    x1 = dyn.step(fill_delay_line(x), cmd, torch.zeros(B, 6, dtype=F64))
    plant = EvalPlant(V, PlantParams(), B)
    want = plant.mix(cmd) @ allocation_matrix(V.arm, plant.k_yaw).T
    assert torch.equal(x1[:, L.X_U], want)
    _check_regime(regime, cmd, TMAX)
