"""PX4's rate loop in the training model (``px4_rate_loop.py``): the plant's hand-written VJP
against autograd and finite differences (float64), its pieces against PX4's and the bridge's
own formulas, and the whole loop with the option on against plain autograd."""
from __future__ import annotations

import math

import pytest
import torch
from vjp_check import check_vjp

from conftest import make_inputs
from metatune_torch import layout as L
from metatune_torch.adjoint import adjoint_loss
from metatune_torch.closed_loop import ClosedLoop, closed_loop_step, flight_modules, loop_settings
from metatune_torch.dynamics import QuadrotorDynamics
from metatune_torch.gain_sources import PolicyGains
from metatune_torch.gains import GainBounds
from metatune_torch.policy import GainPolicy, metatune_features
from metatune_torch.px4_rate_loop import (PX4RateLoop, PX4RatePlant, PX4Tasks, fractional_delay_weights,
                                          lowpass2p_coefficients, lowpass2p_step, px4_gain_bounds, px4_tasks,
                                          torque_scale)
from metatune_torch.rollout import autograd_loss, rollout
from metatune_torch.tasks import TaskDistribution
from metatune_torch.vehicles import SIH_QUADX

DT = torch.float64
PX4_GAINS = (6.0, 6.0, 8.0, 4.0, 4.0, 5.0, 4.0, 4.0, 2.0, 0.8, 0.8, 0.2) + (30.0, 300.0, 1000.0) * 2


def px4_gains(B, J, seed=1):
    """Gains inside PX4's k_Ω range (k_Ω,z <= 0.24), perturbed per task and interval."""
    g = torch.Generator().manual_seed(seed)
    base = torch.tensor(PX4_GAINS, dtype=DT)
    return base * (1 + 0.15 * torch.rand(B, J, 18, generator=g, dtype=DT))


def plant_inputs(B=2, latched=False, seed=0, W_off=0.3):
    """(x, u, d, Ω̂, k_Ω, n_g) for the PX4 plant: a randomised task's state with a moving
    filter state, a command, Ω̂ off the true rate so that PX4's damping acts."""
    g = torch.Generator().manual_seed(seed)
    x0, xh0, ref, dist, noise = make_inputs(B=B, N=3, seed=seed)
    x = x0.clone()
    x[:, L.X_W] += 0.5 * torch.randn(B, 3, generator=g, dtype=DT)
    for sl in (L.X_GYRO_F, L.X_GYRO_S1, L.X_GYRO_S2):
        x[:, sl] = x[:, L.X_W] + 0.2 * torch.randn(B, 3, generator=g, dtype=DT)
    if latched:
        x[:, L.X_RATE_SET] = 1.0
        x[:, L.X_RATE_GAIN] = torch.tensor([0.6, 0.9, 0.15], dtype=DT) * (1 + 0.2 * torch.rand(B, 3, generator=g,
                                                                                            dtype=DT))
    u = torch.cat((9.0 + torch.randn(B, 1, generator=g, dtype=DT),
                   0.2 * torch.randn(B, 3, generator=g, dtype=DT) * torch.tensor([1.0, 1.0, 0.1], dtype=DT)), -1)
    W_hat = x[:, L.X_W] + W_off * torch.randn(B, 3, generator=g, dtype=DT)
    k_W = torch.tensor([0.8, 0.7, 0.2], dtype=DT) * (1 + 0.2 * torch.rand(B, 3, generator=g, dtype=DT))
    n_g = 0.1 * torch.randn(B, 3, generator=g, dtype=DT)
    return [x, u, dist[:, 0], W_hat, k_W, n_g]


