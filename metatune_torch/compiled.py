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
  evaluation, no per-call Python wrapper beyond AOT's thin runtime wrapper. A step then
  costs about what its kernels cost (measured in ``benchmarks/compiled_speed.py``);
* **few, fat kernels** — tiny ``@`` / ``bmm`` / ``baddbmm`` products (inner size <= 4, the
  3×3 rotations) are unrolled into multiply-adds while tracing (:class:`_UnrollSmallMatmuls`),
  so they fuse with their neighbours instead of being ~10 µs ATen calls, and ``torch.cat``
  is lowered pointwise;
* **C++ all the way and cheap code generation** — the wrapper that calls the kernels is
  C++ (``cpp_wrapper``), intermediates come from one pooled allocation per call
  (``memory_planning``), and the kernels are scalar (``vec_isa_ok=False``): at B = 64,
  vectorised kernels measured slower (169 vs 133 µs forward, 418 vs 261 µs adjoint step,
  in two runs minutes apart) and took three times as long to compile (56 + 86 s vs 21 + 28 s):
  with batch-first ``(B, n)`` rows the vector loads are gathers.

Measured and not taken (B = 64, float32, one thread, this 2-core VM): a whole-sweep
variant (the step inside ``torch._higher_order_ops.scan``, one call for all ``N`` steps)
was no faster per step (148 µs forward) and took ~100 s to compile cold, because the scan
body is traced four times on its way to a C++ while-loop; 3×3 products as
``(a[..., None] * b[..., None, :, :]).sum(-2)`` compiled 8 % faster but ran 13 % slower;
``-ffp-contract=fast`` gained 3–5 % at the price of eager-different rounding. The two
single-step graphs compile in about 50 s cold; inductor's FX graph cache makes a later
process start in seconds. What a step costs now is the kernels themselves (about 2.3 µs
per task-step forward, 5 µs adjoint at B = 64), plus the Python wrapper AOT puts around
each call and the sweeps' O(N) copies (about 30 % of a loss + gradient together).

Numbers equal the eager engine's up to round-off (the unrolled 3×3 products add in the
order of a naive product): float64 agrees to ~1e-14 relative over the tests' rollouts.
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
from .engines import sweep, sweep_vjp

# inductor settings for every graph of this engine on CPU (part of the FX-graph-cache key)
INDUCTOR_OPTIONS = {
    "cpp_wrapper": True,                 # the wrapper that calls the kernels in C++
    "cpp_wrapper_build_separate": True,  # wrapper at -O1, kernels at -O3: ~5x less gcc time
    "cpp.vec_isa_ok": False,             # scalar kernels: as fast here, far cheaper to generate
    "force_pointwise_cat": True,         # cat as a pointwise gather, not aliased sub-buffers
    "memory_planning": True,             # intermediates in one pooled allocation: one malloc per
                                         # call instead of ~80 (about 12 % faster per step here)
}
# on CUDA inductor's defaults (Triton kernels); not measured here, no device was lent
INDUCTOR_OPTIONS_CUDA = {"force_pointwise_cat": True}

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
        from torch._inductor.compile_fx import compile_fx
        from torch.fx.experimental.proxy_tensor import make_fx
        from torch.fx.passes.dialect.common.cse_pass import CSEPass

        loop = self.loop
        try:
            with torch.no_grad():
                # one eager call first: modules that cache constant tensors on first use
                # (per dtype/device) then hand real tensors to the trace, which bakes them in
                fn(loop, *args)
                with _UnrollSmallMatmuls():
                    gm = make_fx(lambda *a: fn(loop, *a), tracing_mode="fake", _allow_non_fake_inputs=True)(*args)
                # the hand VJPs recompute forward pieces the step shares (12 % of the adjoint
                # step's nodes): merged before inductor, whose time grows with the graph
                gm = CSEPass()(gm).graph_module
                opts = INDUCTOR_OPTIONS_CUDA if args[0].device.type == "cuda" else INDUCTOR_OPTIONS
                with torch._inductor.config.patch(opts):
                    return compile_fx(gm, list(args))
        except Exception as e:  # tracing or compiling a user module can fail in many ways
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            raise RuntimeError(f"the compiled engine failed to compile {fn.__name__} ({type(e).__name__}: "
                               f"{first}); use path='eager' instead") from e

    # ---- one step -------------------------------------------------------------------------
    def step(self, x, xh, r, d, n_next, gains):
        args = tuple(a.contiguous() for a in (x, xh, r, d, n_next, gains))
        _refuse_graphs(args)
        with torch.no_grad():
            return tuple(self._graph(closed_loop_step, args)(*args))

    def step_vjp(self, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
        args = tuple(a.contiguous() for a in (x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh))
        _refuse_graphs(args)
        with torch.no_grad():
            return tuple(self._graph(closed_loop_step_vjp, args)(*args))

    # ---- sweeps ---------------------------------------------------------------------------
    def steps(self, x, xh, r, d, n_next, gains):
        _refuse_graphs((x, xh, r, d, n_next, gains))
        with torch.no_grad(), _no_gc():
            series = _time_major(r, d, n_next, gains)
            x, xh = x.contiguous(), xh.contiguous()
            return sweep(self._graph(closed_loop_step, (x, xh, *(s[0] for s in series))), x, xh, series)

    def steps_vjp(self, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
        _refuse_graphs((x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh))
        with torch.no_grad(), _no_gc():
            series = _time_major(x, xh, u, y_next, x_next, r, d, n_next, gains)
            w, lam_x, lam_xh = w.contiguous(), lam_x.contiguous(), lam_xh.contiguous()
            run = self._graph(closed_loop_step_vjp, (*(s[0] for s in series), w, lam_x, lam_xh))
            return sweep_vjp(run, series, w, lam_x, lam_xh)


def _time_major(*series):
    """``(B, K, n) ->`` K contiguous ``(B, n)`` views per series, which the compiled graphs
    take without a further copy. A series stored time-major (a transposed view, as the
    sweeps return them) is not copied at all."""
    return tuple(t.detach().transpose(0, 1).contiguous().unbind(0) for t in series)
