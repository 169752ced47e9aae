"""Hand-written VJP of the ESO (``ExtendedStateObserver.vjp``) against autograd and finite differences."""
from __future__ import annotations

import dataclasses
import math

import pytest
import torch
from vjp_check import check_vjp

from metatune_torch import layout as L
from metatune_torch.gains import DEFAULT_GAINS
from metatune_torch.observer import ExtendedStateObserver, fal
from metatune_torch.so3 import attitude_error, exp_so3
from metatune_torch.vehicles import SIH_QUADX, X500

B, DT = 5, 0.01
F64 = torch.float64


def _yaw(angle, n=B):
    return exp_so3(torch.tensor([0.0, 0.0, angle], dtype=F64).expand(n, 3))


def _inputs(obs, case, seed=0):
    """``(xh, u, y, psi)`` for one named operating point; ``y`` is built from the prediction
    so that the prediction errors have the size the case asks for."""
    gen = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.randn(*s, generator=gen, dtype=F64)  # noqa: E731
    m, g = obs.m, obs.g
    p, v, df = rnd(B, 3), rnd(B, 3), 0.5 * rnd(B, 3)
    R = exp_so3(rnd(B, 3))
    W, dtau = 2.0 * rnd(B, 3), 0.05 * rnd(B, 3)
    u = torch.cat((m * g + rnd(B, 1), 0.05 * rnd(B, 3)), dim=-1)
    uh = torch.cat((m * g + rnd(B, 1), 0.05 * rnd(B, 3)), dim=-1)   # lagged wrench ≠ command
    err_p, err_R = 0.02 * rnd(B, 3), 0.02 * rnd(B, 3)   # around δ = 0.05
    R_m = None
    if case == "linear_zone":
        err_p, err_R = 1e-4 * rnd(B, 3), 1e-4 * rnd(B, 3)
    elif case == "far_outside":
        err_p, err_R = 2.0 * rnd(B, 3), 1.0 * rnd(B, 3)
    elif case == "fast_spin":
        # |dt Ω̂| > 0.1 rad puts exp(dt Ω̂^) outside so3's Taylor zone (θ² < 1e-2), which the
        # other cases (|Ω̂| ~ 2 rad/s) never leave
        W = 20.0 * rnd(B, 3)
    elif case == "zero_rate":
        W = torch.zeros(B, 3, dtype=F64)
    elif case == "zero_error":
        err_p, err_R = torch.zeros(B, 3, dtype=F64), None
    elif case == "hover":
        v, df, dtau = (torch.zeros(B, 3, dtype=F64) for _ in range(3))
        R, W = torch.eye(3, dtype=F64).expand(B, 3, 3).clone(), torch.zeros(B, 3, dtype=F64)
        u = torch.cat((torch.full((B, 1), m * g, dtype=F64), torch.zeros(B, 3, dtype=F64)), dim=-1)
        uh = u.clone()
        err_p, err_R = torch.zeros(B, 3, dtype=F64), None
    elif case in ("yaw_plus_pi", "yaw_minus_pi"):
        # estimate at yaw ±π, measurement at yaw ∓π: the same attitude reached from either side
        sgn = 1.0 if case == "yaw_plus_pi" else -1.0
        R, W = _yaw(sgn * math.pi), 1e-3 * rnd(B, 3)
        R_m = _yaw(-sgn * math.pi)
    elif case == "antipodal":
        # measurement a half turn in yaw from the prediction: e_R vanishes but is not at a minimum
        R_m = None
    elif case == "fast_flight":
        # 10 m/s and 10 rad/s: the nominal drag −c_v v̂ and damping −c_W Ω̂ are large terms
        v, W = 10.0 * rnd(B, 3), 10.0 * rnd(B, 3)
    else:
        assert case == "generic", case
    xh = torch.cat((p, v, df, R.reshape(B, 9), W, dtau, uh), dim=-1)
    R_bar = R @ exp_so3(obs.dt * W)
    if R_m is None:
        if case == "antipodal":
            R_m = R_bar @ _yaw(math.pi)
        else:
            R_m = R_bar if err_R is None else R_bar @ exp_so3(-err_R)
    y_p = p + obs.dt * v - err_p
    y = torch.cat((y_p, R_m.reshape(B, 9), rnd(B, 3)), dim=-1)
    psi = torch.tensor(DEFAULT_GAINS[12:18], dtype=F64) * (0.5 + 1.5 * torch.rand(B, 6, generator=gen, dtype=F64))
    return xh, u, y, psi


