"""Hand-written ``NoisyMeasurement.vjp`` (float64), and the delay line it reads.

Every case is compared with autograd; finite differences (``gradcheck``, the slow part)
run on small batches whose rows are the special cases side by side. The batch has
``B = MAX_DELAY + 1`` tasks with one-hot delays 0..MAX_DELAY, one per task.
"""
import math

import pytest
import torch
from vjp_check import check_vjp

from metatune_torch import layout as L
from metatune_torch.dynamics import fill_delay_line
from metatune_torch.measurement import NoisyMeasurement, add_noise, measure_state, measured_part
from metatune_torch.so3 import _SMALL, exp_so3

B = L.MAX_DELAY + 1
DT = torch.float64
THETA_SMALL = math.sqrt(_SMALL)  # |n_R| where exp_so3 switches branch


def _body(gen, kind="random"):
    p, v, W = (torch.randn(B, 3, generator=gen, dtype=DT) for _ in range(3))
    R = exp_so3(1.5 * torch.randn(B, 3, generator=gen, dtype=DT))
    if kind == "hover":  # R = I, v = 0, Ω = 0
        R = torch.eye(3, dtype=DT).expand(B, 3, 3).clone()
        v, W = torch.zeros(B, 3, dtype=DT), torch.zeros(B, 3, dtype=DT)
    elif kind in ("yaw_pi", "yaw_minus_pi"):
        s = 1.0 if kind == "yaw_pi" else -1.0
        R = exp_so3(torch.tensor([0.0, 0.0, s * math.pi], dtype=DT)).expand(B, 3, 3).clone()
    return torch.cat((p, v, R.reshape(B, 9), W), dim=-1)


def _plant_state(body, gen, delays=None, weights=None):
    """A (B,95) state around ``body`` with random wrench and physical parameters; the delay
    line holds ``body``'s measured part (a still plant) unless ``delays`` is None, then
    random rotations and positions (distinct slots); weights one-hot from ``delays`` or given."""
    x = torch.cat((body, torch.randn(B, L.X_DIM - L.X_BODY_DIM, generator=gen, dtype=DT)), dim=-1)
    if delays is not None:
        x = fill_delay_line(x)
    else:
        for i in range(L.MAX_DELAY):
            x[:, L.X_BUF_SLOT(i)] = measured_part(_body(gen))
    if weights is None:
        weights = torch.nn.functional.one_hot(torch.arange(B) if delays is None else delays, L.MAX_DELAY + 1).to(DT)
    x[:, L.X_DELAY_W] = weights
    return x


def _case(kind, gen):
    n = 0.05 * torch.randn(B, 9, generator=gen, dtype=DT)
    dirs = torch.randn(B, 3, generator=gen, dtype=DT)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    body = _body(gen, kind if kind in ("hover", "yaw_pi", "yaw_minus_pi") else "random")
    delays = torch.arange(B)
    if kind == "random":  # distinct slots, each task reads a different one
        n[:, L.N_R] = 0.8 * dirs
        delays = None
    elif kind == "fractional":  # blended slots, random weights summing to 1
        w = torch.rand(B, L.MAX_DELAY + 1, generator=gen, dtype=DT)
        return _plant_state(body, gen, weights=w / w.sum(-1, keepdim=True)), n
    elif kind == "zero_noise":
        n = torch.zeros(B, 9, dtype=DT)
    elif kind == "hover":
        n = torch.zeros(B, 9, dtype=DT)
    elif kind in ("yaw_pi", "yaw_minus_pi"):
        pass
    elif kind == "tiny_noise":
        n[:, L.N_R] = 1e-8 * dirs
    elif kind == "below_threshold":
        n[:, L.N_R] = THETA_SMALL * (1 - 1e-6) * dirs
    elif kind == "above_threshold":
        n[:, L.N_R] = THETA_SMALL * (1 + 1e-6) * dirs
    else:
        raise ValueError(kind)
    return _plant_state(body, gen, delays=delays), n


KINDS = ["random", "fractional", "zero_noise", "hover", "yaw_pi", "yaw_minus_pi", "tiny_noise",
         "below_threshold", "above_threshold"]


@pytest.mark.parametrize("kind", KINDS)
def test_measurement_vjp(kind):
    meas = NoisyMeasurement()
    x, n = _case(kind, torch.Generator().manual_seed(0))
    gx, _ = meas.vjp(x, n, torch.randn(B, 15, dtype=DT))
    # velocity, wrench and the physical parameters are not measured; the delay weights are
    assert (gx[:, L.X_V] == 0).all() and (gx[:, L.X_U] == 0).all()
    assert (gx[:, L.X_PAR.start:L.X_DELAY_W.start] == 0).all()
    check_vjp(meas.step, meas.vjp, [x, n], gradcheck=False)


def test_measurement_vjp_of_a_bare_rigid_body():
    """A (B,18) state (the evaluation plant's) is measured as it is, no delay line."""
    meas = NoisyMeasurement()
    x, n = _case("random", torch.Generator().manual_seed(0))
    body = x[:, :L.X_BODY_DIM].clone()
    torch.testing.assert_close(meas.step(body, n), measure_state(body, n), rtol=0, atol=0)
    torch.testing.assert_close(measure_state(x, n), add_noise(measured_part(x), n), rtol=0, atol=0)
    gx, _ = meas.vjp(body, n, torch.randn(B, 15, dtype=DT))
    assert gx.shape == body.shape and (gx[:, L.X_V] == 0).all()
    check_vjp(meas.step, meas.vjp, [body, n], gradcheck=False)
    with pytest.raises(ValueError, match=str(L.X_DIM)):
        meas.step(torch.zeros(B, 22, dtype=DT), n)


def test_integer_delay_reads_exactly_that_slot():
    meas = NoisyMeasurement()
    x, n = _case("random", torch.Generator().manual_seed(1))
    y = meas.step(x, n)
    for k in range(B):  # task k has delay k
        z = measured_part(x[k:k + 1]) if k == 0 else x[k:k + 1, L.X_BUF_SLOT(k - 1)]
        torch.testing.assert_close(y[k:k + 1], add_noise(z, n[k:k + 1]), rtol=0, atol=0)


def test_fractional_weights_blend_the_entries():
    meas = NoisyMeasurement()
    x, n = _case("fractional", torch.Generator().manual_seed(1))
    w = x[:, L.X_DELAY_W]
    entries = [measured_part(x)] + [x[:, L.X_BUF_SLOT(i)] for i in range(L.MAX_DELAY)]
    z = sum(w[:, i:i + 1] * e for i, e in enumerate(entries))
    torch.testing.assert_close(meas.step(x, n), add_noise(z, n), rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("kinds", [
    ("hover", "yaw_pi", "tiny_noise", "below_threshold", "above_threshold"),
    ("random", "fractional", "random", "fractional", "zero_noise"),
], ids=["special", "delays"])
def test_measurement_vjp_finite_differences(kinds):
    meas = NoisyMeasurement()
    cases = [_case(k, torch.Generator().manual_seed(0)) for k in kinds]
    x, n = (torch.cat([c[j][i: i + 1] for i, c in enumerate(cases)]) for j in range(2))
    check_vjp(meas.step, meas.vjp, [x, n])
