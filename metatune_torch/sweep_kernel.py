"""The lane graph of a step as one C++ sweep kernel: K steps in one call, no Python per step.

:func:`sweep_source` writes a lane graph (:mod:`.compiled_lanes`: plain pointwise arithmetic
on ``(B,)`` rows) line by line as C++ on AVX-512 vectors of the batch, inside one loop over
the K steps of a sweep: each step's rows are read from and written to strided series in
place, a carried value (the adjoint's ``λ``) passed from one step's output to the next
step's input. Each op is written with the rounding of the eager ATen kernel it stands for
(no FMA contraction, NaN-propagating min/max, the special exponents of ``pow``, sin/cos/pow
from the SLEEF functions ATen's vector code calls), so the kernel gives the eager numbers.

:class:`_SweepKernel` builds that source once with g++ (``-O2 -march=native
-ffp-contract=off``) into a shared library cached in a private per-user directory
(:mod:`.kernel_cache`: ``~/.cache/metatune_torch/sweeps`` by default, loaded only if it
matches the digest its build recorded), keyed by the source, compiler, flags, torch version
and CPU (model and feature flags: ``-march=native`` code must not be reused on another
machine sharing the cache dir), loads it with ctypes and calls it on tensors' data
pointers. B is an argument of the code, so one kernel serves every batch size.

The compiled engine (:mod:`.compiled`) uses it for every sweep on CPU with AVX-512. Where it
cannot be written — an op it has no form for, a graph the lane rewrite does not fit, a CPU
without AVX-512, a torch exporting no SLEEF function a graph needs — both raise
:class:`.compiled_lanes.NotLanes` and the engine falls back to per-step inductor graphs
called from a Python loop (and on a CUDA device it is never tried).
"""
from __future__ import annotations

import operator
import os

import numpy as np
import torch

from .compiled_lanes import NotLanes
from .kernel_cache import compiler, load_library

aten = torch.ops.aten


# ---- the lane graph as C++ source ------------------------------------------------------------
#
# Why not inductor: it fuses the lane graph of a step into one loop over the batch, but every
# call then pays ~50 µs of fixed cost (a tensor handle per row buffer and output slice, AOT's
# Python wrapper), which is most of a step at B = 64; and the steps are called from Python,
# each output stacked afterwards. The C++ here runs the K steps of a sweep in one call.

_VEC = {torch.float64: ("double", 8, "__mmask8", "pd", "d8"), torch.float32: ("float", 16, "__mmask16", "ps", "f16")}


def _lit(v, ctype):
    """A python number as a C++ literal of ``ctype`` (the eager op casts its scalar so too)."""
    v = float(v)
    if v != v:
        return f"(({ctype})__builtin_nan(\"\"))"
    if v in (float("inf"), float("-inf")):
        return f"(({ctype})({'-' if v < 0 else ''}__builtin_inf()))"
    return f"(({ctype}){v!r})"


