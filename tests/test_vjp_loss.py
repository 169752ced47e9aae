"""Hand-written VJP of the per-step loss (``TrackingLoss.vjp``) against autograd and finite differences."""
from __future__ import annotations

import math

import pytest
import torch
from vjp_check import check_vjp

from metatune_torch import layout as L
from metatune_torch.loss import LossWeights, TrackingLoss
from metatune_torch.so3 import attitude_error, exp_so3
from metatune_torch.vehicles import SIH_QUADX

B = 5
F64 = torch.float64


def _random_weights(seed=1):
    gen = torch.Generator().manual_seed(seed)
    w = lambda n: tuple((0.1 + torch.rand(n, generator=gen, dtype=F64)).tolist())  # noqa: E731
    return LossWeights(w_x=w(12), w_xh=w(18), lambda_u=float(0.1 + torch.rand(1, generator=gen).item()))


def _yaw(angle):
    return exp_so3(torch.tensor([0.0, 0.0, angle], dtype=F64).expand(B, 3))


def _plant_block(gen, nominal: bool):
    """Actuated wrench, delay line and per-task parameters (B, 77) of a plant state: the
    vehicle's own numbers (``nominal``) or a per-task perturbation of each."""
    rnd = lambda *s: torch.randn(*s, generator=gen, dtype=F64)  # noqa: E731
    v = SIH_QUADX
    U = torch.cat((v.hover_thrust + rnd(B, 1), 0.05 * rnd(B, 3)), dim=-1)
    buf = rnd(B, L.MAX_DELAY * L.Y_DIM)
    one = torch.ones(B, 1, dtype=F64)
    par = torch.cat((v.mass * one, torch.tensor(v.inertia, dtype=F64).expand(B, 3), v.drag * one,
                     v.angular_damping * one, 0.1 * one, v.max_rotor_thrust * one,
                     torch.nn.functional.one_hot(torch.arange(B) % (L.MAX_DELAY + 1), L.MAX_DELAY + 1).to(F64)), -1)
    if not nominal:
        par[:, :8] = par[:, :8] * (1 + 0.3 * torch.rand(B, 8, generator=gen, dtype=F64))
    return torch.cat((U, buf, par), dim=-1)


def _inputs(loss, case, seed=0, nominal=False):
    """``(x, xh, u, r, d)`` for one named operating point (per-task plant parameters off
    the nominal unless ``nominal``)."""
    gen = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.randn(*s, generator=gen, dtype=F64)  # noqa: E731
    rot = lambda: exp_so3(rnd(B, 3))  # noqa: E731
    R, R_hat, R_ref = rot(), rot(), rot()
    W, u = rnd(B, 3), torch.cat((loss.hover + rnd(B, 1), 0.05 * rnd(B, 3)), dim=-1)
    if case == "at_reference":
        # R = R_ref and R̂ = R exactly: both attitude errors vanish
        R_ref, R_hat = R, R
    elif case == "hover":
        R = R_hat = R_ref = torch.eye(3, dtype=F64).expand(B, 3, 3).clone()
        W = torch.zeros(B, 3, dtype=F64)
        u = torch.cat((torch.full((B, 1), loss.hover, dtype=F64), torch.zeros(B, 3, dtype=F64)), dim=-1)
    elif case in ("yaw_plus_pi", "yaw_minus_pi"):
        sgn = 1.0 if case == "yaw_plus_pi" else -1.0
        R, R_ref, R_hat = _yaw(sgn * math.pi), _yaw(-sgn * math.pi), _yaw(sgn * (math.pi - 0.1))
    elif case == "antipodal":
        # a half turn in yaw between R and R_ref and between R̂ and R: e_R = 0 but not a minimum
        R_ref, R_hat = R @ _yaw(math.pi), R @ _yaw(-math.pi)
    else:
        assert case == "generic", case
    x = torch.cat((rnd(B, 3), rnd(B, 3), R.reshape(B, 9), W, _plant_block(gen, nominal)), dim=-1)
    xh = torch.cat((rnd(B, 3), rnd(B, 3), rnd(B, 3), R_hat.reshape(B, 9), rnd(B, 3), 0.05 * rnd(B, 3),
                    rnd(B, 4)), dim=-1)
    r = torch.cat((rnd(B, 16), R_ref.reshape(B, 9)), dim=-1)
    r[:, L.R_YAW] = 0.0 if case == "hover" else r[:, L.R_YAW]
    d = torch.cat((rnd(B, 3), 0.05 * rnd(B, 3)), dim=-1)
    if case == "hover":
        x[:, L.X_V] = 0.0
        r[:, L.R_V], r[:, L.R_A], r[:, L.R_W], r[:, L.R_DW] = 0.0, 0.0, 0.0, 0.0
    return x, xh, u, r, d


CASES = ("generic", "at_reference", "hover", "yaw_plus_pi", "yaw_minus_pi", "antipodal")
WEIGHTS = {"default": LossWeights(), "random": _random_weights(), "no_observer": LossWeights().without_observer_terms()}


