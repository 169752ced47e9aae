"""The ``compiled`` engine: the eager step functions fused by inductor into C++, called directly.

Where the time goes (DESIGN.md §5): an eager step is hundreds of tiny ops on ``(B, 3)``
tensors, so per-op overhead, not arithmetic, sets the pace. This engine compiles the *same*
functions the eager engine runs (``closed_loop_step`` / ``closed_loop_step_vjp``, hence the
same module code) once per batch size, dtype and device, and calls the compiled code from
a plain loop over steps:

* **trace once, no guards at call time** — each function is traced to an ATen graph by
  ``make_fx`` (the loop's constants are baked in; ``_fingerprint`` of the loop is part of
  the cache key, so a changed vehicle or gain bound compiles anew) and handed to
  inductor's ``compile_fx``. The result is called directly: no dynamo frame, no guard
  evaluation, no per-call Python wrapper beyond AOT's runtime wrapper;
* **lanes: the batch innermost** (:mod:`.compiled_lanes`, issue 15) — the traced graph is
  rewritten so that every tensor is one ``(B,)`` row (a ``(B, 3)`` slice becomes three
  rows; views, ``cat``, ``stack`` and reshapes only move rows around; the small sums,
  norms, cross products and constant ``mm`` unroll into row arithmetic). Inputs and
  outputs are feature-major ``(n, B)``, and the sweeps keep every series in one
  ``(K, n, B)`` buffer (returned as a ``(B, K, n)`` view), which the adjoint's sweep reads
  back per step without a copy. Inductor then fuses the step into a few loops over the
  batch with contiguous loads, so its vector code (``vec_isa_ok=True``) pays; before, with
  batch-first rows, ~90 loop nests of mixed shapes per forward step were scalar or gathered;
* **few, fat kernels** — tiny ``@`` / ``bmm`` / ``baddbmm`` products (inner size <= 4, the
  3×3 rotations) are unrolled into multiply-adds while tracing (:class:`_UnrollSmallMatmuls`);
  every row with several users is stored once rather than inlined into each
  (``realize_reads_threshold=0``: inlining made inductor's code generation ten times as
  long and the code as slow); output rows are computed straight into their slice of the
  output (``force_pointwise_cat=False``; the pointwise cat of ~95 rows was a chain of
  selects per element, 0.9 ms a step);
* **C++ all the way** — the wrapper that calls the kernels is C++ (``cpp_wrapper``),
  intermediates come from pooled allocations (``memory_planning``).

Measured (B = 64, float32, one thread, this 2-core VM shared with other work, CPU time):
per call, forward step 100 -> 47-62 µs and adjoint step 280 -> 150 µs (lanes vs the
batch-first graph, scalar); at B = 16 the lane forward step costs 55 µs and at B = 256
76 µs, so ~50 µs of a call is fixed: the C++ wrapper makes a tensor handle for each of the
~300 row buffers and output slices, plus AOT's Python wrapper. End to end at 64 × 2000 in
one side-by-side run: forward rollout 558 -> 386 ms, loss + gradient 1380 -> 950 ms. Of a
loss + gradient the compiled calls are now about half; the rest is the Python loop over
steps (~30 µs a step), stacking the per-step results (~100 ms) and the input validation and
crash checks over the whole trajectory (``isfinite`` over ``x``: ~130 ms), outside this file.
Cold compile of the two lane graphs: ~17 + 44 s (vector code; scalar code compiled the
forward in 21 instead of 30 s at the same speed at B = 64); a batch size not seen before
compiles anew, and inductor's FX graph cache makes a later process start in seconds.

Measured and not taken: the batch-first graph traced on feature-major inputs (inductor
keeps most buffers batch-first, 96 vs 100 µs, vector code 114 µs); the lane graph writing
its outputs into preallocated buffers in place (``copy_`` into input views: 127 vs 63 µs,
the rows are copied once more); calling inductor's ``compile_fx_inner`` directly without
AOT's wrapper (slower, 513 vs 386 ms forward, and not cached across processes); a
whole-sweep variant (the step inside ``torch._higher_order_ops.scan``) was no faster per
step and took ~100 s to compile; ``-ffp-contract=fast`` gained 3–5 % at the price of
eager-different rounding. A graph the lane rewrite does not know (a user module with an op
along the batch) is compiled batch-first as before (raises ``NotLanes`` inside, transposed
at the boundary).

Numbers equal the eager engine's up to round-off (unrolled products and sums add in a naive
order): float64 agrees to ~1e-15 relative per step and to 1e-12 over the tests' rollouts.
"""
from __future__ import annotations

