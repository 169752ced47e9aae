"""The ``compiled`` engine: the eager step functions as C++ sweep kernels, one call per sweep.

Where the time goes (DESIGN.md §5): an eager step is hundreds of tiny ops on ``(B, 3)``
tensors, so per-op overhead, not arithmetic, sets the pace. This engine compiles the *same*
functions the eager engine runs (``closed_loop_step`` / ``closed_loop_step_vjp``, hence the
same module code) once per dtype and loop configuration, for every batch size:

* **trace once** — each function is traced to an ATen graph by ``make_fx`` (the loop's
  constants baked in; ``_fingerprint`` of the loop is part of the cache key, so a changed
  vehicle or gain bound compiles anew), tiny ``@`` / ``bmm`` products unrolled while tracing
  (:class:`_UnrollSmallMatmuls`);
* **lanes: the batch innermost** (:mod:`.compiled_lanes`) — the graph is rewritten so that
  every value is one ``(B,)`` row of the batch (views, ``cat``, small sums, norms, cross
  products and constant ``mm`` become row arithmetic), a graph of pointwise ops only;
* **one C++ call per sweep** (issue 15; :mod:`.sweep_kernel`) — :func:`.sweep_kernel.sweep_source`
  writes that graph line by line as C++ on AVX-512 vectors of the batch, inside a loop over
  the K steps of a sweep (:class:`.sweep_kernel._SweepKernel`: g++ once, cached in a
  private per-user directory and loaded only if it matches the digest its build recorded,
  :mod:`.kernel_cache`). Each step reads its state from and writes its results to strided
  series in place: the rollout's trajectory lives in feature-major ``(N + 1, n, B)``
  buffers allocated once, slot 0 the initial state (:class:`_Rollout`), and the adjoint's
  sweep reads them back per step the same way, ``λ`` carried between steps inside the
  kernel. B is an argument of the code, so a new batch size compiles nothing.

Measured (B = 64, N = 2000, float32, one thread, this 2-core VM shared with other work, CPU
time, side by side against the per-step inductor graphs this replaced): forward rollout
247 -> 78 ms, loss + gradient 687 -> 151 ms; cold compile (trace + g++ -O2) ~2.5 s forward,
~5.5 s adjoint, against ~19 + 36 s for the inductor graphs. Those spent ~50 µs of fixed cost
per step call (a tensor handle for each of ~150 row buffers and output slices, AOT's
wrapper) and the rollout as much again stacking per-step outputs and concatenating the
initial state onto the trajectory; the kernel's forward step costs ~20 µs at B = 64.

Where the C++ kernel cannot be written — an op it has no form for, a graph the lane rewrite
does not fit (a user module with an op along the batch), no AVX-512, a CUDA device — the
engine falls back to inductor graphs of one step each, called from a Python loop: the lane
graph (``LANE_OPTIONS``) or, where the lane rewrite fails, the batch-first graph
(``INDUCTOR_OPTIONS``), transposed at the boundary. Inductor loads the libraries it caches
without checking them, so its cache directory is checked first (:func:`_private_inductor_cache`):
one that another user could write (its default, ``<tmp>/torchinductor_<user>``, planted
by someone else, say) is not used.

Measured and not taken before (per-step inductor graphs): the batch-first graph on
feature-major inputs; writing outputs into preallocated buffers in place (``copy_`` into
input views: 127 vs 63 µs); ``compile_fx_inner`` without AOT's wrapper; a whole-sweep
variant inside ``torch._higher_order_ops.scan`` (no faster per step, ~100 s to compile);
``-ffp-contract=fast`` (3–5 % at the price of eager-different rounding; the kernels are
built with ``-ffp-contract=off`` for the same reason).

Numbers equal the eager engine's up to round-off (unrolled products and sums add in a naive
order): float64 agrees to ~1e-16 relative per step and to 1e-12 over the tests' rollouts.
"""
from __future__ import annotations

import contextlib
import dataclasses
import gc
import logging
import os
import shutil

import torch
from torch.overrides import TorchFunctionMode

from .closed_loop import ClosedLoop, closed_loop_step, closed_loop_step_vjp
from .compiled_lanes import NotLanes, lanes
from .kernel_cache import compiler, private_dir, unsafe_reason, user_cache_root
from .sweep_kernel import _SweepKernel

