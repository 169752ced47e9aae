"""The training plant's motor lag is the documented first-order filter on the wrench."""
from __future__ import annotations

import math

import torch

from metatune_torch import layout as L
from metatune_torch.dynamics import QuadrotorDynamics
from metatune_torch.vehicles import SIH_QUADX


def hover_state(B=2):
    x = torch.zeros(B, L.X_DIM, dtype=torch.float64)
    x[:, L.X_R] = torch.eye(3, dtype=torch.float64).reshape(9)
    x[:, 18] = SIH_QUADX.hover_thrust
    return x


def test_lagged_wrench_follows_the_command_with_the_motor_time_constant():
    dyn = QuadrotorDynamics(SIH_QUADX, 0.005)
    x = hover_state()
    u = torch.tensor([[15.0, 0.02, -0.01, 0.0]] * 2, dtype=torch.float64)
    n = int(round(SIH_QUADX.motor_tau / 0.005))  # one time constant
    for _ in range(n):
        x = dyn.step(x, u, torch.zeros(2, 6, dtype=torch.float64))
    want = x.new_tensor([SIH_QUADX.hover_thrust, 0, 0, 0]) + (u[0] - x.new_tensor([SIH_QUADX.hover_thrust, 0, 0, 0])) \
        * (1 - math.exp(-1))
    torch.testing.assert_close(x[0, L.X_U], want, rtol=0, atol=1e-12)
    assert float(x[0, 5]) < 0  # more thrust than hover: climbing (NED)


def test_without_lag_the_command_acts_at_once():
    dyn = QuadrotorDynamics(SIH_QUADX, 0.005, motor_lag=False)
    x = hover_state()
    u = torch.tensor([[12.0, 0.0, 0.0, 0.01]] * 2, dtype=torch.float64)
    x1 = dyn.step(x, u, torch.zeros(2, 6, dtype=torch.float64))
    torch.testing.assert_close(x1[:, L.X_U], u)
    assert dyn.lag == 1.0