class _Emitter:
    """Walks a lane graph (every value a (B,) row or a 0-d constant) and writes C++.

    The op table (:meth:`expr`) is written against a small vocabulary that the code around
    it defines: value types ``V`` (a number) and ``M`` (a truth value), ``splat``, ``VSQRT``,
    ``VABS``, ``VMAX``/``VMIN`` (NaN-propagating), ``p_sin``/``p_cos``/``p_pow``, ``MTRUE``/
    ``MFALSE``, and the C operators. Here they are AVX-512 vectors of the batch; the scalar
    step (:mod:`.step_codegen`) defines them on plain numbers and overrides :meth:`load`
    and :attr:`NOT` (the only spellings that differ), so both share this one table."""

    NOT = "~"  # logical not of an ``M``: bitwise on vector masks (``!`` on a scalar bool)

    def __init__(self, gm: torch.fx.GraphModule, dtype, ctype=None):
        self.gm, self.dtype = gm, dtype
        self.ctype = ctype or _VEC[dtype][0]  # the C++ type literals are cast to
        self.lines, self.names, self.n = [], {}, 0
        self.uses = {"sin": False, "cos": False, "pow": False}

    def load(self, row):
        """The expression reading input row ``row`` (index into the kernel's row table)."""
        return f"LD(I[{row}] + b, km)"

    def fresh(self):
        self.n += 1
        return f"t{self.n}"

    def emit(self, expr, kind="V"):
        name = self.fresh()
        self.lines.append(f"    const {kind} {name} = {expr};")
        return name

    def kind(self, node):
        dt = node.meta["val"].dtype
        if dt == torch.bool:
            return "M"
        if dt != self.dtype:
            raise NotLanes(f"{node.format_node()}: dtype {dt} in a {self.dtype} kernel")
        return "V"

    def operand(self, a, kind="V"):
        """A node or python scalar operand as a C++ vector expression."""
        if isinstance(a, torch.fx.Node):
            return self.names[a]
        if isinstance(a, bool):
            return "MTRUE" if a else "MFALSE"
        if isinstance(a, (int, float)):
            return f"splat({_lit(a, self.ctype)})"
        raise NotLanes(f"operand {a!r}")

    def run(self, placeholders_rows, output_rows):
        """``placeholders_rows``: per placeholder, the index of its first row in the kernel's
        input row table; ``output_rows``: filled with (row table index, value name)."""
        rows = {}
        ph = iter(placeholders_rows)
        for node in self.gm.graph.nodes:
            if node.op == "placeholder":
                first, nrows = next(ph)
                rows[node] = (first, nrows)
                if node.meta["val"].dim() == 1:  # a (B,) input: its one row
                    self.names[node] = self.emit(self.load(first))
            elif node.op == "output":
                r = 0
                for v in node.args[0]:
                    for name in self.out_rows(v):
                        output_rows.append((r, name))
                        r += 1
            elif node.op == "call_function":
                self.call(node, rows)
            else:
                raise NotLanes(f"node kind {node.op}")

    def out_rows(self, v):
        t = v.target if isinstance(v, torch.fx.Node) else None
        if t in (aten.view.default, aten.expand.default, aten.clone.default):
            return self.out_rows(v.args[0])
        if t is aten.stack.default and v.kwargs.get("dim", v.args[1] if len(v.args) > 1 else 0) == 0:
            return [n for a in v.args[0] for n in self.out_rows(a)]
        if isinstance(v, torch.fx.Node) and v in self.names and v.meta["val"].dim() <= 1:
            if self.kind(v) != "V":
                raise NotLanes("a boolean output")
            return [self.names[v]]
        raise NotLanes(f"output {v}")

    def call(self, node, rows):
        t, a, kw = node.target, node.args, node.kwargs
        if t is aten.unbind.int:
            if a[0].op != "placeholder" or (a[1] if len(a) > 1 else 0) != 0:
                raise NotLanes("unbind of a computed value")
            return
        if t is operator.getitem:
            src = a[0]
            if src.op == "call_function" and src.target is aten.unbind.int:
                first, nrows = rows[src.args[0]]
                self.names[node] = self.emit(self.load(first + a[1]))
                return
            raise NotLanes("getitem of a computed value")
        if t in (aten.stack.default, aten.view.default, aten.expand.default) and node.meta["val"].dim() != 1 \
                or t is aten.stack.default:
            return  # output assembly, read by out_rows
        if t in (aten.view.default, aten.expand.default, aten.clone.default):
            self.names[node] = self.names[a[0]]
            return
        expr = self.expr(node, t, a, kw)
        self.names[node] = self.emit(expr, self.kind(node))

    def expr(self, node, t, a, kw):
        o = self.operand
        c = self.ctype
        name = t._opname if isinstance(t, torch._ops.OpOverload) else str(t)
        overload = t._overloadname if isinstance(t, torch._ops.OpOverload) else ""
        if name == "scalar_tensor":
            v = a[0]
            if kw.get("dtype") == torch.bool:
                return "MTRUE" if v else "MFALSE"
            return f"splat({_lit(v, c)})"
        if name in ("zeros_like", "ones_like"):
            one = name == "ones_like"
            if node.meta["val"].dtype == torch.bool:
                return "MTRUE" if one else "MFALSE"
            return f"splat({_lit(1.0 if one else 0.0, c)})"
        if name == "_to_copy":
            src = a[0].meta["val"].dtype
            dst = node.meta["val"].dtype
            if src == dst:
                return o(a[0])
            if src == torch.bool and dst == self.dtype:
                return f"({o(a[0])} ? splat(1) : splat(0))"
            raise NotLanes(f"conversion {src} -> {dst}")
        if kw and name not in ("add", "sub", "addcmul", "rsub") or (kw and set(kw) - {"alpha", "value"}):
            raise NotLanes(f"{node.format_node()}: keyword arguments")
        binary = {"mul": "*", "div": "/", "lt": "<", "gt": ">", "le": "<=", "ge": ">=", "eq": "==", "ne": "!=",
                  "bitwise_and": "&", "bitwise_or": "|", "logical_and": "&", "logical_or": "|"}
        if name in binary and len(a) == 2:
            if name == "div" and overload not in ("Tensor", "Scalar"):
                raise NotLanes("div with a rounding mode")
            if name.startswith(("bitwise", "logical")) and any(self.kind(x) != "M" for x in a
                                                             if isinstance(x, torch.fx.Node)):
                raise NotLanes("bitwise op on numbers")
            return f"({o(a[0])} {binary[name]} {o(a[1])})"
        if name in ("add", "sub"):
            alpha = kw.get("alpha", a[2] if len(a) > 2 else 1)
            rhs = o(a[1]) if alpha == 1 else f"(splat({_lit(alpha, c)}) * {o(a[1])})"
            return f"({o(a[0])} {'+' if name == 'add' else '-'} {rhs})"
        if name == "rsub":  # other - alpha * self
            alpha = kw.get("alpha", a[2] if len(a) > 2 else 1)
            lhs = o(a[0]) if alpha == 1 else f"(splat({_lit(alpha, c)}) * {o(a[0])})"
            return f"({o(a[1])} - {lhs})"
        if name == "addcmul":  # ATen: self + value * t1 * t2, left to right
            value = kw.get("value", a[3] if len(a) > 3 else 1)
            return f"({o(a[0])} + (splat({_lit(value, c)}) * {o(a[1])}) * {o(a[2])})"
        if name == "neg":
            return f"(-{o(a[0])})"
        if name == "reciprocal":
            return f"(splat(1) / {o(a[0])})"
        if name == "sqrt":
            return f"VSQRT({o(a[0])})"
        if name == "abs":
            return f"VABS({o(a[0])})"
        if name in ("sin", "cos"):
            self.uses[name] = True
            return f"p_{name}({o(a[0])})"
        if name == "pow" and overload == "Tensor_Scalar":
            e = float(a[1])
            x = o(a[0])
            special = {2.0: f"({x} * {x})", 3.0: f"({x} * {x} * {x})", 1.0: x,
                       0.5: f"VSQRT({x})", -0.5: f"(splat(1) / VSQRT({x}))", -1.0: f"(splat(1) / {x})",
                       -2.0: f"(splat(1) / ({x} * {x}))"}
            if e in special:  # ATen's pow(tensor, scalar) special-cases these exponents
                return special[e]
            self.uses["pow"] = True
            return f"p_pow({x}, splat({_lit(e, c)}))"
        if name in ("maximum", "minimum"):
            return f"V{name[:3].upper()}({o(a[0])}, {o(a[1])})"
        if name in ("clamp", "clamp_min", "clamp_max"):
            lo = a[1] if name in ("clamp", "clamp_min") and len(a) > 1 else None
            hi = a[2] if name == "clamp" and len(a) > 2 else (a[1] if name == "clamp_max" else None)
            x = o(a[0])
            if lo is not None:
                x = f"VMAX({x}, {o(lo)})"
            if hi is not None:
                x = f"VMIN({x}, {o(hi)})"
            return x
        if name == "where" and overload == "self":
            return f"({o(a[0])} ? {o(a[1])} : {o(a[2])})"
        if name == "lerp":  # ATen's scalar lerp: weight < 0.5 from the start, else from the end
            s, e, w = o(a[0]), o(a[1]), o(a[2])
            return (f"(VABS({w}) < splat(0.5) ? {s} + {w} * ({e} - {s}) "
                    f": {e} - ({e} - {s}) * (splat(1) - {w}))")
        if name == "logical_not" or name == "bitwise_not" and self.kind(a[0]) == "M":
            return f"({self.NOT}{o(a[0])})"
        raise NotLanes(f"op {t} has no C++ form here")


