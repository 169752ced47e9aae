"""The compiled engine with PX4's rate loop in the plant (``px4_rate_loop.PX4RatePlant``)
gives the eager engine's numbers (float64), and the loop fits the lane rewrite and the C++
sweep kernel's ops (so on AVX-512 it runs as a sweep kernel, not the inductor fallback)."""
from __future__ import annotations

import os
import shutil

import pytest
import torch

from conftest import make_inputs
from metatune_torch import layout as L
from metatune_torch.adjoint import adjoint_loss
from metatune_torch.closed_loop import ClosedLoop, closed_loop_step, closed_loop_step_vjp
from metatune_torch.compiled import _UnrollSmallMatmuls, _fm
from metatune_torch.engines import make_engine
from metatune_torch.px4_rate_loop import PX4RateLoop
from metatune_torch.rollout import rollout
from metatune_torch.sweep_kernel import sweep_source
from test_vjp_px4_rate_loop import px4_gains

needs_compile = pytest.mark.skipif(shutil.which(os.environ.get("CXX", "g++")) is None,
                                   reason="no C++ compiler for inductor")
# With AVX-512 the engine builds the C++ sweep kernels (seconds); elsewhere it compiles inductor
# graphs of this loop, which took 21 min cold on the project's loaded 2-core VM (the equality held):
# too slow for every run of the suite, so there it runs on request (METATUNE_INDUCTOR_TESTS=1)
needs_kernel = pytest.mark.skipif(torch.backends.cpu.get_cpu_capability() != "AVX512"
                                  and os.environ.get("METATUNE_INDUCTOR_TESTS") != "1",
                                  reason="no AVX-512: inductor fallback compiles for ~20 min (set "
                                         "METATUNE_INDUCTOR_TESTS=1 to run it)")
B, N = 3, 8


@pytest.fixture(scope="module")
def loop():
    return ClosedLoop.default(px4_rate_loop=PX4RateLoop())


def rel(a, b):
    return ((a - b).abs().max() / b.abs().max().clamp(min=1e-30)).item()


def test_step_functions_fit_the_lane_rewrite_and_the_sweep_kernel(loop):
    x0, xh0, ref, dist, noise = make_inputs(B=B, N=2)
    gains = px4_gains(B, 1)[:, 0]
    eng = make_engine(loop, "compiled")
    ro = rollout(loop, gains[:, None], x0, xh0, ref, dist, noise)
    w = torch.ones(B, dtype=torch.float64)
    lam = (torch.randn(B, L.X_DIM, dtype=torch.float64), torch.randn(B, L.XH_DIM, dtype=torch.float64))
    for fn, args in ((closed_loop_step, (x0, xh0, ref[:, 0], dist[:, 0], noise[:, 1], gains)),
                     (closed_loop_step_vjp, (ro.x[:, 0], ro.xh[:, 0], ro.u[:, 0], ro.y[:, 1], ro.x[:, 1], ref[:, 0],
                                             dist[:, 0], noise[:, 1], gains, w, *lam))):
        args = tuple(a.detach().contiguous() for a in args)
        with torch.no_grad():
            fn(loop, *args)
            with _UnrollSmallMatmuls():
                gm = eng._lane_graph(fn, args, [_fm(a) for a in args])   # NotLanes if an op does not fit
        assert sweep_source(gm, torch.float64)                            # ... or has no C++ form


@needs_compile
@needs_kernel
def test_compiled_adjoint_equals_eager(loop):
    x0, xh0, ref, dist, noise = make_inputs(B=B, N=N)
    gains = px4_gains(B, 2).requires_grad_()
    la, ra = adjoint_loss(loop, gains, x0, xh0, ref, dist, noise, path="eager")
    ga = torch.autograd.grad(la.sum(), gains)[0]
    lc, rc = adjoint_loss(loop, gains, x0, xh0, ref, dist, noise, path="compiled")
    gc = torch.autograd.grad(lc.sum(), gains)[0]
    assert rel(lc, la) < 1e-12 and rel(gc, ga) < 1e-12
    assert rel(rc.x, ra.x) < 1e-12 and rel(rc.xh, ra.xh) < 1e-12
    # the compiled run carries PX4's block: the rate gain set from the first interval's k_Ω
    assert torch.equal(rc.x[:, -1, L.X_RATE_SET], torch.ones(B, 1, dtype=torch.float64))
