"""How one closed-loop step and one adjoint step are executed.

An engine exposes the two step functions every rollout and adjoint sweep calls:

    step(x, xh, r, d, n_next, gains) -> (u, ell, x_next, y_next, xh_next)
    step_vjp(x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh)
        -> (lam_x, lam_xh, dL/dΘ_k, dL/dr_k, dL/dd_k, dL/dn_{k+1})

``eager`` runs ``closed_loop.closed_loop_step`` / ``closed_loop_step_vjp`` op by op: the
reference path that tests compare every faster path to. Other paths (``compiled``) fuse
the same functions; they must give the same numbers.
"""
from __future__ import annotations

from functools import partial

from .closed_loop import ClosedLoop, closed_loop_step, closed_loop_step_vjp

PATHS = ("eager", "compiled")


class EagerEngine:
    name = "eager"

    def __init__(self, loop: ClosedLoop):
        self.loop = loop
        self.step = partial(closed_loop_step, loop)
        self.step_vjp = partial(closed_loop_step_vjp, loop)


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