_PRELUDE = r"""
#include <immintrin.h>
#include <stdint.h>
typedef {E} E;
typedef E V __attribute__((vector_size(64)));
typedef __typeof__(V{{}} < V{{}}) M;
typedef {MASK} KM;
static const int64_t W = {W};
static inline V splat(E x) {{ return (V)_mm512_set1_{S}(x); }}
static inline V LD(const E* p, KM k) {{ return (V)_mm512_maskz_loadu_{S}(k, p); }}
static inline void ST(E* p, KM k, V v) {{ _mm512_mask_storeu_{S}(p, k, (__m512{T})v); }}
static inline V VSQRT(V a) {{ return (V)_mm512_sqrt_{S}((__m512{T})a); }}
static inline V VABS(V a) {{ return (V)_mm512_abs_{S}((__m512{T})a); }}
// torch.maximum/minimum: a NaN operand is the result
static inline V VMAX(V a, V b) {{ V m = a > b ? a : b; m = b != b ? b : m; return a != a ? a : m; }}
static inline V VMIN(V a, V b) {{ V m = a < b ? a : b; m = b != b ? b : m; return a != a ? a : m; }}
#define MTRUE (splat(0) == splat(0))
#define MFALSE (splat(0) != splat(0))
typedef __m512{T} (*un_fn)(__m512{T});
typedef __m512{T} (*bin_fn)(__m512{T}, __m512{T});
static un_fn f_sin, f_cos;
static bin_fn f_pow;
static inline V p_sin(V a) {{ return (V)f_sin((__m512{T})a); }}
static inline V p_cos(V a) {{ return (V)f_cos((__m512{T})a); }}
static inline V p_pow(V a, V b) {{ return (V)f_pow((__m512{T})a, (__m512{T})b); }}
extern "C" void set_math(void* s, void* c, void* p) {{ f_sin = (un_fn)s; f_cos = (un_fn)c; f_pow = (bin_fn)p; }}
"""

