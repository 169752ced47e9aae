"""The ``compiled`` engine: the eager step functions fused by ``torch.compile`` (inductor, C++).

Where the time goes (DESIGN.md §5): an eager step is hundreds of tiny ops on ``(B, 3)``
tensors, so per-op overhead, not arithmetic, sets the pace. This engine compiles the *same*
functions the eager engine runs (``closed_loop_step`` / ``closed_loop_step_vjp``, hence the
same module code) and removes the overhead in three layers:

* **whole sweeps in one call** — :meth:`CompiledEngine.steps` / :meth:`~CompiledEngine.steps_vjp`
  wrap the step in ``torch._higher_order_ops.scan``, which inductor turns into a loop
  inside the generated C++ (``cpp_wrapper``): no Python, no guard check, no tensor
  slicing between steps. ``step`` / ``step_vjp`` (the engine interface) are compiled on
  their own, lazily, for callers that still drive the loop from Python;
* **few, fat kernels** — tiny ``@`` / ``bmm`` / ``baddbmm`` products (inner size <= 4, the
  3×3 rotations) are unrolled into multiply-adds before inductor sees the graph, so they
  fuse with their neighbours instead of being ~10 µs ATen calls, and ``torch.cat`` is
  lowered pointwise (no aliased sub-buffers, each of which is a tensor object per step);
* **cheap code generation** — the generated kernels are scalar (``vec_isa_ok=False``):
  with batch-first ``(B, n)`` rows the vector loads are gathers and were not faster
  here, while vector codegen took most of the compile time.

Compiled graphs land in inductor's on-disk FX graph cache, so a later process with the
same loop, shapes and dtype starts warm (seconds instead of tens of seconds); see
``benchmarks/compiled_speed.py`` for numbers. Shapes: the batch ``B`` and dtype are
specialised (a new ``B`` compiles once more), the number of steps ``K`` of
``steps``/``steps_vjp`` is dynamic.

Numbers equal the eager engine's up to round-off (the unrolled 3×3 products sum in the
same order as a naive product; float64 agrees to ~1e-13 relative per step).
"""
from __future__ import annotations

import copyreg
import operator
import os
import shutil
from functools import partial

import torch
from torch._higher_order_ops.scan import scan

from .closed_loop import ClosedLoop, closed_loop_step, closed_loop_step_vjp

# inductor settings for every graph of this engine (part of the FX-graph-cache key)
INDUCTOR_OPTIONS = {
    "cpp_wrapper": True,                 # the wrapper (and the scan loop) in C++
    "cpp_wrapper_build_separate": True,  # wrapper at -O1, kernels at -O3: ~5x less gcc time
    "cpp.vec_isa_ok": False,             # scalar kernels: as fast here, far cheaper to generate
    "force_pointwise_cat": True,         # cat as a pointwise gather, not aliased sub-buffers
    # scan / while_loop graphs are not cached by default; their bodies are sub-GraphModules
    # of the cached graph and so part of its key
    "unsafe_marked_cacheable_functions": {"torch.ops.higher_order.scan": "metatune-1",
                                          "torch.ops.higher_order.while_loop": "metatune-1"},
}

_SMALL_MATMUL = 4  # unroll products whose inner and output matrix sizes are at most this


# --------------------------------------------------------------------------------------
# graph passes on dynamo's FX graph (before AOT autograd, so the AOT cache key sees them)
# --------------------------------------------------------------------------------------

def _example(node):
    v = node.meta.get("example_value") if isinstance(node, torch.fx.Node) else None
    return v if isinstance(v, torch.Tensor) else None


def _matmul_operands(node):
    """``(bias, a, b)`` if ``node`` is a small batched matrix product, else ``None``."""
    t = node.target
    if node.op == "call_function" and t in (operator.matmul, torch.matmul, torch.bmm):
        bias, (a, b) = None, node.args[:2]
    elif node.op == "call_method" and t in ("__matmul__", "matmul", "bmm"):
        bias, (a, b) = None, node.args[:2]
    elif node.op == "call_function" and t is torch.baddbmm and not node.kwargs and len(node.args) == 3:
        bias, a, b = node.args
    else:
        return None
    ea, eb = _example(a), _example(b)
    if ea is None or eb is None or ea.dim() < 2 or eb.dim() < 2:
        return None
    if max(ea.shape[-1], ea.shape[-2], eb.shape[-1]) > _SMALL_MATMUL:
        return None
    return bias, a, b


