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
faster path to. ``compiled`` (``compiled.py``) has inductor fuse each of the same two
functions into one C++ call and loops over those; it must give the same numbers.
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
        outs = []
        for k in range(r.shape[1]):
            u, ell, x, y, xh = self.step(x, xh, r[:, k], d[:, k], n_next[:, k], gains[:, k])
            outs.append((u, ell, x, y, xh))
        return tuple(torch.stack(s, 1) for s in zip(*outs))

    def steps_vjp(self, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
        K = r.shape[1]
        grads = [None] * K
        for k in range(K - 1, -1, -1):
            lam_x, lam_xh, *grads[k] = self.step_vjp(x[:, k], xh[:, k], u[:, k], y_next[:, k], x_next[:, k],
                                                     r[:, k], d[:, k], n_next[:, k], gains[:, k], w, lam_x, lam_xh)
        return (lam_x, lam_xh, *(torch.stack(g, 1) for g in zip(*grads)))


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
