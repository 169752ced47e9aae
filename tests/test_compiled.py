"""The compiled engine gives the eager engine's numbers (float64, small shapes).

All tests share one loop and so one engine: two graphs (the closed-loop step and the
adjoint step at B = 3, float64) are compiled once for the module, about a minute cold on
two cores and seconds on a warm inductor cache. Checked: each compiled step and sweep
against the eager engine, ``adjoint_loss(..., path="compiled")`` against the eager adjoint
and plain autograd, the policy path's chunked sweeps, and the refusals.
"""
from __future__ import annotations

import os
import shutil

import pytest
import torch

AVX512 = torch.backends.cpu.get_cpu_capability() == "AVX512"

from conftest import make_inputs
from metatune_torch import layout as L
from metatune_torch.adjoint import adjoint_loss
from metatune_torch.closed_loop import ClosedLoop, closed_loop_step, closed_loop_step_vjp
from metatune_torch.engines import make_engine
from metatune_torch.gain_sources import PolicyGains
from metatune_torch.gains import default_gains
from metatune_torch.policy import GainPolicy, metatune_features
from metatune_torch.rollout import autograd_loss, rollout

# every compiling test shares the module's loop, hence one engine and its two graphs
needs_compile = pytest.mark.skipif(shutil.which(os.environ.get("CXX", "g++")) is None,
                                   reason="no C++ compiler for inductor")

B, N = 3, 8
RTOL = 1e-12


def assert_close(actual, expected, what):
    for i, (a, e) in enumerate(zip(actual, expected)):
        scale = e.abs().max().clamp(min=1e-30)
        err = ((a - e).abs().max() / scale).item()
        assert err <= RTOL, f"{what}[{i}]: relative error {err:.2e}"


@pytest.fixture(scope="module")
def loop():
    return ClosedLoop.default()


@pytest.fixture(scope="module")
def engine(loop):
    return make_engine(loop, "compiled")


