"""The training plant's motor lag is the documented first-order filter on the allocated wrench,
with the lag per control step read per task from the state's PAR block."""
from __future__ import annotations

import math

import pytest
import torch

from metatune_torch import layout as L
from metatune_torch.dynamics import QuadrotorDynamics, fill_delay_line, plant_parameters
from metatune_torch.vehicles import SIH_QUADX

F64 = torch.float64
HOVER = (SIH_QUADX.hover_thrust, 0.0, 0.0, 0.0)


def hover_state(par):
    x = torch.zeros(par.shape[0], L.X_DIM, dtype=F64)
    x[:, L.X_R] = torch.eye(3, dtype=F64).reshape(9)
    x[:, L.X_U] = torch.tensor(HOVER, dtype=F64)
    x[:, L.X_PAR] = par
    return fill_delay_line(x)


def test_lagged_wrench_follows_the_command_with_the_motor_time_constant():
    dyn = QuadrotorDynamics(SIH_QUADX, 0.005)
    x = hover_state(dyn.default_parameters(2))
    u = torch.tensor([[15.0, 0.02, -0.01, 0.0]] * 2, dtype=F64)  # fits the rotors: met exactly
    n = int(round(SIH_QUADX.motor_tau / 0.005))  # one time constant
    for _ in range(n):
        x = dyn.step(x, u, torch.zeros(2, 6, dtype=F64))
    want = x.new_tensor(HOVER) + (u[0] - x.new_tensor(HOVER)) * (1 - math.exp(-1))
    torch.testing.assert_close(x[0, L.X_U], want, rtol=0, atol=1e-12)
    assert float(x[0, 5]) < 0  # more thrust than hover: climbing (NED)


def test_each_task_has_its_own_lag():
    dt = 0.005
    taus = torch.tensor([0.0, 0.02, 0.05, 0.1], dtype=F64)
    dyn = QuadrotorDynamics(SIH_QUADX, dt)
    x = hover_state(plant_parameters(SIH_QUADX, dt, 4, motor_tau=taus))
    u = torch.tensor([[12.0, 0.01, 0.0, 0.005]] * 4, dtype=F64)
    x1 = dyn.step(x, u, torch.zeros(4, 6, dtype=F64))
    a = torch.where(taus > 0, 1 - torch.exp(-dt / taus.clamp_min(1e-9)), torch.ones_like(taus))
    want = x[:, L.X_U] + a[:, None] * (u - x[:, L.X_U])
    torch.testing.assert_close(x1[:, L.X_U], want, rtol=0, atol=1e-12)
    torch.testing.assert_close(x1[0, L.X_U], u[0], rtol=0, atol=1e-12)  # tau = 0: no lag at all


def test_without_lag_the_command_acts_at_once():
    dyn = QuadrotorDynamics(SIH_QUADX, 0.005, motor_lag=False)
    x = hover_state(dyn.default_parameters(2))
    assert (x[:, L.X_LAG] == 1).all()
    u = torch.tensor([[12.0, 0.0, 0.0, 0.01]] * 2, dtype=F64)
    x1 = dyn.step(x, u, torch.zeros(2, 6, dtype=F64))
    torch.testing.assert_close(x1[:, L.X_U], u, rtol=0, atol=1e-12)


def test_the_lag_acts_on_the_saturated_wrench():
    """A command beyond the rotors is allocated first, then lagged: the lagged wrench heads
    for what four full rotors give, never beyond."""
    dt = 0.005
    dyn = QuadrotorDynamics(SIH_QUADX, dt)
    x = hover_state(dyn.default_parameters(1))
    u = torch.tensor([[40.0, 0.0, 0.0, 0.0]], dtype=F64)
    for _ in range(200):
        x = dyn.step(x, u, torch.zeros(1, 6, dtype=F64))
    full = 4 * SIH_QUADX.max_rotor_thrust
    a = 1 - math.exp(-dt / SIH_QUADX.motor_tau)
    f = float(x[0, L.X_U.start])
    assert f <= full
    assert f == pytest.approx(full + (HOVER[0] - full) * (1 - a) ** 200, rel=1e-12)
