"""The compiled engine gives the eager engine's numbers (float64, small shapes).

Compiling the four graphs (step, step_vjp, steps, steps_vjp) takes minutes on a cold
inductor cache and ~30 s warm, so those tests run only with ``METATUNE_TEST_COMPILED=1``;
the checks that need no compilation always run.
"""
from __future__ import annotations

import os

import pytest
import torch

from conftest import make_inputs
from metatune_torch import layout as L
from metatune_torch.adjoint import adjoint_loss
from metatune_torch.closed_loop import ClosedLoop, closed_loop_step, closed_loop_step_vjp
from metatune_torch.engines import make_engine
from metatune_torch.gains import default_gains
from metatune_torch.rollout import rollout

needs_compile = pytest.mark.skipif(os.environ.get("METATUNE_TEST_COMPILED") != "1",
                                   reason="compiles inductor graphs (minutes cold); set METATUNE_TEST_COMPILED=1")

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
def test_adjoint_loss_compiled_equals_eager(loop, traj):
    x0, xh0, ref, dist, noise = traj["inputs"]
    results = {}
    for path in ("eager", "compiled"):
        gains = traj["gains"].clone().requires_grad_()
        r = ref.clone().requires_grad_()
        loss, _ = adjoint_loss(loop, gains, x0, xh0, r, dist, noise, path=path)
        g_gains, g_ref = torch.autograd.grad(loss.sum(), (gains, r))
        results[path] = (loss.detach(), g_gains, g_ref)
    assert_close(results["compiled"], results["eager"], "adjoint_loss")