import contextlib
import dataclasses
import gc
import os
import shutil

import torch
from torch.overrides import TorchFunctionMode

from .closed_loop import ClosedLoop, closed_loop_step, closed_loop_step_vjp
from .compiled_lanes import NotLanes, lanes

# inductor settings for every graph of this engine on CPU (part of the FX-graph-cache key)
INDUCTOR_OPTIONS = {
    "cpp_wrapper": True,                 # the wrapper that calls the kernels in C++
    "cpp_wrapper_build_separate": True,  # wrapper at -O1, kernels at -O3: ~5x less gcc time
    "cpp.vec_isa_ok": False,             # scalar kernels: as fast here, far cheaper to generate
    "force_pointwise_cat": True,         # cat as a pointwise gather, not aliased sub-buffers
    "memory_planning": True,             # intermediates in one pooled allocation: one malloc per
                                         # call instead of ~80 (about 12 % faster per step here)
}
# the lane graphs (compiled_lanes.py: every tensor one (B,) row, feature-major in and out)
LANE_OPTIONS = {
    "cpp_wrapper": True,
    "cpp_wrapper_build_separate": True,
    "cpp.vec_isa_ok": True,              # the batch is the contiguous innermost loop: vector code pays
    "force_pointwise_cat": False,        # outputs: each row computed straight into its slice
    "realize_reads_threshold": 0,        # store every row that has several users instead of
                                         # inlining it into each (code size and time blew up 10x)
    "memory_planning": True,
}
# on CUDA inductor's defaults (Triton kernels); not measured here, no device was lent
INDUCTOR_OPTIONS_CUDA = {"force_pointwise_cat": True}
_B_TRACE = 1009  # the batch size of the analysis trace: a prime no feature size is a multiple of

_SMALL_MATMUL = 4  # unroll products whose inner and output matrix sizes are at most this
_MATMULS = {torch.matmul, torch.Tensor.matmul, torch.Tensor.__matmul__, torch.bmm, torch.Tensor.bmm}
_BADDBMM = {torch.baddbmm, torch.Tensor.baddbmm}


class _UnrollSmallMatmuls(TorchFunctionMode):
    """While tracing: ``a @ b`` with tiny matrices -> ``Σ_i a[..., :, i:i+1] * b[..., i:i+1, :]``.

    Pointwise ops fuse into the surrounding kernel; an extern ``bmm`` is a separate ATen
    call per step. Anything else passes through unchanged."""

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if not kwargs and (func in _MATMULS or func in _BADDBMM):
            bias, a, b = (None, *args[:2]) if func in _MATMULS else args[:3]
            if (isinstance(a, torch.Tensor) and isinstance(b, torch.Tensor) and a.dim() >= 2 and b.dim() >= 2
                    and max(a.shape[-1], a.shape[-2], b.shape[-1]) <= _SMALL_MATMUL):
                out = bias
                for i in range(a.shape[-1]):
                    term = a[..., :, i:i + 1] * b[..., i:i + 1, :]
                    out = term if out is None else out + term
                return out
        return func(*args, **kwargs)


def _fingerprint(obj, depth: int = 0):
    """A hashable summary of the loop's configuration, the constants a traced graph bakes
    in: public attributes of its modules, recursively (caches, ``_*``, are left out).
    Tensors count by identity and version counter, so an in-place edit is seen too."""
    if depth > 8:
        return ("deep", id(obj))
    if obj is None or isinstance(obj, (bool, int, float, str, complex)):
        return obj
    if isinstance(obj, torch.Tensor):
        return ("tensor", id(obj), obj._version, tuple(obj.shape), str(obj.dtype), str(obj.device))
    if isinstance(obj, (tuple, list)):
        return tuple(_fingerprint(v, depth + 1) for v in obj)
    if isinstance(obj, dict):
        return tuple(sorted((str(k), _fingerprint(v, depth + 1)) for k, v in obj.items()))
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return (type(obj).__qualname__,
                tuple((f.name, _fingerprint(getattr(obj, f.name), depth + 1)) for f in dataclasses.fields(obj)))
    if isinstance(obj, torch.nn.Module):  # parameters and buffers by identity/version, like tensors
        return (type(obj).__qualname__, id(obj), tuple(p._version for p in obj.parameters()))
    if hasattr(obj, "__dict__"):
        return (type(obj).__qualname__,
                tuple((k, _fingerprint(v, depth + 1)) for k, v in sorted(vars(obj).items()) if not k.startswith("_")))
    return (type(obj).__qualname__, id(obj))