@pytest.mark.parametrize("cfg,latched", [
    (PX4RateLoop(), False),
    (PX4RateLoop(), True),
    (PX4RateLoop(rate_hz=600.0), False),                         # 3 rate-loop substeps per control step
    (PX4RateLoop(rate_hz=400.0, gyro_cutoff_hz=0.0, normalised_actuators=False), True),   # no filter
    (PX4RateLoop(max_rate_sp=0.5), False),                       # the bridge's setpoint clamp binds
])
def test_plant_vjp_matches_autograd_and_finite_differences(cfg, latched):
    plant = PX4RatePlant(QuadrotorDynamics(SIH_QUADX, 0.005), cfg)
    ins = plant_inputs(latched=latched)
    if cfg.max_rate_sp < 1:
        ins[1][:, 1:] *= 5  # a torque that asks for more than 0.5 rad/s beyond Ω̂ on some axes
        lo, hi = (torch.tensor(b, dtype=DT) for b in plant.cfg.rate_gain_bounds(SIH_QUADX))
        pre = ins[3] + ins[1][:, 1:] / ins[4].clamp(lo, hi)
        assert (pre.abs() > cfg.max_rate_sp).any() and (pre.abs() < cfg.max_rate_sp).any()
    check_vjp(plant.step, plant.vjp, ins)


def test_rate_gain_set_from_k_omega_in_range_and_held():
    plant = PX4RatePlant(QuadrotorDynamics(SIH_QUADX, 0.005))
    x, u, d, W_hat, k_W, n_g = plant_inputs()
    k_W[0, 2] = 0.5                    # above PX4's yaw range (MC_YAWRATE_P <= 0.6: 0.24 N·m·s/rad)
    x1 = plant.step(x, u, d, W_hat, k_W, n_g)
    lo, hi = plant.cfg.rate_gain_bounds(SIH_QUADX)
    assert math.isclose(float(x1[0, L.X_RATE_GAIN][2]), hi[2], rel_tol=1e-15)
    torch.testing.assert_close(x1[1:, L.X_RATE_GAIN], k_W[1:], rtol=0, atol=0)
    assert (x1[:, L.X_RATE_SET] == 1).all()
    # held: a later k_Ω (a schedule's or the policy's next gains) changes nothing in PX4
    x2a = plant.step(x1, u, d, W_hat, k_W, n_g)
    x2b = plant.step(x1, u, d, W_hat, 2 * k_W, n_g)
    torch.testing.assert_close(x2a, x2b, rtol=0, atol=0)
    # the clamped axis passes no gradient to k_Ω, the others do
    gx, gu, gd, gW, gk, gn = plant.vjp(x, u, d, W_hat, k_W, n_g, torch.randn(x1.shape, dtype=DT))
    assert gk[0, 2] == 0 and (gk[1:] != 0).all()


def test_pieces_are_the_bridges():
    px4 = pytest.importorskip("px4_bridge.px4")
    from px4_bridge import params
    assert tuple(px4.PARAMS[n].lo or 0.0 for n in params.RATE_P) == PX4RateLoop().p_rate_lo
    assert tuple(px4.PARAMS[n].hi for n in params.RATE_P) == PX4RateLoop().p_rate_hi
    assert torque_scale(SIH_QUADX) == pytest.approx(tuple(params.torque_scale(SIH_QUADX)), rel=1e-15)
    b = params.mc_gain_bounds(SIH_QUADX, "rates")
    lo, hi = PX4RateLoop().rate_gain_bounds(SIH_QUADX)
    assert lo == pytest.approx(tuple(b.kW_lo), rel=1e-15) and hi == pytest.approx(tuple(b.kW_hi), rel=1e-15)
    gb = px4_gain_bounds(GainBounds.default(), SIH_QUADX)
    assert gb.lo[9:12] == pytest.approx((0.028284, 0.028284, 0.004), abs=1e-6)
    assert gb.hi[9:12] == pytest.approx((1.41421, 1.69706, 0.24), abs=1e-5)
    assert gb.lo[:9] == GainBounds.default().lo[:9] and gb.hi[12:] == GainBounds.default().hi[12:]