CASES = ("generic", "linear_zone", "far_outside", "fast_spin", "zero_rate", "zero_error", "hover",
         "yaw_plus_pi", "yaw_minus_pi", "antipodal", "fast_flight")


# finite differences (gradcheck) cost ~ batch × input width forward calls, so they run on one
# sample and skip cases that repeat another's code paths (mirror sign, exp's Taylor zone)
FD_CASES = ("generic", "linear_zone", "far_outside", "fast_spin", "zero_error", "antipodal", "fast_flight")


@pytest.mark.parametrize("motor_lag", (True, False), ids=("lag", "nolag"))
@pytest.mark.parametrize("case", CASES)
def test_observer_vjp(case, motor_lag):
    obs = ExtendedStateObserver(SIH_QUADX, DT, motor_lag=motor_lag)
    assert (obs.a_n < 0.5) if motor_lag else (obs.a_n == 1.0)
    assert obs.c_v > 0 and obs.c_W > 0   # the nominal drag and damping terms are exercised
    inputs = _inputs(obs, case)
    check_vjp(obs.step, obs.vjp, inputs, gradcheck=False)
    if case in FD_CASES:
        check_vjp(obs.step, obs.vjp, [t[:1] for t in inputs])


def test_observer_vjp_other_vehicle_and_dt():
    obs = ExtendedStateObserver(X500, 0.004)
    assert 0 < obs.a_n < 0.1 and obs.c_v == 0.5
    check_vjp(obs.step, obs.vjp, _inputs(obs, "generic", seed=3), gradcheck=False)


def test_lag_constant():
    """a_n = 1 − exp(−dt/τ_m); no lag (a_n = 1) with motor_lag=False or τ_m = 0."""
    assert ExtendedStateObserver(SIH_QUADX, DT).a_n == pytest.approx(1 - math.exp(-DT / SIH_QUADX.motor_tau), rel=1e-15)
    assert ExtendedStateObserver(SIH_QUADX, DT, motor_lag=False).a_n == 1.0
    no_tau = dataclasses.replace(SIH_QUADX, motor_tau=0.0)
    assert ExtendedStateObserver(no_tau, DT).a_n == 1.0


def test_without_lag_the_wrench_state_is_the_command():
    obs = ExtendedStateObserver(SIH_QUADX, DT, motor_lag=False)
    xh, u, y, psi = _inputs(obs, "generic")
    assert torch.equal(obs.step(xh, u, y, psi)[:, L.XH_U], u)
    g_xh, g_u, _, _ = obs.vjp(xh, u, y, psi, torch.randn(B, L.XH_DIM, dtype=F64))
    assert (g_xh[:, L.XH_U] == 0).all()


@pytest.mark.parametrize("case", ("zero_error", "hover"))
def test_zero_error_cases_hit_e_exactly_zero(case):
    """The e = 0 cases really sit at e = 0 (else they would not exercise the kink-free point)."""
    obs = ExtendedStateObserver(SIH_QUADX, DT)
    xh, u, y, psi = _inputs(obs, case)
    e_p = xh[:, L.XH_P] + DT * xh[:, L.XH_V] - y[:, L.Y_P]
    R_bar = L.mat(xh[:, L.XH_R]) @ exp_so3(DT * xh[:, L.XH_W])
    assert (e_p == 0).all()
    assert (attitude_error(R_bar, L.mat(y[:, L.Y_R])) == 0).all()