_SWEEP = r"""
static void step(int64_t B, const E* const* I, E* const* O) {{
  for (int64_t b = 0; b < B; b += W) {{
    const KM km = B - b >= W ? (KM)-1 : (KM)((1ull << (B - b)) - 1);
{BODY}
{STORES}
  }}
}}

// in: per input {NIN}x6 int64: base, stride per step, per row, per task, step index table
// (0: none), gather scratch ((rows, B), used when the task stride is not 1); out: per output
// {NOUT}x4: base, stride per step, per row, carried (then slot t % 2 of a 2-slot buffer).
extern "C" void sweep(int64_t K, int64_t B, int64_t reverse, const int64_t* in, const int64_t* out) {{
  static const int64_t in_rows[] = {{{IN_ROWS}}}, in_first[] = {{{IN_FIRST}}}, carry_from[] = {{{CARRY}}};
  static const int64_t out_rows[] = {{{OUT_ROWS}}}, out_first[] = {{{OUT_FIRST}}};
  const E* I[{NI}];
  E* O[{NO}];
  for (int64_t t = 0; t < K; ++t) {{
    const int64_t k = reverse ? K - 1 - t : t;
    for (int64_t i = 0; i < {NIN}; ++i) {{
      const int64_t* d = in + 6 * i;
      const int64_t c = carry_from[i];
      if (c >= 0 && t > 0) {{
        const int64_t* od = out + 4 * c;
        const E* p = (const E*)od[0] + ((t - 1) % 2) * od[1];
        for (int64_t j = 0; j < in_rows[i]; ++j) I[in_first[i] + j] = p + j * od[2];
        continue;
      }}
      const int64_t slot = d[4] ? ((const int64_t*)d[4])[k] : k;
      const E* p = (const E*)d[0] + slot * d[1];
      if (d[3] == 1) {{
        for (int64_t j = 0; j < in_rows[i]; ++j) I[in_first[i] + j] = p + j * d[2];
      }} else {{
        E* s = (E*)d[5];
        for (int64_t bb = 0; bb < B; ++bb)
          for (int64_t j = 0; j < in_rows[i]; ++j) s[j * B + bb] = p[j * d[2] + bb * d[3]];
        for (int64_t j = 0; j < in_rows[i]; ++j) I[in_first[i] + j] = s + j * B;
      }}
    }}
    for (int64_t o = 0; o < {NOUT}; ++o) {{
      const int64_t* d = out + 4 * o;
      E* p = (E*)d[0] + (d[3] ? t % 2 : k) * d[1];
      for (int64_t j = 0; j < out_rows[o]; ++j) O[out_first[o] + j] = p + j * d[2];
    }}
    step(B, I, O);
  }}
}}
"""


