"""Forward-sensitivity baselines against the adjoint (float64), the history variant's
documented truncation, the Gauss–Newton matrix against autograd, and attenuation."""
from __future__ import annotations

import pytest
import torch

from conftest import make_inputs
from metatune_torch.adjoint import adjoint_loss
from metatune_torch.closed_loop import ClosedLoop
from metatune_torch.controller import ControllerLimits
from metatune_torch.gain_sources import schedule_index
from metatune_torch.gains import default_gains
from metatune_torch.rollout import simulate
from metatune_torch.sensitivity import attenuate, difftune_loop, forward_sensitivity, to_log_coordinates

N = 24


def perturbed_gains(B, J, seed=1):
    g = torch.Generator().manual_seed(seed)
    return default_gains(B, J) * (1 + 0.2 * torch.rand(B, J, 18, generator=g, dtype=torch.float64))


def rel_err(a, b):
    return ((a - b).abs().max() / b.abs().max()).item()


def adjoint_grad(loop, gains, inputs):
    g = gains.clone().requires_grad_()
    loss, _ = adjoint_loss(loop, g, *inputs)
    return loss.detach(), torch.autograd.grad(loss.sum(), g)[0]


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    # tiny per-step ops: one intra-op thread is faster on a small shared machine
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def inputs():
    # observer, disturbance and sensor noise on; start off the reference
    return make_inputs(B=2, N=N, kind="figure8")


@pytest.fixture(scope="module")
def fixed(inputs):
    """Fixed gains: (gains, dt_fixed result, adjoint gradient)."""
    loop = ClosedLoop.default()
    gains = perturbed_gains(2, 1)
    return gains, forward_sensitivity(loop, gains, *inputs, variant="dt_fixed"), adjoint_grad(loop, gains, inputs)


@pytest.fixture(scope="module")
def varying(inputs):
    """J = 3 intervals: (gains, ctg result, history result, adjoint gradient)."""
    loop = ClosedLoop.default()
    gains = perturbed_gains(2, 3)
    return (gains, forward_sensitivity(loop, gains, *inputs, variant="dt_adaptive_ctg"),
            forward_sensitivity(loop, gains, *inputs, variant="dt_adaptive_history"), adjoint_grad(loop, gains, inputs))


def test_dt_fixed_equals_adjoint_fixed_gains(fixed):
    _, res, (loss_a, grad_a) = fixed
    assert res.grad.shape == (2, 1, 18)
    assert torch.allclose(res.loss, loss_a, rtol=1e-12, atol=0)
    assert rel_err(res.grad, grad_a) < 1e-8
    assert not res.rollout.crashed.any()


def test_dt_adaptive_ctg_equals_adjoint_time_varying(varying):
    _, res, _, (loss_a, grad_a) = varying
    assert res.grad.shape == (2, 3, 18)
    assert torch.allclose(res.loss, loss_a, rtol=1e-12, atol=0)
    assert rel_err(res.grad, grad_a) < 1e-8
    for j in range(3):  # every interval, not just the largest entries
        assert rel_err(res.grad[:, j], grad_a[:, j]) < 1e-8, j


def test_dt_base_controller_columns_equal_adjoint_without_observer_terms(loop, inputs, fixed):
    gains, _, (_, grad_full) = fixed
    res = forward_sensitivity(loop, gains, *inputs, variant="dt_base")
    base = difftune_loop(loop)
    assert all(w == 0 for w in base.loss.weights.w_xh)
    loss_a, grad_a = adjoint_grad(base, gains, inputs)
    assert torch.allclose(res.loss, loss_a, rtol=1e-12, atol=0)
    assert rel_err(res.grad[..., :12], grad_a[..., :12]) < 1e-8
    assert (res.grad[..., 12:] == 0).all()
    # the observer terms matter: the full loss's controller gradient differs
    assert rel_err(res.grad[..., :12], grad_full[..., :12]) > 1e-6