def test_fal_regimes_are_exercised():
    """The linear-zone / far cases land where their names say (slope ≈ 1 vs ≪ 1)."""
    s = ExtendedStateObserver(SIH_QUADX, DT).shape
    e_small, e_big = torch.tensor(1e-4, dtype=F64), torch.tensor(2.0, dtype=F64)
    assert abs(fal(e_small, s.alpha2, s.delta_p) / e_small - 1) < 1e-5
    assert fal(e_big, s.alpha2, s.delta_p) / e_big < 0.2


def _reference_step(obs, xh, u, y, psi):
    """The documented map written out term by term (regression reference for ``step``)."""
    dt, m, s, a = obs.dt, obs.m, obs.shape, obs.a_n
    v_ = obs.vehicle
    J = xh.new_tensor(v_.inertia)
    ge3 = xh.new_tensor((0.0, 0.0, v_.gravity))
    p, v, df = xh[:, L.XH_P], xh[:, L.XH_V], xh[:, L.XH_DF]
    R, W, dtau = L.mat(xh[:, L.XH_R]), xh[:, L.XH_W], xh[:, L.XH_DT]
    uh = xh[:, L.XH_U] + a * (u - xh[:, L.XH_U])
    f, tau = uh[:, :1], uh[:, 1:]
    b1, b2, b3, b4, b5, b6 = psi.unbind(-1)
    col = lambda t: t[:, None]  # noqa: E731
    e_p = p + dt * v - y[:, L.Y_P]
    p_n = p + dt * (v - col(b1) * e_p)
    v_n = v + dt * (ge3 - f * R[:, :, 2] / m - v_.drag * v / m + df / m
                    - col(b2) * fal(e_p, s.alpha1, s.delta_p))
    df_n = df - dt * m * col(b3) * fal(e_p, s.alpha2, s.delta_p)
    R_bar = R @ exp_so3(dt * W)
    e_R = attitude_error(R_bar, L.mat(y[:, L.Y_R]))
    R_n = R @ exp_so3(dt * (W - col(b4) * e_R))
    W_n = W + dt * ((tau + dtau - torch.cross(W, J * W, dim=-1) - v_.angular_damping * W) / J
                    - col(b5) * fal(e_R, s.alpha1, s.delta_R))
    dtau_n = dtau - dt * col(b6) * J * fal(e_R, s.alpha2, s.delta_R)
    return torch.cat((p_n, v_n, df_n, R_n.reshape(-1, 9), W_n, dtau_n, uh), dim=-1)


@pytest.mark.parametrize("motor_lag", (True, False), ids=("lag", "nolag"))
@pytest.mark.parametrize("case", ("generic", "far_outside", "hover", "fast_flight"))
def test_step_matches_documented_map(case, motor_lag):
    obs = ExtendedStateObserver(SIH_QUADX, DT, motor_lag=motor_lag)
    inputs = _inputs(obs, case)
    out = obs.step(*inputs)
    assert out.shape == (B, L.XH_DIM) == (B, 28)
    torch.testing.assert_close(out, _reference_step(obs, *inputs), rtol=1e-13, atol=1e-13)


def test_hover_is_a_fixed_point():
    """At hover with zero errors and the lagged wrench equal to the hover command, the
    estimate only integrates its (zero) velocity: the nominal model balances exactly."""
    obs = ExtendedStateObserver(SIH_QUADX, DT)
    xh, u, y, psi = _inputs(obs, "hover")
    out = obs.step(xh, u, y, psi)
    torch.testing.assert_close(out, xh, rtol=0, atol=1e-15)


def test_vjp_float32_runs():
    obs = ExtendedStateObserver(SIH_QUADX, DT)
    inputs = [t.float() for t in _inputs(obs, "generic")]
    g = obs.vjp(*inputs, torch.ones(B, L.XH_DIM))
    assert all(t.dtype == torch.float32 and torch.isfinite(t).all() for t in g)


def test_first_call_in_inference_mode_does_not_break_autograd():
    """The cached constants must not be inference tensors (a later tracked call saves them)."""
    obs = ExtendedStateObserver(SIH_QUADX, DT)
    inputs = _inputs(obs, "generic")
    with torch.inference_mode():
        obs.step(*inputs)
    leaves = [t.clone().requires_grad_(True) for t in inputs]
    obs.step(*leaves).sum().backward()
