"""How the closed-loop steps and their adjoint are executed.

An engine exposes two step functions and two sweeps over ``K`` steps:

    step(x, xh, r, d, n_next, gains) -> (u, ell, x_next, y_next, xh_next)
    step_vjp(x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh)
        -> (lam_x, lam_xh, dL/dΘ_k, dL/dr_k, dL/dd_k, dL/dn_{k+1})
    steps(x, xh, r, d, n_next, gains)              # series (B, K, n); states at the first step
        -> step's outputs stacked over the K steps in dim 1
    steps_vjp(x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh)
        -> (lam_x, lam_xh) before the first step, and the per-step gradients stacked in dim 1

``rollout.simulate`` calls ``steps`` once per gain interval of a policy (or once for a
schedule), the adjoint's backward calls ``steps_vjp`` once for the whole horizon.

``eager`` runs ``closed_loop.closed_loop_step`` / ``closed_loop_step_vjp`` op by op in a
Python loop (differentiable by autograd): the reference path that tests compare every
faster path to. ``compiled`` (``compiled.py``) turns each of the same two functions into a
C++ kernel that runs a whole sweep in one call (written and built by ``sweep_kernel.py``
from the lane graph of ``compiled_lanes.py``); it must give the same numbers. It also has
``sweeper(x0, xh0, y0, ref, dist, noise)``: the rollout's buffers, filled chunk by chunk in
place, which ``rollout.simulate`` uses instead of ``steps`` where an engine offers it.
"""
from __future__ import annotations

from functools import partial

import torch

from .closed_loop import ClosedLoop, closed_loop_step, closed_loop_step_vjp

PATHS = ("eager", "compiled")


class EagerEngine:
    name = "eager"

    def __init__(self, loop: ClosedLoop):
        self.loop = loop
        self.step = partial(closed_loop_step, loop)
        self.step_vjp = partial(closed_loop_step_vjp, loop)

    def steps(self, x, xh, r, d, n_next, gains):
        return sweep(self.step, x, xh, [t.unbind(1) for t in (r, d, n_next, gains)])

    def steps_vjp(self, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
        series = [t.unbind(1) for t in (x, xh, u, y_next, x_next, r, d, n_next, gains)]
        return sweep_vjp(self.step_vjp, series, w, lam_x, lam_xh)


def sweep(step, x, xh, series):
    """``K`` closed-loop steps of ``step`` from ``(x, xh)``; ``series``: the per-step
    ``(r_k, d_k, n_{k+1}, Θ_k)`` as four length-K sequences of ``(B, n)`` tensors. Every
    engine's ``steps`` is this loop over its own ``step``."""
    outs = []
    for args in zip(*series):
        out = step(x, xh, *args)
        x, xh = out[2], out[4]
        outs.append(out)
    return stack_time_major(outs)


def sweep_vjp(step_vjp, series, w, lam_x, lam_xh):
    """The adjoint over ``K`` steps, last to first; ``series``: the nine per-step inputs of
    ``step_vjp`` before ``w`` as length-K sequences. Every engine's ``steps_vjp``."""
    grads = []
    for args in reversed(list(zip(*series))):
        lam_x, lam_xh, *g = step_vjp(*args, w, lam_x, lam_xh)
        grads.append(g)
    grads.reverse()
    return (lam_x, lam_xh, *stack_time_major(grads))


def stack_time_major(per_step):
    """Per-step output tuples -> one ``(B, K, n)`` tensor per output, stored time-major
    (a transposed view of a ``(K, B, n)`` stack): an adjoint sweep reads it back per step
    without a copy, and one stack per output is all the copying done."""
    return tuple(torch.stack(s, 0).transpose(0, 1) for s in zip(*per_step))


def make_engine(loop: ClosedLoop, path: str = "eager"):
    """The engine for ``path`` (one of ``PATHS``); compiled engines are kept on the loop
    object so a compiled graph is reused across calls with the same loop."""
    if path == "eager":
        return EagerEngine(loop)
    if path == "compiled":
        cache = loop.__dict__.setdefault("_engines", {})
        if "compiled" not in cache:
            from .compiled import CompiledEngine
            cache["compiled"] = CompiledEngine(loop)
        return cache["compiled"]
    raise ValueError(f"path must be one of {list(PATHS)}, got {path!r}")