def test_history_is_the_within_interval_gradient_and_differs_from_ctg(loop, inputs, varying):
    gains, ctg, hist, _ = varying
    J, hist, ctg = gains.shape[1], hist.grad, ctg.grad
    assert rel_err(hist, ctg) > 1e-2
    # the last interval has no cost-to-go beyond itself, so there the two agree
    assert rel_err(hist[:, -1], ctg[:, -1]) < 1e-8
    # documented semantics: Θ_j is credited with (1/N) Σ_{k in interval j} dℓ_k/dΘ_j only
    g = gains.clone().requires_grad_()
    ell = simulate(loop, g, *inputs).ell
    jidx = schedule_index(N, J)
    expect = torch.stack([torch.autograd.grad(ell[:, jidx == j].sum() / N, g, retain_graph=True)[0][:, j]
                          for j in range(J)], dim=1)
    assert rel_err(hist, expect) < 1e-8


def test_single_interval_variants_agree(loop, inputs, fixed):
    gains, res, _ = fixed
    for v in ("dt_adaptive_history", "dt_adaptive_ctg"):
        assert rel_err(forward_sensitivity(loop, gains, *inputs, variant=v).grad, res.grad) < 1e-12


def test_gauss_newton_matches_autograd_residual_jacobians(loop):
    n = 8
    inputs = make_inputs(B=1, N=n)
    gains = perturbed_gains(1, 1)
    res = forward_sensitivity(loop, gains, *inputs, variant="dt_fixed", gauss_newton=True)
    x0, xh0, ref, dist, noise = inputs

    def residuals(th):
        ro = simulate(loop, th, *inputs)
        return torch.stack([torch.cat(loop.loss.errors(ro.x[:, k], ro.xh[:, k], ro.u[:, k], ref[:, k], dist[:, k]), -1)
                            for k in range(n)], 1)

    E = torch.autograd.functional.jacobian(residuals, gains, vectorize=True, strategy="forward-mode")[0, :, :, 0, 0]
    w = loop.loss.weights
    wv = torch.tensor(w.w_x + w.w_xh + (w.lambda_u,) * 4, dtype=torch.float64)
    H_ref = (2 / n) * torch.einsum("kei,e,kej->ij", E, wv, E)
    H = res.gauss_newton
    assert H.shape == (1, 1, 18, 18)
    assert rel_err(H[0, 0], H_ref) < 1e-10
    assert torch.equal(H, H.transpose(-1, -2)) or rel_err(H, H.transpose(-1, -2)) < 1e-14
    lam = torch.linalg.eigvalsh(H)
    assert lam.min() >= -1e-12 * lam.max()


def unclamped_yaw_loop():
    """A yaw-torque bound wide enough not to bind: the perturbed start with the sensor noise
    of ``make_inputs`` saturates the default 0.1 N·m, and a clamped yaw torque hides k_R,z
    and k_Ω,z from the rollout entirely (exact zeros in H and in the gradient)."""
    return ClosedLoop.default(limits=ControllerLimits(yaw_torque_max=10.0))


def test_gauss_newton_blocks_time_varying_and_base():
    loop = unclamped_yaw_loop()
    inputs = make_inputs(B=2, N=18)
    res = forward_sensitivity(loop, perturbed_gains(2, 3), *inputs, variant="dt_adaptive_history", gauss_newton=True)
    H = res.gauss_newton
    assert H.shape == (2, 3, 18, 18)
    assert rel_err(H, H.transpose(-1, -2)) < 1e-14
    lam = torch.linalg.eigvalsh(H)
    assert (lam >= -1e-12 * lam.amax(-1, keepdim=True)).all()
    Hb = forward_sensitivity(loop, perturbed_gains(2, 1), *inputs, variant="dt_base", gauss_newton=True).gauss_newton
    assert (Hb[..., 12:, :] == 0).all() and (Hb[..., :, 12:] == 0).all()
    assert (torch.linalg.eigvalsh(Hb[..., :12, :12]) > 0).all()