def _check_available():
    """Fail at engine construction, with the way out, rather than deep inside a compile."""
    cfg = torch._inductor.config
    missing = []
    for key in INDUCTOR_OPTIONS:
        node = cfg
        *parents, leaf = key.split(".")
        for name in parents:
            node = getattr(node, name, None)
        if node is None or not hasattr(node, leaf):
            missing.append(key)
    if missing:
        raise RuntimeError(f"the compiled engine needs inductor options this torch {torch.__version__} lacks "
                           f"({', '.join(missing)}); use path='eager' instead")
    cxx = os.environ.get("CXX") or cfg.cpp.cxx[-1] or "g++"
    if shutil.which(cxx) is None:
        raise RuntimeError(f"the compiled engine needs a C++ compiler ({cxx!r} not found on PATH, "
                           "set CXX to choose one); use path='eager' instead")


@contextlib.contextmanager
def _no_gc():
    """The cyclic garbage collector paused for one sweep. A sweep keeps thousands of
    per-step tensors alive; the collector's passes over them cost 6 % of a sweep at
    N = 250 and 16 % at N = 4000 (the cost grew with N). A sweep makes no reference cycles,
    so reference counting frees everything as before; the previous state is restored."""
    was_enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


def _refuse_graphs(args):
    if torch.is_grad_enabled() and any(a.requires_grad for a in args):
        raise RuntimeError("the compiled engine runs without an autograd graph (rollouts and the adjoint "
                           "sweep); for plain autograd through the loop use path='eager'")


