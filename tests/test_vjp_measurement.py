"""Hand-written ``NoisyMeasurement.vjp`` (float64).

Every case is compared with autograd; finite differences (``gradcheck``, the slow part)
run on one batch whose rows are the special cases side by side.
"""
import math

import pytest
import torch
from vjp_check import check_vjp

from metatune_torch import layout as L
from metatune_torch.measurement import NoisyMeasurement
from metatune_torch.so3 import _SMALL, exp_so3

B = 5
DT = torch.float64
THETA_SMALL = math.sqrt(_SMALL)  # |n_R| where exp_so3 switches branch


def _case(kind, gen):
    p, v, W = (torch.randn(B, 3, generator=gen, dtype=DT) for _ in range(3))
    R = exp_so3(1.5 * torch.randn(B, 3, generator=gen, dtype=DT))
    n = 0.05 * torch.randn(B, 9, generator=gen, dtype=DT)
    dirs = torch.randn(B, 3, generator=gen, dtype=DT)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    if kind == "random":
        n[:, L.N_R] = 0.8 * dirs
    elif kind == "zero_noise":
        n = torch.zeros(B, 9, dtype=DT)
    elif kind == "hover":  # R = I, v = 0, Ω = 0, noiseless
        R = torch.eye(3, dtype=DT).expand(B, 3, 3).clone()
        v, W, n = torch.zeros(B, 3, dtype=DT), torch.zeros(B, 3, dtype=DT), torch.zeros(B, 9, dtype=DT)
    elif kind in ("yaw_pi", "yaw_minus_pi"):
        s = 1.0 if kind == "yaw_pi" else -1.0
        R = exp_so3(torch.tensor([0.0, 0.0, s * math.pi], dtype=DT)).expand(B, 3, 3).clone()
    elif kind == "tiny_noise":
        n[:, L.N_R] = 1e-8 * dirs
    elif kind == "below_threshold":
        n[:, L.N_R] = THETA_SMALL * (1 - 1e-6) * dirs
    elif kind == "above_threshold":
        n[:, L.N_R] = THETA_SMALL * (1 + 1e-6) * dirs
    else:
        raise ValueError(kind)
    return torch.cat((p, v, R.reshape(B, 9), W), dim=-1), n


KINDS = ["random", "zero_noise", "hover", "yaw_pi", "yaw_minus_pi", "tiny_noise",
         "below_threshold", "above_threshold"]


@pytest.mark.parametrize("kind", KINDS)
def test_measurement_vjp(kind):
    meas = NoisyMeasurement()
    x, n = _case(kind, torch.Generator().manual_seed(0))
    gx, _ = meas.vjp(x, n, torch.randn(B, 15, dtype=DT))
    assert (gx[:, L.X_V] == 0).all()  # velocity is not measured
    check_vjp(meas.step, meas.vjp, [x, n], gradcheck=False)


def test_measurement_vjp_finite_differences():
    meas = NoisyMeasurement()
    cases = [_case(k, torch.Generator().manual_seed(0)) for k in ("hover", "yaw_pi", "tiny_noise",
                                                                  "below_threshold", "above_threshold")]
    x, n = (torch.cat([c[j][i : i + 1] for i, c in enumerate(cases)]) for j in range(2))
    check_vjp(meas.step, meas.vjp, [x, n])