def sweep_source(gm: torch.fx.GraphModule, dtype, carry=None):
    """C++ source of ``sweep(K, B, reverse, in, out)`` running the lane graph ``gm`` (inputs
    ``(n, B)`` or ``(B,)``, outputs likewise) for K steps; ``carry``: {input index: output
    index} fed from one step to the next. Returns ``(source, uses)``, ``uses`` the SLEEF
    functions it calls. Raises :class:`NotLanes` for an op it cannot write."""
    if dtype not in _VEC:
        raise NotLanes(f"dtype {dtype}")
    carry = carry or {}
    ph = [n for n in gm.graph.nodes if n.op == "placeholder"]
    outs = next(n for n in gm.graph.nodes if n.op == "output").args[0]
    in_rows = [1 if p.meta["val"].dim() == 1 else p.meta["val"].shape[0] for p in ph]
    out_rows = [1 if v.meta["val"].dim() <= 1 else int(np.prod(v.meta["val"].shape[:-1])) for v in outs]
    in_first = np.concatenate(([0], np.cumsum(in_rows)[:-1])).astype(int).tolist()
    out_first = np.concatenate(([0], np.cumsum(out_rows)[:-1])).astype(int).tolist()
    em = _Emitter(gm, dtype)
    stores = []
    em.run(list(zip(in_first, in_rows)), stores)
    if len(stores) != sum(out_rows):
        raise NotLanes("output rows do not add up")
    E, W, MASK, S, _ = _VEC[dtype]
    src = _PRELUDE.format(E=E, W=W, MASK=MASK, S=S, T="d" if dtype == torch.float64 else "")
    src += _SWEEP.format(
        BODY="\n".join(em.lines), STORES="\n".join(f"    ST(O[{r}] + b, km, {n});" for r, n in stores),
        NIN=len(ph), NOUT=len(outs), NI=max(1, sum(in_rows)), NO=max(1, sum(out_rows)),
        IN_ROWS=", ".join(map(str, in_rows)), IN_FIRST=", ".join(map(str, in_first)),
        OUT_ROWS=", ".join(map(str, out_rows)), OUT_FIRST=", ".join(map(str, out_first)),
        CARRY=", ".join(str(next((o for i2, o in carry.items() if i2 == i), -1)) for i in range(len(ph))))
    return src, em.uses


# ---- built with g++, cached, called through ctypes ------------------------------------------