@pytest.mark.parametrize("weights", list(WEIGHTS))
@pytest.mark.parametrize("case", CASES)
def test_loss_vjp(case, weights):
    """Autograd comparison on the whole batch; finite differences (gradcheck, whose cost grows
    with batch times input width) on one sample, with all weights nonzero (which exercises every
    path the zero-weight variants use), at the generic point and where e_R vanishes."""
    loss = TrackingLoss(SIH_QUADX, WEIGHTS[weights])
    inputs = _inputs(loss, case)
    check_vjp(loss.step, loss.vjp, inputs, gradcheck=False)
    if weights == "random" and case in ("generic", "at_reference", "antipodal"):
        check_vjp(loss.step, loss.vjp, [t[:1] for t in inputs])


def test_random_weights_touch_every_entry():
    """With all weights > 0 every used input entry gets a nonzero gradient (none silently dropped)."""
    loss = TrackingLoss(SIH_QUADX, _random_weights())
    g = loss.vjp(*_inputs(loss, "generic"), torch.ones(B, dtype=F64))
    # entries ℓ does not read: the delay line, the lag, t_max, the delay weights, the
    # estimated wrench, and reference a_d, yaw, dW_d
    unused = {0: [L.X_BUF, L.X_LAG, L.X_TMAX, L.X_DELAY_W], 1: [L.XH_U], 3: [L.R_A, L.R_YAW, L.R_DW]}
    for i, gi in enumerate(g):
        nz = (gi != 0).all(0)
        for sl in unused.get(i, []):
            assert not nz[sl].any()
            nz[sl] = True
        assert nz.all(), f"input {i}: zero gradient at {(~nz).nonzero().flatten().tolist()}"


def test_lumped_disturbance_is_what_the_nominal_model_misses():
    """``d*`` is exactly the force/torque the observer's nominal model must add to reproduce
    the true plant's accelerations (per-task mass, inertia, drag, damping), and the wind
    itself on the nominal plant."""
    loss = TrackingLoss(SIH_QUADX, _random_weights())
    x, xh, u, r, d = _inputs(loss, "generic")
    d_f, d_t = loss._lumped(x, d)[:2]
    v, W, b3 = x[:, L.X_V], x[:, L.X_W], L.mat(x[:, L.X_R])[:, :, 2]
    f, tau = x[:, 18:19], x[:, 19:22]
    m, J, c, cw = x[:, L.X_MASS], x[:, L.X_INERTIA], x[:, L.X_DRAG], x[:, L.X_ANGDAMP]
    veh = SIH_QUADX
    Jn = torch.tensor(veh.inertia, dtype=F64)
    acc_true = -f * b3 / m + (d[:, :3] - c * v) / m
    acc_model = -f * b3 / veh.mass - veh.drag * v / veh.mass + d_f / veh.mass
    torch.testing.assert_close(acc_model, acc_true, rtol=1e-12, atol=1e-12)
    alpha_true = (tau + d[:, 3:] - torch.cross(W, J * W, dim=-1) - cw * W) / J
    alpha_model = (tau + d_t - torch.cross(W, Jn * W, dim=-1) - veh.angular_damping * W) / Jn
    torch.testing.assert_close(alpha_model, alpha_true, rtol=1e-12, atol=1e-12)
    x_nom = _inputs(loss, "generic", nominal=True)[0]
    d_f, d_t = loss._lumped(x_nom, d)[:2]
    torch.testing.assert_close(torch.cat((d_f, d_t), -1), d, rtol=1e-12, atol=1e-12)


def test_errors_and_step_unchanged():
    """``errors``/``step`` equal the unbatched formulas they were before ``vjp`` shared them
    (on the nominal plant, where the lumped disturbance is the wind itself)."""
    loss = TrackingLoss(SIH_QUADX, _random_weights())
    x, xh, u, r, d = _inputs(loss, "generic", nominal=True)
    w = loss.weights
    R = L.mat(x[:, L.X_R])
    e_x = torch.cat((x[:, L.X_P] - r[:, L.R_P], x[:, L.X_V] - r[:, L.R_V],
                     attitude_error(R, L.mat(r[:, L.R_RREF])), x[:, L.X_W] - r[:, L.R_W]), dim=-1)
    e_xh = torch.cat((xh[:, L.XH_P] - x[:, L.X_P], xh[:, L.XH_V] - x[:, L.X_V],
                      xh[:, L.XH_DF] - d[:, L.D_F], attitude_error(L.mat(xh[:, L.XH_R]), R),
                      xh[:, L.XH_W] - x[:, L.X_W], xh[:, L.XH_DT] - d[:, L.D_TAU]), dim=-1)
    e_u = torch.cat((u[:, L.U_F] - loss.hover, u[:, L.U_TAU]), dim=-1)
    ref = ((x.new_tensor(w.w_x) * e_x * e_x).sum(-1) + (x.new_tensor(w.w_xh) * e_xh * e_xh).sum(-1)
           + w.lambda_u * (e_u * e_u).sum(-1))
    for a, b in zip(loss.errors(x, xh, u, r, d), (e_x, e_xh, e_u)):
        torch.testing.assert_close(a, b, rtol=1e-13, atol=1e-13)
    torch.testing.assert_close(loss.step(x, xh, u, r, d), ref, rtol=1e-13, atol=1e-13)


def test_first_call_in_inference_mode_does_not_break_autograd():
    """The cached weights must not be inference tensors (a later tracked call saves them)."""
    loss = TrackingLoss(SIH_QUADX, _random_weights())
    inputs = _inputs(loss, "generic")
    with torch.inference_mode():
        loss.step(*inputs)
    leaves = [t.clone().requires_grad_(True) for t in inputs]
    loss.step(*leaves).sum().backward()