def _unroll_small_matmuls(gm: torch.fx.GraphModule) -> None:
    """``a @ b`` with tiny matrices -> ``Σ_i a[..., :, i:i+1] * b[..., i:i+1, :]`` (in place).

    Pointwise ops fuse into the surrounding kernel; an extern ``bmm`` is a separate ATen
    call per step. Only builtin ``operator`` nodes are inserted, so the graph stays cacheable.
    """
    g = gm.graph
    for node in list(g.nodes):
        ops = _matmul_operands(node)
        if ops is None:
            continue
        bias, a, b = ops
        with g.inserting_before(node):
            out = bias
            for i in range(_example(a).shape[-1]):
                ai = g.call_function(operator.getitem, (a, (Ellipsis, slice(None), slice(i, i + 1))))
                bi = g.call_function(operator.getitem, (b, (Ellipsis, slice(i, i + 1), slice(None))))
                term = g.call_function(operator.mul, (ai, bi))
                out = term if out is None else g.call_function(operator.add, (out, term))
        out.meta = dict(node.meta)
        node.replace_all_uses_with(out)
        g.erase_node(node)
    g.lint()
    gm.recompile()


def _hoist_scan_constants(gm: torch.fx.GraphModule) -> None:
    """Move ``torch.tensor(<literal>)`` out of scan bodies into the parent graph (in place).

    The modules build small constant tensors (inertia, series coefficients, weights) in
    their step; inside a scan body inductor cannot emit them (undeclared constant in the
    generated code), as additional scan inputs they are fine. Equal literals share one
    input (each input is handed through the generated loop at every step).
    """
    g = gm.graph
    for node in list(g.nodes):
        if node.op != "call_function" or node.target is not torch.ops.higher_order.scan:
            continue
        body_attr, init, xs, extra = node.args
        body = getattr(gm, body_attr.target)
        consts = [n for n in body.graph.nodes if n.op == "call_function" and n.target is torch.tensor]
        if not consts:
            continue
        last = [n for n in body.graph.nodes if n.op == "placeholder"][-1]
        extra, inputs = list(extra), {}
        for c in consts:
            key = repr((c.args, sorted(c.kwargs.items())))
            if key not in inputs:
                with g.inserting_before(node):
                    outer = g.call_function(torch.tensor, c.args, c.kwargs)
                with body.graph.inserting_after(last):
                    last = body.graph.placeholder(f"hoisted_const_{len(inputs)}")
                outer.meta = dict(c.meta)
                last.meta = dict(c.meta)
                extra.append(outer)
                inputs[key] = last
            c.replace_all_uses_with(inputs[key])
            body.graph.erase_node(c)
        node.args = (body_attr, init, xs, extra)
        body.graph.lint()
        body.recompile()
    g.lint()
    gm.recompile()


def _get_scan_op():
    return torch.ops.higher_order.scan


def _get_while_loop_op():
    return torch.ops.higher_order.while_loop


# the FX graph cache pickles a graph's targets to hash it; the HOP singletons pickle by name
copyreg.pickle(type(torch.ops.higher_order.scan), lambda op: (_get_scan_op, ()))
copyreg.pickle(type(torch.ops.higher_order.while_loop), lambda op: (_get_while_loop_op, ()))


def _backend(gm: torch.fx.GraphModule, example_inputs):
    """Inductor with this engine's graph passes and options."""
    from torch._inductor.compile_fx import compile_fx

    for mod in list(gm.modules()):
        if isinstance(mod, torch.fx.GraphModule):
            _unroll_small_matmuls(mod)
    _hoist_scan_constants(gm)
    with torch._inductor.config.patch(INDUCTOR_OPTIONS):
        return compile_fx(gm, example_inputs)


def _check_compiler():
    cxx = os.environ.get("CXX") or torch._inductor.config.cpp.cxx[-1] or "g++"
    if shutil.which(cxx) is None:
        raise RuntimeError(f"the compiled engine needs a C++ compiler ({cxx!r} not found on PATH, "
                           "set CXX to choose one); use path='eager' instead")