def test_torque_is_the_bridges_rate_setpoint_through_px4s_rate_p():
    """The plant's rotor command is K∘(Ω_sp − Ω_f) with Ω_sp exactly the bridge's
    ``setpoints.rates_setpoint`` (one vehicle at a time, as the bridge sends it)."""
    setpoints = pytest.importorskip("px4_bridge.setpoints")
    cfg = PX4RateLoop(normalised_actuators=False)
    base = QuadrotorDynamics(SIH_QUADX, 0.005)
    plant = PX4RatePlant(base, cfg)
    x, u, d, W_hat, k_W, n_g = plant_inputs(latched=True)
    u[:, 1:] *= 8   # some setpoints past the 10 rad/s clamp
    K = x[:, L.X_RATE_GAIN]
    tau_px4 = []
    for b in range(x.shape[0]):
        rates, thr = setpoints.rates_setpoint(u[b:b + 1], W_hat[b].numpy(), K[b].numpy(), SIH_QUADX, cfg.max_rate_sp)
        tau_px4.append(K[b] * (torch.as_tensor(rates) - x[b, L.X_GYRO_F]))
        assert math.isclose(thr * 4 * SIH_QUADX.max_rotor_thrust, float(u[b, 0]), rel_tol=1e-12)
    u_px4 = torch.cat((u[:, :1], torch.stack(tau_px4)), -1)
    nb = L.X_BUF.stop
    torch.testing.assert_close(plant.step(x, u, d, W_hat, k_W, n_g)[:, :nb], base.step(x, u_px4, d)[:, :nb],
                               rtol=1e-13, atol=1e-13)


def test_equals_direct_torque_when_px4s_gyro_agrees_with_the_estimate():
    """τ_applied = τ + K∘(Ω̂ − Ω_f): with Ω_f = Ω̂ and nominal rotors PX4 applies the companion's τ."""
    base = QuadrotorDynamics(SIH_QUADX, 0.005)
    plant = PX4RatePlant(base, PX4RateLoop())
    x, u, d, W_hat, k_W, n_g = plant_inputs(latched=True)
    x[:, L.X_TMAX] = SIH_QUADX.max_rotor_thrust
    x[:, L.X_GYRO_F] = W_hat
    torch.testing.assert_close(plant.step(x, u, d, W_hat, k_W, n_g)[:, :L.X_BUF.stop],
                               base.step(x, u, d)[:, :L.X_BUF.stop], rtol=1e-12, atol=1e-12)


def _px4_lowpass2p(sample_hz, cutoff_hz, samples):
    """A line-by-line port of PX4's math::LowPassFilter2p (v1.16.0: set_cutoff_frequency,
    reset, apply), the reference for the model's scaled form."""
    fr = sample_hz / cutoff_hz
    ohm = math.tan(math.pi / fr)
    c = 1.0 + 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm
    b0 = ohm * ohm / c
    b1, b2 = 2.0 * b0, b0
    a1 = 2.0 * (ohm * ohm - 1.0) / c
    a2 = (1.0 - 2.0 * math.cos(math.pi / 4.0) * ohm + ohm * ohm) / c
    d1 = d2 = samples[0] / (b0 + b1 + b2)  # reset(sample)
    out = []
    for s in samples:
        d0 = s - d1 * a1 - d2 * a2
        out.append(d0 * b0 + d1 * b1 + d2 * b2)
        d2, d1 = d1, d0
    return out


def test_gyro_filter_is_px4s_lowpass2p():
    g = torch.Generator().manual_seed(0)
    xs = (0.3 + torch.randn(200, generator=g, dtype=DT)).tolist()
    ref = _px4_lowpass2p(200.0, 40.0, xs)
    coef = lowpass2p_coefficients(200.0, 40.0)
    s1 = s2 = torch.tensor(xs[0], dtype=DT)
    got = []
    for v in xs:
        out, s1, s2 = lowpass2p_step(coef, s1, s2, torch.tensor(v, dtype=DT))
        got.append(float(out))
    assert max(abs(a - b) for a, b in zip(got, ref)) < 1e-12
    # a constant input leaves a filter at rest there; PX4 disables it at cutoff 0 or >= fs/2
    c = torch.tensor(0.7, dtype=DT)
    assert all(abs(float(t) - 0.7) < 1e-15 for t in lowpass2p_step(coef, c, c, c))
    assert lowpass2p_coefficients(200.0, 0.0) is None and lowpass2p_coefficients(200.0, 100.0) is None
    # ... and it is a real low-pass: a 90 Hz tone comes out far weaker than a 2 Hz one
    t = torch.arange(400, dtype=DT) / 200.0

    def gain(f):
        xs = torch.sin(2 * math.pi * f * t).tolist()
        return max(abs(v) for v in _px4_lowpass2p(200.0, 40.0, xs)[200:])
    assert gain(2.0) > 0.99 and gain(90.0) < 0.1