@pytest.fixture(scope="module")
def traj(loop):
    """A short eager rollout (float64) and the per-step arguments of the step functions."""
    x0, xh0, ref, dist, noise = make_inputs(B=B, N=N)
    gains = default_gains(B, 2)
    gains[:, 1] *= 1.1
    ro = rollout(loop, gains, x0, xh0, ref, dist, noise)
    G = gains[:, torch.arange(N) * 2 // N]  # (B, N, 18) per step
    g = torch.Generator().manual_seed(1)
    w = torch.rand(B, generator=g, dtype=torch.float64)
    lam_x = torch.randn(B, L.X_DIM, generator=g, dtype=torch.float64)
    lam_xh = torch.randn(B, L.XH_DIM, generator=g, dtype=torch.float64)
    return dict(inputs=(x0, xh0, ref, dist, noise), gains=gains, ro=ro, G=G, w=w, lam=(lam_x, lam_xh))


def vjp_series(t):
    ro, (_, _, ref, dist, noise) = t["ro"], t["inputs"]
    return (ro.x[:, :N], ro.xh[:, :N], ro.u, ro.y[:, 1:], ro.x[:, 1:], ref, dist, noise[:, 1:], t["G"])


def test_engine_is_cached_on_the_loop(loop):
    e = make_engine(loop, "compiled")
    assert e is make_engine(loop, "compiled") and e.name == "compiled" and e.loop is loop


def test_refuses_autograd_graphs(engine, traj):
    x0, xh0, ref, dist, noise = traj["inputs"]
    x = x0.clone().requires_grad_()
    with pytest.raises(RuntimeError, match="path='eager'"):
        engine.step(x, xh0, ref[:, 0], dist[:, 0], noise[:, 1], traj["G"][:, 0])
    G = traj["G"].clone().requires_grad_()
    with pytest.raises(RuntimeError, match="path='eager'"):
        engine.steps(x0, xh0, ref, dist, noise[:, 1:], G)


def test_missing_compiler_names_the_eager_path(monkeypatch):
    from metatune_torch.compiled import CompiledEngine
    monkeypatch.setenv("CXX", "no-such-compiler-metatune")
    with pytest.raises(RuntimeError, match="path='eager'"):
        CompiledEngine(ClosedLoop.default())


@needs_compile
def test_step_matches_eager(loop, engine, traj):
    x0, xh0, ref, dist, noise = traj["inputs"]
    ro, G = traj["ro"], traj["G"]
    for k in (0, N - 1):
        args = (ro.x[:, k], ro.xh[:, k], ref[:, k], dist[:, k], noise[:, k + 1], G[:, k])
        assert_close(engine.step(*args), closed_loop_step(loop, *args), f"step k={k}")


@needs_compile
def test_step_vjp_matches_eager(loop, engine, traj):
    series = vjp_series(traj)
    for k in (0, N - 1):
        args = (*(t[:, k] for t in series), traj["w"], *traj["lam"])
        assert_close(engine.step_vjp(*args), closed_loop_step_vjp(loop, *args), f"step_vjp k={k}")


@needs_compile
def test_steps_match_eager_rollout(engine, traj):
    x0, xh0, ref, dist, noise = traj["inputs"]
    ro = traj["ro"]
    u, ell, x, y, xh = engine.steps(x0, xh0, ref, dist, noise[:, 1:], traj["G"])
    assert_close((u, ell, x, y, xh), (ro.u, ro.ell, ro.x[:, 1:], ro.y[:, 1:], ro.xh[:, 1:]), "steps")


@needs_compile
def test_steps_vjp_matches_eager_sweep(loop, engine, traj):
    series = vjp_series(traj)
    out = engine.steps_vjp(*series, traj["w"], *traj["lam"])
    lam_x, lam_xh = traj["lam"]
    per_step = [None] * N
    for k in range(N - 1, -1, -1):
        lam_x, lam_xh, *grads = closed_loop_step_vjp(loop, *(t[:, k] for t in series), traj["w"], lam_x, lam_xh)
        per_step[k] = grads
    expected = (lam_x, lam_xh, *(torch.stack(gs, 1) for gs in zip(*per_step)))
    assert_close(out, expected, "steps_vjp")


@needs_compile
def test_adjoint_loss_compiled_equals_eager_and_autograd(loop, traj):
    x0, xh0, ref, dist, noise = traj["inputs"]
    results = {}
    for path in ("eager", "compiled", "autograd"):
        gains = traj["gains"].clone().requires_grad_()
        r = ref.clone().requires_grad_()
        n = noise.clone().requires_grad_()
        if path == "autograd":
            loss = autograd_loss(loop, gains, x0, xh0, r, dist, n)
        else:
            loss, ro = adjoint_loss(loop, gains, x0, xh0, r, dist, n, path=path)
            assert not ro.crashed.any()
        results[path] = (loss.detach(), *torch.autograd.grad(loss.sum(), (gains, r, n)))
    assert_close(results["compiled"], results["eager"], "adjoint_loss compiled vs eager")
    for a, e in zip(results["compiled"], results["autograd"]):
        assert ((a - e).abs().max() / e.abs().max()).item() < 1e-9


@needs_compile
def test_policy_chunks_compiled_equal_eager(loop):
    """A policy updated every 3 steps over 7 steps: sweeps of 3, 3 and 1 steps (the last
    one padded to two inside the engine), then one adjoint sweep over all 7."""
    x0, xh0, ref, dist, noise = make_inputs(B=B, N=7)
    torch.manual_seed(0)
    src = PolicyGains(GainPolicy(init_scale=0.05).double(), metatune_features, period_steps=3)
    results = {}
    for path in ("eager", "compiled"):
        loss, ro = adjoint_loss(loop, src, x0, xh0, ref, dist, noise, path=path)
        results[path] = (loss.detach(), ro.x, ro.gains, *torch.autograd.grad(loss.sum(), src.params()))
    assert_close(results["compiled"], results["eager"], "policy path compiled vs eager")


def test_loop_fingerprint_sees_configuration_changes():
    """The compiled graphs bake the loop's constants in; the fingerprint in their cache key
    must change with any of them and stay put otherwise."""
    from dataclasses import replace

    from metatune_torch.compiled import _fingerprint
    from metatune_torch.vehicles import SIH_QUADX

    base = _fingerprint(ClosedLoop.default())
    assert base == _fingerprint(ClosedLoop.default())
    assert base != _fingerprint(ClosedLoop.default(vehicle=replace(SIH_QUADX, mass=SIH_QUADX.mass * 1.1)))
    assert base != _fingerprint(ClosedLoop.default(dt=0.01))
    assert base != _fingerprint(ClosedLoop.default(motor_lag=False))
    loop = ClosedLoop.default()
    loop.controller.m = loop.controller.m + 0.1  # an edit after construction counts too
    assert base != _fingerprint(loop)


@needs_compile
def test_one_kernel_serves_every_batch_size(loop, engine):
    """B is an argument of the C++ sweep kernels: a new batch size (11, not a multiple of the
    vector width, so the masked tail lanes run) compiles nothing (AVX-512) and still gives the
    eager numbers, rollout and gradient, float64 and (loosely) float32 (every CPU)."""
    for dtype, tol in ((torch.float64, RTOL), (torch.float32, 2e-5)):
        x0, xh0, ref, dist, noise = make_inputs(B=11, N=N, dtype=dtype)
        gains = default_gains(11, 1, dtype)
        results = {}
        for path in ("eager", "compiled"):
            if dtype == torch.float64 and path == "compiled":
                before = len(engine._graphs)
            g = gains.clone().requires_grad_()
            loss, ro = adjoint_loss(loop, g, x0, xh0, ref, dist, noise, path=path)
            results[path] = (loss.detach(), ro.x, *torch.autograd.grad(loss.sum(), g))
            # only the C++ sweep kernels take B as an argument; without AVX-512 the engine's
            # per-step inductor graphs are specialised on B (the numbers must agree all the same)
            if dtype == torch.float64 and path == "compiled" and AVX512:
                assert len(engine._graphs) == before, "a new batch size compiled a new kernel"
        for i, (a, e) in enumerate(zip(results["compiled"], results["eager"])):
            err = ((a - e).abs().max() / e.abs().max()).item()
            assert err <= tol, f"{dtype} [{i}]: relative error {err:.2e}"


@needs_compile
def test_per_step_graphs_where_no_kernel_can_be_written(monkeypatch):
    """Where the C++ kernel cannot be written (an op it has no form for, no AVX-512) the
    engine falls back to inductor graphs of one step each; they give the eager numbers too."""
    from metatune_torch import compiled
    from metatune_torch.compiled_lanes import NotLanes

    def refuse(*a, **k):
        raise NotLanes("refused by the test")

    monkeypatch.setattr(compiled, "_SweepKernel", refuse)
    loop = ClosedLoop.default()  # its own engine, nothing cached
    x0, xh0, ref, dist, noise = make_inputs(B=B, N=5)
    gains = default_gains(B, 1)
    results = {}
    for path in ("eager", "compiled"):
        g = gains.clone().requires_grad_()
        loss, ro = adjoint_loss(loop, g, x0, xh0, ref, dist, noise, path=path)
        results[path] = (loss.detach(), ro.x, ro.u, ro.ell, *torch.autograd.grad(loss.sum(), g))
    graphs = make_engine(loop, "compiled")._graphs
    assert all(v is None for k, v in graphs.items() if k[0] == "sweep")  # no kernel was made
    assert {k[0] for k in graphs} >= {"closed_loop_step", "closed_loop_step_vjp"}  # the per-step graphs ran
    assert_close(results["compiled"], results["eager"], "per-step graphs vs eager")