class CompiledEngine:
    """``torch.compile`` d versions of the eager step functions (same signatures and
    returns as :class:`~metatune_torch.engines.EagerEngine`), plus whole-sweep versions:

    ``steps(x, xh, r, d, n_next, gains)`` runs ``K`` steps in one call: ``x (B,X)``,
    ``xh (B,XH)`` the state at the first step; ``r (B,K,25)``, ``d (B,K,6)``,
    ``n_next (B,K,9)`` (noise of the measurement after each step) and ``gains (B,K,18)``
    per step. Returns ``(u, ell, x_next, y_next, xh_next)`` stacked over steps in dim 1,
    exactly ``step``'s outputs at each ``k``.

    ``steps_vjp(x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh)`` runs
    the adjoint over those ``K`` steps from the last to the first: every argument but
    ``w (B,)``, ``lam_x``, ``lam_xh`` (the adjoints after the last step) has the time dim
    1 as in ``steps``. Returns ``(λ_x, λ_x̂)`` before the first step and the per-step
    ``(∂L/∂Θ_k, ∂L/∂r_k, ∂L/∂d_k, ∂L/∂n_{k+1})`` stacked in dim 1.
    """

    name = "compiled"

    def __init__(self, loop: ClosedLoop):
        _check_compiler()
        self.loop = loop
        self._primed = set()

    def _prime(self, x, xh, r, d, n_next, gains):
        """One eager step and adjoint step per dtype/device before tracing, so that modules
        that fill a cache on first use (e.g. constant tensors) do it outside the scan: a
        scan body may not mutate Python state."""
        key = (x.dtype, x.device)
        if key in self._primed:
            return
        with torch.no_grad():
            u, _, x1, y1, _ = closed_loop_step(self.loop, x, xh, r, d, n_next, gains)
            closed_loop_step_vjp(self.loop, x, xh, u, y1, x1, r, d, n_next, gains, x.new_ones(x.shape[0]),
                                 torch.zeros_like(x1), torch.zeros_like(xh))
        self._primed.add(key)

    # ---- the engine interface (one step) ----------------------------------------------
    def step(self, x, xh, r, d, n_next, gains):
        return _call(_compiled_step, self.loop, x, xh, r, d, n_next, gains)

    def step_vjp(self, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
        return _call(_compiled_step_vjp, self.loop, x, xh, u, y_next, x_next, r, d, n_next, gains, w,
                     lam_x, lam_xh)

    # ---- whole sweeps -------------------------------------------------------------------
    def steps(self, x, xh, r, d, n_next, gains):
        if r.shape[1] == 1:  # a length-1 time dim would be specialised (a second compile)
            return tuple(t.unsqueeze(1) for t in self.step(x, xh, r[:, 0], d[:, 0], n_next[:, 0], gains[:, 0]))
        self._prime(x, xh, r[:, 0], d[:, 0], n_next[:, 0], gains[:, 0])
        out = _call(_compiled_steps, self.loop, x, xh, *_time_major(r, d, n_next, gains))
        return tuple(t.transpose(0, 1) for t in out)

    def steps_vjp(self, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
        series = (x, xh, u, y_next, x_next, r, d, n_next, gains)
        if r.shape[1] == 1:
            out = self.step_vjp(*(t[:, 0] for t in series), w, lam_x, lam_xh)
            return (*out[:2], *(t.unsqueeze(1) for t in out[2:]))
        self._prime(*(t[:, 0] for t in (x, xh, r, d, n_next, gains)))
        lam_x, lam_xh, *grads = _call(_compiled_steps_vjp, self.loop, *_time_major(*series), w, lam_x, lam_xh)
        return (lam_x, lam_xh, *(t.transpose(0, 1) for t in grads))


def _time_major(*series):
    """``(B, K, n) -> (K, B, n)`` contiguous copies with a dynamic ``K``: step ``k`` then
    reads one contiguous ``(B, n)`` block, and one compiled graph serves every ``K``."""
    out = tuple(t.detach().transpose(0, 1).contiguous() for t in series)
    for t in out:
        torch._dynamo.mark_dynamic(t, 0)
    return out


def _call(fn, loop, *args):
    """Run a compiled function without an autograd graph, on detached contiguous inputs
    (strides and ``requires_grad`` are guarded: anything else would recompile); compile
    failures become a RuntimeError that names the way out."""
    if torch.is_grad_enabled() and any(a.requires_grad for a in args):
        raise RuntimeError("the compiled engine runs without an autograd graph (rollouts and the adjoint "
                           "sweep); for plain autograd through the loop use path='eager'")
    args = tuple(a.detach().contiguous() for a in args)
    try:
        with torch.no_grad():
            return fn(loop, *args)
    except (torch._dynamo.exc.BackendCompilerFailed, torch._dynamo.exc.Unsupported) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
        raise RuntimeError(f"the compiled engine failed to compile the closed loop ({type(e).__name__}: "
                           f"{first}); use path='eager' instead") from e


def _rollout_scan(loop, x, xh, r, d, n_next, gains):
    """``K`` closed-loop steps; the series are time-major ``(K, B, n)``, so are the outputs."""
    def body(carry, xs):
        u, ell, x1, y1, xh1 = closed_loop_step(loop, *carry, *xs)
        return (x1, xh1), (u, ell, x1.clone(), y1, xh1.clone())  # scan outputs may not alias

    return scan(body, (x, xh), (r, d, n_next, gains))[1]


def _adjoint_scan(loop, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
    """The adjoint over ``K`` steps, last to first; time-major series in and out."""
    def body(carry, xs):
        lx, lxh, *grads = closed_loop_step_vjp(loop, *xs, w, *carry)
        return (lx, lxh), tuple(grads)

    (lam_x, lam_xh), grads = scan(body, (lam_x, lam_xh), (x, xh, u, y_next, x_next, r, d, n_next, gains),
                                  reverse=True)
    return (lam_x, lam_xh, *grads)


# One compiled wrapper per function, shared by all engines (dynamo keys its cache on the
# code object and guards on the ``loop`` argument). The step graphs specialise every
# shape; the sweep graphs mark the time dim dynamic (see ``_time_major``).
_compile = partial(torch.compile, backend=_backend, fullgraph=True)
_compiled_step = _compile(closed_loop_step, dynamic=False)
_compiled_step_vjp = _compile(closed_loop_step_vjp, dynamic=False)
_compiled_steps = _compile(_rollout_scan)
_compiled_steps_vjp = _compile(_adjoint_scan)