def test_attenuate_keeps_excited_and_removes_null_direction():
    g = torch.Generator().manual_seed(0)
    V, _ = torch.linalg.qr(torch.randn(18, 18, generator=g, dtype=torch.float64))
    lam = torch.logspace(2, -1, 18, dtype=torch.float64)
    lam[-1] = 0.0  # a compensation mode the rollout does not excite at all
    H = (V * lam) @ V.T
    excited, null = V[:, 0], V[:, -1]
    rel_eps = 1e-3
    out = attenuate(excited, H, rel_eps)
    assert rel_err(out, excited) < 2 * rel_eps
    assert attenuate(null, H, rel_eps).norm() < 1e-10
    # a mixed gradient keeps (almost) only its excited part; batched shapes broadcast
    mixed = torch.stack((excited + null, 3 * null))[:, None]  # (2,1,18)
    out = attenuate(mixed, H.expand(2, 1, 18, 18), rel_eps)
    assert out.shape == (2, 1, 18)
    assert rel_err(out[0, 0], excited) < 2 * rel_eps and out[1].norm() < 1e-10
    # no information (H = 0): unchanged
    assert torch.equal(attenuate(excited, torch.zeros(18, 18, dtype=torch.float64)), excited)
    with pytest.raises(ValueError, match="rel_eps"):
        attenuate(excited, H, 0.0)


def test_attenuate_on_a_real_rollout_in_log_coordinates():
    loop = unclamped_yaw_loop()
    inputs = make_inputs(B=2, N=20)
    gains = perturbed_gains(2, 1)
    res = forward_sensitivity(loop, gains, *inputs, variant="dt_fixed", gauss_newton=True)
    g_log, H_log = to_log_coordinates(res.grad, res.gauss_newton, gains)
    out = attenuate(g_log, H_log, 1e-3)
    assert out.shape == g_log.shape and torch.isfinite(out).all()
    assert (out.norm(dim=-1) <= g_log.norm(dim=-1) * (1 + 1e-12)).all()  # a contraction
    assert torch.allclose(attenuate(g_log, H_log, 1e-14), g_log, rtol=1e-6, atol=0)


class LinearDragDynamics:
    """A user plant without a hand-written vjp (the Jacobians fall back to torch.func.vjp)."""

    def __init__(self, base, drag):
        self.base, self.drag = base, drag

    def step(self, x, u, d):
        d = d.clone()
        d[:, :3] = d[:, :3] - self.drag * x[:, 3:6]
        return self.base.step(x, u, d)


def test_user_module_without_vjp(loop):
    user = ClosedLoop(LinearDragDynamics(loop.dynamics, 0.5), loop.measurement, loop.observer,
                      loop.controller, loop.loss, loop.dt)
    inputs = make_inputs(B=2, N=15)
    gains = perturbed_gains(2, 1)
    res = forward_sensitivity(user, gains, *inputs, variant="dt_fixed")
    assert rel_err(res.grad, adjoint_grad(user, gains, inputs)[1]) < 1e-8


def test_crashed_task_gets_zero_gradient(loop):
    inputs = make_inputs(B=2, N=30)
    gains = perturbed_gains(2, 1)
    # rotational ESO gains far past the discrete observer's stability limit: task 1's
    # estimate, then its commands and state overflow to inf/NaN (the rotors saturate, so a
    # mere unstable rate loop no longer blows the state up)
    gains[1, 0, 15:18] = torch.tensor([1e4, 1e8, 1e12], dtype=gains.dtype)
    res = forward_sensitivity(loop, gains, *inputs, variant="dt_fixed", gauss_newton=True)
    assert res.rollout.crashed.tolist() == [False, True]
    assert not torch.isfinite(res.rollout.x[1]).all()  # the non-finite path is exercised
    assert torch.isfinite(res.grad).all() and (res.grad[1] == 0).all() and (res.grad[0] != 0).any()
    assert (res.gauss_newton[1] == 0).all()


def test_bad_arguments_fail_with_a_named_field(loop, inputs):
    with pytest.raises(ValueError, match="dt_fixed.*J = 1"):
        forward_sensitivity(loop, perturbed_gains(2, 3), *inputs, variant="dt_fixed")
    with pytest.raises(ValueError, match="variant"):
        forward_sensitivity(loop, perturbed_gains(2, 1), *inputs, variant="dt_magic")
    with pytest.raises(ValueError, match="gains"):
        forward_sensitivity(loop, perturbed_gains(3, 1), *inputs)