log = logging.getLogger(__name__)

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
    cxx = compiler()
    if shutil.which(cxx) is None:
        raise RuntimeError(f"the compiled engine needs a C++ compiler ({cxx!r} not found on PATH, "
                           "set CXX to choose one); use path='eager' instead")


def _private_inductor_cache():
    """Before inductor compiles (and loads what its cache holds): if its cache directory
    could be written by another user (:func:`.kernel_cache.unsafe_reason`), point it, for
    the rest of this process, at ``<user cache>/inductor`` (``~/.cache/metatune_torch/inductor``,
    mode 0700; a private temporary one if that fails too), with a warning naming both."""
    from torch._inductor.runtime.cache_dir_utils import cache_dir

    current = cache_dir()  # creates it if missing, as inductor itself would
    why = unsafe_reason(current)
    if why is None:
        return
    safe = private_dir(os.path.join(user_cache_root(), "inductor"))
    log.warning("inductor's cache %s %s: code cached there is not loaded; TORCHINDUCTOR_CACHE_DIR set to %s "
                "for this run", current, why, safe)
    os.environ["TORCHINDUCTOR_CACHE_DIR"] = safe
    from torch._inductor.utils import clear_caches
    clear_caches()  # what inductor remembered of the old directory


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
        _private_inductor_cache()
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

    def _lane_graph(self, fn, args, fm):
        """``fn(loop, *args)`` as a lane graph (:func:`lane_graph`)."""
        loop = self.loop
        return lane_graph(lambda *a: fn(loop, *a), args, fm)

    def _compile_lanes(self, fn, args, fm):
        from torch._inductor.compile_fx import compile_fx

        gm = self._lane_graph(fn, args, fm)
        with torch._inductor.config.patch(LANE_OPTIONS):
            return compile_fx(gm, list(fm))

    # ---- the C++ sweep kernels (one call per sweep) -------------------------------------
    def _kernel(self, fn, args, carry=None):
        """The :class:`.sweep_kernel._SweepKernel` of ``fn`` for these feature shapes, dtype and loop config,
        or None where it cannot be written (then the per-step inductor graphs serve). One
        kernel serves every batch size: B is an argument of the C++ code."""
        if args[0].device.type != "cpu":
            return None
        key = ("sweep", fn.__name__, tuple((tuple(a.shape[1:]), a.dtype) for a in args), _fingerprint(self.loop))
        if key not in self._graphs:
            self._graphs[key] = self._compile_kernel(fn, args, carry)
        return self._graphs[key]

    def _compile_kernel(self, fn, args, carry):
        args = tuple(a.detach() for a in args)
        fm = [_fm(a) for a in args]
        try:
            with torch.no_grad():
                fn(self.loop, *args)  # modules cache their constants on first use (see _compile)
                with _UnrollSmallMatmuls():
                    gm = self._lane_graph(fn, args, fm)
                return _SweepKernel(gm, args[0].dtype, carry)
        except NotLanes:
            return None
        except Exception as e:
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            raise RuntimeError(f"the compiled engine failed to compile {fn.__name__} ({type(e).__name__}: "
                               f"{first}); use path='eager' instead") from e

    def sweeper(self, x0, xh0, y0, ref, dist, noise):
        """A rollout of ``ref.shape[1]`` steps in preallocated feature-major buffers (see
        :class:`_Rollout`), for ``rollout.simulate``."""
        _refuse_graphs((x0, xh0, ref, dist, noise))
        return _Rollout(self, x0, xh0, y0, ref, dist, noise)

    # ---- one step ----------------------------------------------------------------------
    def step(self, x, xh, r, d, n_next, gains):
        out = self.steps(x, xh, *(t[:, None] for t in (r, d, n_next, gains)))
        return tuple(o[:, 0] for o in out)

    def step_vjp(self, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
        out = self.steps_vjp(*(t[:, None] for t in (x, xh, u, y_next, x_next, r, d, n_next, gains)), w, lam_x, lam_xh)
        return (*out[:2], *(o[:, 0] for o in out[2:]))

    # ---- sweeps ---------------------------------------------------------------------------
    def steps(self, x, xh, r, d, n_next, gains):
        _refuse_graphs((x, xh, r, d, n_next, gains))
        B, K = r.shape[:2]
        kern = self._kernel(closed_loop_step, (x, xh, r[:, 0], d[:, 0], n_next[:, 0], gains[:, 0]))
        if kern is None:
            return self._steps_per_call(x, xh, r, d, n_next, gains)
        X, XH = (x.new_empty(K + 1, t.shape[1], B) for t in (x, xh))
        Y = x.new_empty(K + 1, kern.out_rows[3], B)
        U, ELL = x.new_empty(K, kern.out_rows[0], B), x.new_empty(K, B)
        X[0].copy_(x.detach().t())
        XH[0].copy_(xh.detach().t())
        _fwd_into(kern, K, (X, XH, Y, U, ELL), 0, r, d, n_next, gains, None)
        return U.permute(2, 0, 1), ELL.t(), X[1:].permute(2, 0, 1), Y[1:].permute(2, 0, 1), XH[1:].permute(2, 0, 1)

    def steps_vjp(self, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
        series = (x, xh, u, y_next, x_next, r, d, n_next, gains)
        _refuse_graphs((*series, w, lam_x, lam_xh))
        B, K = u.shape[:2]
        # lam_x, lam_xh (inputs 10, 11) come from the previous step's outputs 0, 1
        kern = self._kernel(closed_loop_step_vjp, (*(t[:, 0] for t in series), w, lam_x, lam_xh), carry={10: 0, 11: 1})
        if kern is None:
            return self._steps_vjp_per_call(*series, w, lam_x, lam_xh)
        carried = [x.new_empty(2, n, B) for n in kern.out_rows[:2]]
        grads = [x.new_empty(K, n, B) for n in kern.out_rows[2:]]
        w = w.detach()
        ins = [_series(t) for t in series] + [(w, 0, 0, w.stride(0), None), _series(lam_x), _series(lam_xh)]
        outs = [(c, c.stride(0), c.stride(1), True) for c in carried] + [(g, g.stride(0), g.stride(1), False)
                                                                        for g in grads]
        with torch.no_grad():
            kern(K, B, True, ins, outs)
        lam = [c[(K - 1) % 2].t() for c in carried]  # the last step written: slot (K - 1) % 2
        return (*lam, *(g.permute(2, 0, 1) for g in grads))

    # ---- per-step inductor graphs (where no sweep kernel can be written) ------------------
    def _steps_per_call(self, x, xh, r, d, n_next, gains):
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

    def _steps_vjp_per_call(self, x, xh, u, y_next, x_next, r, d, n_next, gains, w, lam_x, lam_xh):
        series = (x, xh, u, y_next, x_next, r, d, n_next, gains)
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


class _Rollout:
    """The rollout's trajectories in feature-major buffers, filled in place chunk by chunk:
    ``x``, ``xh``, ``y`` as ``(N + 1, n, B)`` with slot 0 the initial state, ``u`` as
    ``(N, 4, B)``, ``ell`` as ``(N, B)``. The sweep kernel reads each step's state from its
    slot and writes the next one into the next slot, so the trajectory is never stacked,
    concatenated or copied; :meth:`outputs` hands out ``(B, N(+1), n)`` views of it, which
    the adjoint's sweep reads back in place."""

    def __init__(self, engine, x0, xh0, y0, ref, dist, noise):
        B, N = ref.shape[:2]
        self.engine, self.ref, self.dist, self.noise = engine, ref.detach(), dist.detach(), noise.detach()
        self.X, self.XH, self.Y = (x0.new_empty(N + 1, t.shape[1], B) for t in (x0, xh0, y0))
        self.X[0].copy_(x0.detach().t())
        self.XH[0].copy_(xh0.detach().t())
        self.Y[0].copy_(y0.detach().t())
        self.U = self.ELL = None

    def state(self, k):
        """``(x, y, xh)`` at step k, ``(B, n)`` views."""
        return self.X[k].t(), self.Y[k].t(), self.XH[k].t()

    def run(self, k0, k1, gains, index):
        """Steps ``k0 .. k1 - 1`` with the gains ``gains[:, index[k - k0]]`` (``gains``
        ``(B, J, 18)``, ``index`` ``(k1 - k0,)`` int64)."""
        eng, X = self.engine, self.X
        _refuse_graphs((gains,))
        r, d, n = self.ref[:, k0:k1], self.dist[:, k0:k1], self.noise[:, k0 + 1:k1 + 1]
        gains = gains.detach()
        x, y, xh = self.state(k0)
        kern = eng._kernel(closed_loop_step, (x, xh, r[:, 0], d[:, 0], n[:, 0], gains[:, int(index[0])]))
        if self.U is None:
            N, B = X.shape[0] - 1, X.shape[-1]
            self.U = X.new_empty(N, kern.out_rows[0] if kern else U_DIM, B)
            self.ELL = X.new_empty(N, B)
        if kern is None:  # per-step graphs, their results copied into the buffers
            out = eng._steps_per_call(x, xh, r, d, n, gains.transpose(0, 1)[index].transpose(0, 1))
            for buf, o, first in zip((self.U, self.ELL, X, self.Y, self.XH), out, (0, 0, 1, 1, 1)):
                buf[k0 + first:k1 + first].copy_(o.permute(1, 2, 0) if o.dim() == 3 else o.t())
            return
        _fwd_into(kern, k1 - k0, (X, self.XH, self.Y, self.U, self.ELL), k0, r, d, n, gains, index)

    def outputs(self):
        """``(u, ell, x, y, xh)`` as ``(B, N(+1), n)`` views of the buffers."""
        return (self.U.permute(2, 0, 1), self.ELL.t(), self.X.permute(2, 0, 1), self.Y.permute(2, 0, 1),
                self.XH.permute(2, 0, 1))


U_DIM = 4  # the command's width, for the buffers of a rollout without a sweep kernel


def _fwd_into(kern, K, bufs, k0, r, d, n_next, gains, index):
    """K closed-loop steps from slot ``k0`` of the feature-major buffers ``(X, XH, Y, U, ELL)``
    (the states read from slot k, the next ones written to slot k + 1); ``r``, ``d``,
    ``n_next`` batch-first series of the K steps read in place; ``gains`` the K per-step
    gains ``(B, K, 18)``, or with ``index`` the table ``(B, J, 18)`` read at ``index[k]``."""
    X, XH, Y, U, ELL = bufs
    B = X.shape[-1]
    state = lambda buf, k: (buf[k], buf.stride(0), buf.stride(1), 1, None)  # noqa: E731
    g = _series(gains) if index is None else (gains[:, 0], gains.stride(1), gains.stride(2), gains.stride(0),
                                              index)
    ins = [state(X, k0), state(XH, k0), _series(r), _series(d), _series(n_next), g]
    outs = [(U[k0], U.stride(0), U.stride(1), False), (ELL[k0], ELL.stride(0), 0, False),
            (X[k0 + 1], X.stride(0), X.stride(1), False), (Y[k0 + 1], Y.stride(0), Y.stride(1), False),
            (XH[k0 + 1], XH.stride(0), XH.stride(1), False)]
    with torch.no_grad():
        kern(K, B, False, ins, outs)


def _series(t):
    """A batch-first series ``(B, K, n)`` (or one step ``(B, n)``, constant in time) as a sweep
    kernel input, read in place."""
    t = t.detach()
    if t.dim() == 2:
        return (t, 0, t.stride(1), t.stride(0), None)
    return (t[:, 0], t.stride(1), t.stride(2), t.stride(0), None)


def lane_graph(fn, args, fm=None):
    """``fn(*args)`` traced (batch-first, at ``_B_TRACE`` tasks, functionalised) and rewritten
    to lanes (:mod:`.compiled_lanes`), traced again on the feature-major ``fm`` (default: the
    ``(n, B)`` copies of ``args``): a graph of pointwise ops on ``(B,)`` rows, the input of
    both C++ writers (:mod:`.sweep_kernel`, :mod:`.step_codegen`). Raises NotLanes where the
    rewrite does not fit. Callers wrap it in :class:`_UnrollSmallMatmuls` and call ``fn``
    once eagerly first (modules cache constant tensors on first use, which the trace bakes in)."""
    from torch.fx.experimental.proxy_tensor import make_fx

    fm = [_fm(a) for a in args] if fm is None else fm
    wide = [torch.empty(_B_TRACE, *a.shape[1:], dtype=a.dtype, device=a.device) for a in args]
    gm = make_fx(torch.func.functionalize(fn, remove="mutations_and_views"),
                 tracing_mode="fake", _allow_non_fake_inputs=True)(*wide)
    return make_fx(lanes(gm, _B_TRACE), tracing_mode="fake", _allow_non_fake_inputs=True)(*fm)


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