@pytest.mark.parametrize("J", [1, 3])
def test_whole_loop_adjoint_equals_autograd(J):
    loop = ClosedLoop.default(px4_rate_loop=PX4RateLoop())
    x0, xh0, ref, dist, noise = make_inputs(B=3, N=300, kind="figure8")
    leaves = [t.clone().requires_grad_() for t in (px4_gains(3, J), x0, xh0, dist, noise)]
    w = torch.tensor([1.0, 0.5, 2.0], dtype=DT)
    la, ro = adjoint_loss(loop, leaves[0], leaves[1], leaves[2], ref, leaves[3], leaves[4])
    assert not ro.crashed.any()
    ga = torch.autograd.grad((w * la).sum(), leaves)
    lb = autograd_loss(loop, leaves[0], leaves[1], leaves[2], ref, leaves[3], leaves[4])
    gb = torch.autograd.grad((w * lb).sum(), leaves)
    assert torch.allclose(la, lb, rtol=1e-12, atol=0)
    for name, a, b in zip(("gains", "x0", "xh0", "dist", "noise"), ga, gb):
        err = ((a - b).abs().max() / b.abs().max()).item()
        assert err < 1e-9, f"{name}: relative error {err:.2e}"
    # the rate gain PX4 holds is the first interval's k_Ω, whatever the later ones are
    torch.testing.assert_close(ro.x[:, -1, L.X_RATE_GAIN], leaves[0].detach()[:, 0, L.G_KW], rtol=0, atol=0)
    # and the gyro noise (the rate channel of the noise sequence) really reaches the loss
    assert ga[4][..., L.N_W].abs().max() > 0 and (ga[4][:, 0] == 0).all()


def test_whole_loop_gradcheck():
    loop = ClosedLoop.default(px4_rate_loop=PX4RateLoop(rate_hz=400.0))
    x0, xh0, ref, dist, noise = make_inputs(B=2, N=8)
    gains = px4_gains(2, 2).requires_grad_()
    fn = lambda th: adjoint_loss(loop, th, x0, xh0, ref, dist, noise)[0]  # noqa: E731
    assert torch.autograd.gradcheck(fn, (gains,), eps=1e-6, atol=1e-8, rtol=1e-6)


def test_policy_gradient_equals_autograd():
    loop = ClosedLoop.default(px4_rate_loop=PX4RateLoop())
    bounds = px4_gain_bounds(GainBounds.default(), SIH_QUADX)
    torch.manual_seed(0)
    pol = GainPolicy(bounds=bounds, init_gains=PX4_GAINS, init_scale=0.05).double()
    src = PolicyGains(pol, metatune_features, period_steps=10)
    x0, xh0, ref, dist, noise = make_inputs(B=2, N=60, kind="circle_2d", speed=2.0)
    la, ro = adjoint_loss(loop, src, x0, xh0, ref, dist, noise)
    ga = torch.autograd.grad(la.sum(), src.params())
    gb = torch.autograd.grad(autograd_loss(loop, src, x0, xh0, ref, dist, noise).sum(), src.params())
    assert not ro.crashed.any() and ro.gains.std(1).max() > 0
    for a, b in zip(ga, gb):
        assert ((a - b).abs().max() / b.abs().max()) < 1e-9