class _SweepKernel:
    """A lane graph compiled to C++ by :func:`sweep_source`: ``sweep`` runs K steps in one
    call on strided series (see the C comment in ``_SWEEP`` for the descriptors)."""

    _CXXFLAGS = ("-O2", "-march=native", "-ffp-contract=off", "-shared", "-fPIC", "-w")

    def __init__(self, gm, dtype, carry=None):
        import ctypes
        import hashlib

        if torch.backends.cpu.get_cpu_capability() != "AVX512":
            raise NotLanes("the C++ sweep kernels are written for AVX-512")
        src, uses = sweep_source(gm, dtype, carry)
        tag = "d8" if dtype == torch.float64 else "f16"
        lib_torch = ctypes.CDLL(os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so"))
        fns = []
        for name in ("sin", "cos", "pow"):  # the SLEEF vector functions ATen's own vector code calls
            sym = getattr(lib_torch, f"Sleef_{name}{tag}_u10", None)
            if sym is None and uses[name]:
                raise NotLanes(f"this torch exports no Sleef_{name}{tag}_u10")
            fns.append(ctypes.cast(sym, ctypes.c_void_p).value if sym is not None else None)
        cxx = compiler()
        # -march=native: the CPU is part of the key, in case a cache dir is shared between machines
        digest = hashlib.sha256("\n".join((src, cxx, *self._CXXFLAGS, torch.__version__, _cpu_id())).encode())
        # a private per-user directory; the library is loaded only if it matches the digest
        # its build recorded, else rebuilt (kernel_cache)
        self.lib = load_library(digest.hexdigest()[:32], src, cxx, self._CXXFLAGS)
        self.lib.set_math(*(ctypes.c_void_p(f) for f in fns))
        self.lib.sweep.argtypes = [ctypes.c_int64, ctypes.c_int64, ctypes.c_int64, ctypes.c_void_p, ctypes.c_void_p]
        self.lib.sweep.restype = None
        self.dtype = dtype
        # rows of each output ((n, B) -> n, (B,) -> 1), for the caller's buffers
        out = next(n for n in gm.graph.nodes if n.op == "output").args[0]
        self.out_rows = [1 if v.meta["val"].dim() <= 1 else v.meta["val"].shape[0] for v in out]

    def __call__(self, K, B, reverse, ins, outs):
        """``ins``: per graph input ``(tensor, step_stride, row_stride, task_stride, index)``,
        the tensor's ``data_ptr`` the first step's first row; ``index``: None or an int64
        table of K step slots. ``outs``: per output ``(tensor, step_stride, row_stride, carried)``,
        task stride 1. Strides in elements."""
        keep = []  # scratch and tables alive until the call returns
        d_in = []
        for t, sk, sj, sb, idx in ins:
            assert t.dtype == self.dtype
            scratch = 0
            if sb != 1:  # gathered into (rows, B) per step
                s = torch.empty(1 if t.dim() == 1 else t.shape[-1], B, dtype=t.dtype)
                keep.append(s)
                scratch = s.data_ptr()
            if idx is not None:
                idx = idx.to(torch.int64).contiguous()
                keep.append(idx)
            d_in += [t.data_ptr(), sk, sj, sb, 0 if idx is None else idx.data_ptr(), scratch]
        d_out = []
        for t, sk, sj, carried in outs:
            assert t.dtype == self.dtype
            d_out += [t.data_ptr(), sk, sj, int(carried)]
        di = torch.tensor(d_in, dtype=torch.int64)
        do = torch.tensor(d_out, dtype=torch.int64)
        self.lib.sweep(K, B, int(reverse), di.data_ptr(), do.data_ptr())


def _cpu_id():
    """The CPU's model and feature flags (Linux), or the platform's processor name."""
    import platform
    try:
        with open("/proc/cpuinfo") as f:
            return "".join(sorted({ln for ln in f if ln.startswith(("model name", "flags"))}))
    except OSError:
        return platform.processor() or platform.machine()

