"""Shared checks for hand-written transposed-Jacobian products (VJPs).

``check_vjp(step, vjp, inputs)`` verifies, in float64, that ``vjp(*inputs, g_out)``
equals ``torch.autograd`` through ``step`` for a random cotangent, and runs
``torch.autograd.gradcheck`` on ``step`` wrapped in a Function whose backward is ``vjp``
(so the hand-written product itself is checked against finite differences).
"""
from __future__ import annotations

import torch


def _as_function(step, vjp, n_inputs):
    class _Wrapped(torch.autograd.Function):
        @staticmethod
        def forward(ctx, *inputs):
            ctx.save_for_backward(*inputs)
            with torch.no_grad():
                return step(*inputs)

        @staticmethod
        def backward(ctx, g):
            inputs = ctx.saved_tensors
            grads = vjp(*inputs, g)
            assert len(grads) == n_inputs, f"vjp returned {len(grads)} grads for {n_inputs} inputs"
            return tuple(grads)

    return _Wrapped.apply


def autograd_vjp(step, inputs, g_out):
    inputs = [t.detach().clone().requires_grad_(True) for t in inputs]
    out = step(*inputs)
    grads = torch.autograd.grad(out, inputs, g_out, allow_unused=True)
    return [torch.zeros_like(t) if gr is None else gr for t, gr in zip(inputs, grads)]


def check_vjp(step, vjp, inputs, *, rtol=1e-9, atol=1e-11, gradcheck=True, seed=0):
    """Assert ``vjp`` matches autograd (and finite differences) at ``inputs`` (float64)."""
    assert all(t.dtype == torch.float64 for t in inputs), "VJP checks run in float64"
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        out = step(*inputs)
    g_out = torch.randn(out.shape, generator=gen, dtype=out.dtype)
    mine = vjp(*[t.detach() for t in inputs], g_out)
    ref = autograd_vjp(step, inputs, g_out)
    assert len(mine) == len(inputs)
    for i, (a, b) in enumerate(zip(mine, ref)):
        assert a.shape == b.shape, f"input {i}: vjp shape {tuple(a.shape)} != {tuple(b.shape)}"
        assert torch.isfinite(a).all(), f"input {i}: non-finite vjp"
        err = (a - b).abs().max().item()
        scale = b.abs().max().item()
        assert err <= atol + rtol * scale, f"input {i}: max |vjp − autograd| = {err:.3e} (scale {scale:.3e})"
    if gradcheck:
        fn = _as_function(step, vjp, len(inputs))
        leaves = [t.detach().clone().requires_grad_(True) for t in inputs]
        assert torch.autograd.gradcheck(fn, leaves, eps=1e-6, atol=1e-6, rtol=1e-5)