def test_the_option_changes_the_flight_and_travels_in_the_loop_settings():
    x0, xh0, ref, dist, noise = make_inputs(B=2, N=200, kind="circle_3d")
    g = px4_gains(2, 1)
    plain, px4 = ClosedLoop.default(), ClosedLoop.default(px4_rate_loop=PX4RateLoop())
    a, b = rollout(plain, g, x0, xh0, ref, dist, noise), rollout(px4, g, x0, xh0, ref, dist, noise)
    assert (a.x[:, -1, :3] - b.x[:, -1, :3]).abs().max() > 1e-4
    # the companion's side is unchanged: the same u from the same estimate
    u = closed_loop_step(px4, b.x[:, 5], b.xh[:, 5], ref[:, 5], dist[:, 5], noise[:, 6], g[:, 0])[0]
    torch.testing.assert_close(u, b.u[:, 5], rtol=0, atol=0)
    s = loop_settings(px4)
    assert s["px4_rate_loop"] == PX4RateLoop().to_dict() and loop_settings(plain)["px4_rate_loop"] is None
    assert PX4RateLoop.from_dict(s["px4_rate_loop"]) == PX4RateLoop()
    obs, ctl, _ = flight_modules(SIH_QUADX, 0.005, px4.observer.shape, s)
    assert type(obs) is type(px4.observer) and type(ctl) is type(px4.controller)
    with pytest.raises(ValueError, match="loop.px4_rate_loop: unknown inner_loop setting"):
        flight_modules(SIH_QUADX, 0.005, px4.observer.shape, {**s, "px4_rate_loop": {"rate": 1}})


def test_px4_tasks_draw_delays_and_gyro_noise_per_task():
    cfg = PX4RateLoop(latency_ms=(4.0, 12.0), gyro_noise=(0.14, 0.07, 0.03), gyro_noise_scale=(1.0, 1.0))
    base = TaskDistribution(duration=1.0, kinds=("circle_2d",))
    dist = PX4Tasks(base, cfg)
    a, plain = dist.sample(16, seed=3), base.sample(16, seed=3)
    assert dist.n_steps == 200
    b = px4_tasks(plain, cfg, seed=3)  # deterministic per seed
    torch.testing.assert_close(a.noise, b.noise, rtol=0, atol=0)
    torch.testing.assert_close(a.x0, b.x0, rtol=0, atol=0)
    w = a.x0[:, L.X_DELAY_W]
    assert torch.allclose(w.sum(-1), torch.ones(16, dtype=DT)) and (w >= 0).all()
    delay_ms = (w * torch.arange(L.MAX_DELAY + 1, dtype=DT)).sum(-1) * 5.0
    assert delay_ms.min() >= 4.0 - 1e-9 and delay_ms.max() <= 12.0 + 1e-9 and delay_ms.std() > 1.0
    std = a.noise[..., L.N_W].reshape(-1, 3).std(0)
    torch.testing.assert_close(std, torch.tensor(cfg.gyro_noise, dtype=DT), rtol=0.03, atol=0)
    # the estimate's noise (position, attitude) and everything else is the task's own
    torch.testing.assert_close(a.noise[..., :6], plain.noise[..., :6], rtol=0, atol=0)
    keep = torch.ones(L.X_DIM, dtype=torch.bool)
    keep[L.X_DELAY_W] = False
    torch.testing.assert_close(a.x0[:, keep], plain.x0[:, keep], rtol=0, atol=0)
    torch.testing.assert_close(fractional_delay_weights(torch.tensor([0.0, 2.4, 4.0], dtype=DT)),
                               torch.tensor([[1, 0, 0, 0, 0], [0, 0, 0.6, 0.4, 0], [0, 0, 0, 0, 1]], dtype=DT))
    with pytest.raises(ValueError, match="latency_ms must lie within"):
        px4_tasks(a, PX4RateLoop(latency_ms=(4.0, 25.0)))


@pytest.mark.parametrize("kw,match", [
    (dict(rate_hz=300.0), "whole number"),
    (dict(rate_hz=-1.0), "rate_hz must be"),
    (dict(gyro_cutoff_hz=float("nan")), "gyro_cutoff_hz"),
    (dict(p_rate_lo=(0.6, 0.01, 0.0)), "p_rate_lo must be < p_rate_hi"),
    (dict(latency_ms=(5.0, 1.0)), "latency_ms"),
    (dict(gyro_noise=(0.1, 0.1)), "gyro_noise must be 3"),
])
def test_bad_settings_name_the_field(kw, match):
    with pytest.raises(ValueError, match=match):
        PX4RatePlant(QuadrotorDynamics(SIH_QUADX, 0.005), PX4RateLoop(**kw))