class CompiledEngine:
    """Compiled versions of the eager engine's functions, same signatures and returns
    (see :mod:`metatune_torch.engines`): ``step``, ``step_vjp`` and the sweeps ``steps``,
    ``steps_vjp`` (a loop over the compiled steps on time-major copies of the series).

    Graphs are compiled lazily, one per function, batch size, dtype, device and loop
    configuration, and kept on this engine. Inputs must not require grad (the engine
    computes values, the adjoint supplies the gradients)."""

    name = "compiled"

    def __init__(self, loop: ClosedLoop):
        _check_available()
        self.loop = loop
        self._graphs = {}

    # ---- compilation ----------------------------------------------------------------------
    def _graph(self, fn, args):
        """The compiled ``fn(loop, *args)`` for these shapes/dtype/device and loop config."""
        key = (fn.__name__, tuple((tuple(a.shape), a.dtype, a.device) for a in args), _fingerprint(self.loop))
        graph = self._graphs.get(key)
        if graph is None:
            graph = self._graphs[key] = self._compile(fn, args)
        return graph

    def _compile(self, fn, args):
        """``fn(loop, *args)`` compiled as a function of feature-major arguments: each ``(B, n)``
        argument and result as ``(n, B)``, ``(B,)`` as is (see :mod:`.compiled_lanes`)."""
        from torch._inductor.compile_fx import compile_fx
        from torch.fx.experimental.proxy_tensor import make_fx
        from torch.fx.passes.dialect.common.cse_pass import CSEPass

        loop = self.loop
        fm = [_fm(a) for a in args]
        cuda = args[0].device.type == "cuda"
        try:
            with torch.no_grad():
                # one eager call first: modules that cache constant tensors on first use
                # (per dtype/device) then hand real tensors to the trace, which bakes them in
                fn(loop, *args)
                with _UnrollSmallMatmuls():
                    if not cuda:
                        try:
                            return self._compile_lanes(fn, args, fm)
                        except NotLanes:
                            pass  # a user module the lane rewrite does not know: as it is
                    gm = make_fx(lambda *a: fn(loop, *a), tracing_mode="fake", _allow_non_fake_inputs=True)(*args)
                # the hand VJPs recompute forward pieces the step shares (12 % of the adjoint
                # step's nodes): merged before inductor, whose time grows with the graph
                gm = CSEPass()(gm).graph_module
                opts = INDUCTOR_OPTIONS_CUDA if cuda else INDUCTOR_OPTIONS
                with torch._inductor.config.patch(opts):
                    graph = compile_fx(gm, list(args))
                return lambda *a: tuple(_fm(o) for o in graph(*(_bf(t) for t in a)))
        except Exception as e:  # tracing or compiling a user module can fail in many ways
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            raise RuntimeError(f"the compiled engine failed to compile {fn.__name__} ({type(e).__name__}: "
                               f"{first}); use path='eager' instead") from e

    def _compile_lanes(self, fn, args, fm):
        from torch._inductor.compile_fx import compile_fx
        from torch.fx.experimental.proxy_tensor import make_fx

        loop = self.loop
        wide = [torch.empty(_B_TRACE, *a.shape[1:], dtype=a.dtype, device=a.device) for a in args]
        gm = make_fx(torch.func.functionalize(lambda *a: fn(loop, *a), remove="mutations_and_views"),
                     tracing_mode="fake", _allow_non_fake_inputs=True)(*wide)
        gm = make_fx(lanes(gm, _B_TRACE), tracing_mode="fake", _allow_non_fake_inputs=True)(*fm)
        with torch._inductor.config.patch(LANE_OPTIONS):
            return compile_fx(gm, list(fm))

    # ---- one step ----------------------------------------------------------------------
    def step(self, x, xh, r, d, n_next, gains):
        args = (x, xh, r, d, n_next, gains)
        _refuse_graphs(args)
        with torch.no_grad():
            return tuple(_bf(o) for o in self._graph(closed_loop_step, args)(*(_fm(a) for a in args)))

    def step_vjp(self, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
        args = (x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh)
        _refuse_graphs(args)
        with torch.no_grad():
            return tuple(_bf(o) for o in self._graph(closed_loop_step_vjp, args)(*(_fm(a) for a in args)))

    # ---- sweeps ---------------------------------------------------------------------------
    def steps(self, x, xh, r, d, n_next, gains):
        _refuse_graphs((x, xh, r, d, n_next, gains))
        with torch.no_grad(), _no_gc():
            series = [feature_major(t) for t in (r, d, n_next, gains)]
            run = self._graph(closed_loop_step, (x, xh, *(t[:, 0] for t in (r, d, n_next, gains))))
            x, xh = _fm(x), _fm(xh)
            outs = []
            for args in zip(*series):
                out = run(x, xh, *args)
                x, xh = out[2], out[4]
                outs.append(out)
            return tuple(_stack_fm(s) for s in zip(*outs))

    def steps_vjp(self, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
        series = (x, xh, u, y_next, x_next, r, d, n_next, gains)
        _refuse_graphs((*series, w, lam_x, lam_xh))
        with torch.no_grad(), _no_gc():
            run = self._graph(closed_loop_step_vjp, (*(t[:, 0] for t in series), w, lam_x, lam_xh))
            series = [feature_major(t) for t in series]
            w, lam_x, lam_xh = w.contiguous(), _fm(lam_x), _fm(lam_xh)
            grads = []
            for args in reversed(list(zip(*series))):
                lam_x, lam_xh, *g = run(*args, w, lam_x, lam_xh)
                grads.append(g)
            grads.reverse()
            return (_bf(lam_x), _bf(lam_xh), *(_stack_fm(s) for s in zip(*grads)))


def _fm(t):
    """``(B, n) -> (n, B)`` contiguous (no copy if it is a transposed view of one); ``(B,)`` as is."""
    t = t.detach()
    return t.t().contiguous() if t.dim() == 2 else t.contiguous()


def _bf(t):
    """``(n, B) -> (B, n)``, a transposed view."""
    return t.t() if t.dim() == 2 else t


def feature_major(t):
    """A series ``(B, K, n)`` -> K ``(n, B)`` contiguous steps, from one ``(K, n, B)`` copy;
    none if ``t`` is already a view of that layout (as the sweeps return them), and a
    single step repeated if ``t`` is constant in time (an expanded fixed-gain schedule)."""
    t = t.detach()
    K = t.shape[1]
    if K > 1 and t.stride(1) == 0:
        return [t[:, 0].t().contiguous()] * K
    return t.permute(1, 2, 0).contiguous().unbind(0)


def _stack_fm(steps):
    """K per-step ``(n, B)`` (or ``(B,)``) results -> ``(B, K, n)`` (``(B, K)``), a view of
    a ``(K, n, B)`` stack: the adjoint's sweep reads it back per step without a copy."""
    st = torch.stack(steps, 0)
    return st.permute(2, 0, 1) if st.dim() == 3 else st.t()
