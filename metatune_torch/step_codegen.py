"""The flown observer + controller step as plain scalar C++, generated from the torch modules.

A companion computer (or, later, a PX4 module) runs one vehicle at the control rate, where
the torch modules spend nearly all of their ~1 ms per tick in per-op dispatch. This module
writes the *same* maps as C++ instead of keeping a second hand-written copy of the maths:
``ExtendedStateObserver.predicted_measurement`` and ``.step`` (incl. the nominal motor lag
and rotor-saturation model) and ``GeometricController.step`` with ``.desired`` (incl.
``ControllerLimits``: drag feed-forward, thrust / tilt bounds, ``f ≥ 0``, the yaw clamp) are
traced to ATen graphs and rewritten to lane graphs by the compiled engine's own pipeline
(:func:`.compiled.lane_graph`: every value one scalar row), and each op is written with the
op table of :mod:`.sweep_kernel` (:class:`.sweep_kernel._Emitter`; only the spelling of a
load and of logical not differ), here on plain numbers instead of AVX-512 vectors.

What comes out is a header/source pair (:func:`step_sources`, :func:`write_step_sources`):
``template <typename T>`` functions instantiated for ``double`` (``*_f64``) and ``float``
(``*_f32``) behind a C ABI (``extern "C"``), no heap, no intrinsics, no libtorch, libm for
the transcendental functions, meant to be built with ``-O2 -ffp-contract=off`` (no FMA
contraction: the eager ops' rounding) for any target, an ARM flight controller included.
The vehicle, ``dt``, the ESO's shape and the limits are baked in as literals (the header's
comment names them); the gains, the estimate and the reference are arguments.

Entry points (``T`` = double / float; arrays in the layouts of ``layout.py``):

* ``mt_initial(y[15], r[25], xh[28])``: the estimate a flight starts from
  (``OnlineController.initial_estimate`` at the reference sample's velocity and acceleration);
* ``mt_predict(xh[28], y[15])``: the measurement the ESO predicts for its next step;
* ``mt_observe(xh[28], u[4], y[15], psi[6], xh_out[28])``: the ESO update;
* ``mt_control(xh[28], r[25], theta[12], u[4], Rd[9])``: command and desired attitude;
* ``mt_step(...)``: one flown tick for one vehicle, as ``OnlineController.step`` composes
  them: the measurement (``y = NULL``: coast on ``mt_predict``), the ESO update (flag
  ``MT_OBSERVE``; else ``xh_out = xh``), then the controller (flag ``MT_CONTROL``); returns 1
  (and NaN commands) where the estimate or the command is not finite, else 0;
* ``mt_step_batch(B, ...)``: ``mt_step`` over B vehicles (strided inputs), skipping and
  NaN-commanding those already ``diverged`` (sticky flags it updates).

Outputs may alias inputs (every input is read before any output is written).

:class:`FlownStep` builds the source with g++ once (cached by :mod:`.kernel_cache`, keyed by
the source, compiler, flags and machine type) and calls ``mt_step_batch`` through ctypes;
``OnlineController(engine="cpp")`` flies with it. A graph op the scalar form has no spelling
for raises :class:`StepCodegenError` (never a silent fall-back).
"""
from __future__ import annotations

import ctypes
import dataclasses
import functools
import hashlib
import logging
import os
import platform
import shutil
import sys
import time

import numpy as np
import torch

from . import layout as L
from .compiled_lanes import NotLanes
from .kernel_cache import cache_dir, compiler, load_library, verified
from .reference import initial_estimate
from .sweep_kernel import _Emitter

log = logging.getLogger(__name__)

HEADER_NAME, SOURCE_NAME = "metatune_step.h", "metatune_step.cpp"
CXXFLAGS = ("-std=c++17", "-O2", "-ffp-contract=off", "-shared", "-fPIC")
OBSERVE, CONTROL = 1, 2   # mt_step's flags (MT_OBSERVE, MT_CONTROL)
_CTYPES = {torch.float64: ("double", "f64"), torch.float32: ("float", "f32")}
_TRACE_B = 2  # rows of the lane trace (any B: the lane graph is the same for every batch)


class StepCodegenError(ValueError):
    """The flown step holds something the scalar C++ writer cannot express."""


# ---- the maps, traced ------------------------------------------------------------------------

def _maps(observer, controller):
    """``name -> (fn, inputs [(C name, rows)], outputs [(C name, rows)])`` of the four maps."""
    X, U, Y, R, T, P = L.XH_DIM, L.U_DIM, L.Y_DIM, L.REF_DIM, L.G_THETA.stop - L.G_THETA.start, \
        L.G_PSI.stop - L.G_PSI.start

    def control(xh, r, theta):
        return controller.step(xh, r, theta), controller.desired(xh, r, theta).reshape(-1, 9)

    def initial(y, r):  # OnlineController.initial_estimate at the reference's velocity and acceleration
        return (initial_estimate(y[:, L.Y_P], r[:, L.R_V], y[:, L.Y_R], y[:, L.Y_W], r[:, L.R_A], observer.m,
                                 observer.g),)

    return {
        "initial": (initial, [("y", Y), ("r", R)], [("xh", X)]),
        "predict": (lambda xh: (observer.predicted_measurement(xh),), [("xh", X)], [("y", Y)]),
        "observe": (lambda xh, u, y, psi: (observer.step(xh, u, y, psi),),
                    [("xh", X), ("u", U), ("y", Y), ("psi", P)], [("xh_out", X)]),
        "control": (control, [("xh", X), ("r", R), ("theta", T)], [("u", U), ("Rd", 9)]),
    }


def _example(rows, g):
    """Plausible float64 inputs (B = _TRACE_B): rotation entries of the identity, the rest small."""
    t = torch.as_tensor(g.normal(0, 0.1, (_TRACE_B, rows)))
    if rows in (L.XH_DIM, L.Y_DIM, L.REF_DIM):  # an attitude inside: make it one
        start = {L.XH_DIM: L.XH_R.start, L.Y_DIM: L.Y_R.start, L.REF_DIM: L.R_RREF.start}[rows]
        t[:, start:start + 9] = torch.eye(3, dtype=t.dtype).reshape(9)
    if rows == L.XH_DIM or rows == L.U_DIM:  # some thrust
        t[:, L.XH_U.start if rows == L.XH_DIM else 0] = 10.0
    return t


def lane_graphs(observer, controller) -> dict:
    """``name -> (lane graph, inputs, outputs)`` of :func:`_maps`, traced in float64 on the
    CPU (the C++ is templated on the number type; literals are cast to it)."""
    from torch.fx.passes.dialect.common.cse_pass import CSEPass

    from .compiled import _UnrollSmallMatmuls, lane_graph

    g = np.random.default_rng(0)
    out = {}
    for name, (fn, ins, outs) in _maps(observer, controller).items():
        args = [_example(n, g) for _, n in ins]
        try:
            with torch.no_grad():
                fn(*args)  # modules cache their constant tensors on first use; the trace bakes them in
                with _UnrollSmallMatmuls():
                    gm = lane_graph(fn, args)
        except NotLanes as e:
            raise StepCodegenError(f"the flown step of {type(observer).__name__} + {type(controller).__name__} "
                                   f"cannot be written as scalar C++: {name}: {e}") from e
        gm = CSEPass()(gm).graph_module
        gm.graph.eliminate_dead_code()  # e.g. the limit branches only the VJP reads: no unused C locals
        out[name] = (gm, ins, outs)
    return out


# ---- scalar C++ ------------------------------------------------------------------------------

# libm functions ATen's scalar kernels call, which the scalar form spells directly (the AVX-512
# sweep has no vector form for them: there they raise, and its engine falls back)
_LIBM_UNARY = frozenset(("exp", "exp2", "expm1", "log", "log2", "log10", "log1p", "tan", "tanh", "atan", "asin",
                         "acos", "sinh", "cosh", "floor", "ceil", "trunc"))
_LIBM_BINARY = frozenset(("atan2", "hypot"))


class _ScalarEmitter(_Emitter):
    """:class:`.sweep_kernel._Emitter` on plain numbers: input rows are array entries, and a
    few more libm functions have a form."""

    NOT = "!"

    def __init__(self, gm, row_names):
        super().__init__(gm, torch.float64, ctype="T")
        self.row_names = row_names

    def load(self, row):
        return self.row_names[row]

    def expr(self, node, t, a, kw):
        name = t._opname if isinstance(t, torch._ops.OpOverload) else ""
        if not kw and name in _LIBM_UNARY and len(a) == 1:
            return f"std::{name}({self.operand(a[0])})"
        if not kw and name in _LIBM_BINARY and len(a) == 2:
            return f"std::{name}({self.operand(a[0])}, {self.operand(a[1])})"
        if not kw and name == "rsqrt" and len(a) == 1:
            return f"(splat(1) / std::sqrt({self.operand(a[0])}))"
        return super().expr(node, t, a, kw)


def _function(name, gm, ins, outs) -> str:
    """``template <typename T> inline void name(const T* in..., T* out...)`` for one lane graph."""
    ph = [n for n in gm.graph.nodes if n.op == "placeholder"]
    rows = [1 if p.meta["val"].dim() == 1 else p.meta["val"].shape[0] for p in ph]
    if [n for _, n in ins] != rows:
        raise StepCodegenError(f"{name}: traced inputs of {rows} rows, expected {[n for _, n in ins]}")
    row_names = [f"{arg}[{j}]" for arg, n in ins for j in range(n)]
    first = np.concatenate(([0], np.cumsum(rows)[:-1])).astype(int).tolist()
    em = _ScalarEmitter(gm, row_names)
    stores = []
    try:
        em.run(list(zip(first, rows)), stores)
    except NotLanes as e:
        raise StepCodegenError(f"{name}: {e} (the scalar C++ step has no form for it)") from e
    out_names = [f"{arg}[{j}]" for arg, n in outs for j in range(n)]
    if len(stores) != len(out_names):
        raise StepCodegenError(f"{name}: {len(stores)} output rows, expected {len(out_names)}")
    params = ", ".join([f"const T* {a}" for a, _ in ins] + [f"T* {a}" for a, _ in outs])
    body = "\n".join(em.lines)
    store = "\n".join(f"    {out_names[r]} = {v};" for r, v in stores)
    masks = "    using M = bool;\n" if any(ln.lstrip().startswith("const M ") for ln in em.lines) else ""
    return (f"template <typename T>\ninline void {name}({params}) {{\n"
            f"    using V = T;\n{masks}    const auto splat = [](V x) {{ return x; }};\n"
            f"    (void)splat;\n{body}\n    // every input is read above: outputs may alias inputs\n{store}\n}}\n")


def _describe(observer, controller) -> str:
    """What the source bakes in, for its header comment (one item a line)."""
    v = getattr(observer, "vehicle", "?")
    lines = [f"observer   {type(observer).__name__}: dt {getattr(observer, 'dt', '?')} s, "
             f"shape {getattr(observer, 'shape', '?')}, "
             f"motor lag a_n {getattr(observer, 'a_n', '?')}, saturation {getattr(observer, 'saturation', '?')}",
             f"controller {type(controller).__name__}: limits {getattr(controller, 'limits', '?')}",
             f"vehicle    {v}"]
    return "\n".join(" * " + ln.replace("*/", "* /") for ln in lines)


_HEADER = """/* {header} -- GENERATED by metatune_torch.step_codegen (write_step_sources) from the traced
 * torch step (ExtendedStateObserver.predicted_measurement / .step, GeometricController.step /
 * .desired). Do not edit by hand: regenerate it from the modules.
 *
 * Baked in:
{describe}
 *
 * Arrays in the layouts of metatune_torch/layout.py: xh estimate (p, v, d_f world NED; R body
 * FRD -> world, row-major; W rad/s, d_tau N m body; u_hat), y measurement (p m, R, W rad/s),
 * u command (f N, tau N m body FRD), r reference sample (p_d, v_d, a_d, yaw, W_d, dW_d, R_ref),
 * gains theta (k_p, k_v, k_R, k_W) then psi (beta1..beta6), Rd desired attitude (row-major).
 * Outputs may alias inputs. Build with -O2 -ffp-contract=off (no FMA contraction).
 */
#ifndef METATUNE_STEP_H
#define METATUNE_STEP_H
#include <stdint.h>

#define MT_XH_DIM {XH}
#define MT_U_DIM {U}
#define MT_Y_DIM {Y}
#define MT_REF_DIM {R}
#define MT_GAIN_DIM {G}
#define MT_THETA_OFFSET {T0}
#define MT_PSI_OFFSET {P0}
#define MT_OBSERVE {OBS}  /* mt_step flag: update the observer with the measurement (else xh_out = xh) */
#define MT_CONTROL {CTL}  /* mt_step flag: run the controller on the updated estimate */

#ifdef __cplusplus
extern "C" {{
#endif
{decls}
#ifdef __cplusplus
}}
#endif
#endif  /* METATUNE_STEP_H */
"""

_DECLS = """/* {E}: the estimate a flight starts from: measurement y (pose, rate), the velocity and
 * acceleration of reference sample r, no disturbance, the wrench that holds that acceleration */
void mt_initial_{S}(const {E}* y, const {E}* r, {E}* xh);
/* {E}: the measurement the observer predicts for its next step (coasting: no fresh sample) */
void mt_predict_{S}(const {E}* xh, {E}* y);
/* {E}: the observer update xh_out = o(xh, u, y; psi) */
void mt_observe_{S}(const {E}* xh, const {E}* u, const {E}* y, const {E}* psi, {E}* xh_out);
/* {E}: the command u = h(xh, r; theta) and the desired attitude it steers to (Rd may be NULL) */
void mt_control_{S}(const {E}* xh, const {E}* r, const {E}* theta, {E}* u, {E}* Rd);
/* {E}: one flown tick. y NULL: coast on mt_predict (y_out, if not NULL, gets the measurement
 * used); flags MT_OBSERVE | MT_CONTROL. Returns 1, with NaN in u and Rd, where the estimate
 * or the command is not finite (diverged), else 0. */
int mt_step_{S}(const {E}* xh, const {E}* u_prev, const {E}* y, const {E}* psi, const {E}* r,
        const {E}* theta, int flags, {E}* xh_out, {E}* u, {E}* Rd, {E}* y_out);
/* {E}: mt_step for B vehicles; rows of xh, u_prev, xh_out, u, Rd, y_out contiguous, of y, r and
 * the gains (MT_GAIN_DIM wide: theta, psi) strided (in elements; 0 shares one row). diverged
 * (B flags, may be NULL) is sticky: a flagged vehicle is not computed (xh_out = xh, NaN
 * command), a vehicle that diverges is flagged. Returns the number of flagged vehicles. */
int64_t mt_step_batch_{S}(int64_t B, const {E}* xh, const {E}* u_prev, const {E}* y, int64_t y_stride,
        const {E}* gains_prev, int64_t gains_prev_stride, const {E}* r, int64_t r_stride,
        const {E}* gains, int64_t gains_stride, int flags, {E}* xh_out, {E}* u, {E}* Rd, {E}* y_out,
        uint8_t* diverged);
"""

_PRELUDE = """// {source} -- GENERATED by metatune_torch.step_codegen from the traced torch step; do not
// edit by hand. Each line is one ATen op with its eager rounding (no FMA: build with
// -ffp-contract=off; NaN-propagating min/max); libm for sqrt/sin/cos/pow.
#include "{header}"

#include <cmath>
#include <cstdint>

namespace {{

constexpr bool MTRUE = true, MFALSE = false;
template <typename V> inline V VSQRT(V a) {{ return std::sqrt(a); }}
template <typename V> inline V VABS(V a) {{ return std::fabs(a); }}
// torch.maximum/minimum: a NaN operand is the result
template <typename V> inline V VMAX(V a, V b) {{ return std::isnan(a) ? a : std::isnan(b) ? b : a > b ? a : b; }}
template <typename V> inline V VMIN(V a, V b) {{ return std::isnan(a) ? a : std::isnan(b) ? b : a < b ? a : b; }}
template <typename V> inline V p_sin(V a) {{ return std::sin(a); }}
template <typename V> inline V p_cos(V a) {{ return std::cos(a); }}
template <typename V> inline V p_pow(V a, V b) {{ return std::pow(a, b); }}

"""

_COMPOSE = """
template <typename T>
inline bool all_finite(const T* a, int n) {{
    for (int i = 0; i < n; ++i)
        if (!std::isfinite(a[i])) return false;
    return true;
}}

template <typename T>
inline void fill_nan(T* a, int n) {{
    for (int i = 0; i < n; ++i) a[i] = (T)NAN;
}}

template <typename T>
inline int step(const T* xh, const T* u_prev, const T* y, const T* psi, const T* r, const T* theta,
                int flags, T* xh_out, T* u, T* Rd, T* y_out) {{
    T y_pred[{Y}];
    if (!y) {{  // no fresh measurement: coast on the observer's own prediction
        predict<T>(xh, y_pred);
        y = y_pred;
    }}
    if (y_out && y_out != y)
        for (int i = 0; i < {Y}; ++i) y_out[i] = y[i];
    if (flags & {OBS}) {{
        observe<T>(xh, u_prev, y, psi, xh_out);
    }} else if (xh_out != xh) {{
        for (int i = 0; i < {XH}; ++i) xh_out[i] = xh[i];
    }}
    if (!(flags & {CTL})) return 0;
    T Rd_local[9];
    T* Rd_w = Rd ? Rd : Rd_local;
    control<T>(xh_out, r, theta, u, Rd_w);
    if (all_finite(xh_out, {XH}) && all_finite(u, {U})) return 0;
    fill_nan(u, {U});  // diverged: no command of it is worth flying
    fill_nan(Rd_w, 9);
    return 1;
}}

template <typename T>
inline int64_t step_batch(int64_t B, const T* xh, const T* u_prev, const T* y, int64_t y_stride,
                          const T* gains_prev, int64_t gains_prev_stride, const T* r, int64_t r_stride,
                          const T* gains, int64_t gains_stride, int flags, T* xh_out, T* u, T* Rd,
                          T* y_out, uint8_t* diverged) {{
    int64_t n = 0;
    for (int64_t b = 0; b < B; ++b) {{
        const T* xb = xh + b * {XH};
        T* xo = xh_out + b * {XH};
        T* ub = (flags & {CTL}) ? u + b * {U} : nullptr;
        T* Rb = Rd ? Rd + b * 9 : nullptr;
        T* yo = y_out ? y_out + b * {Y} : nullptr;
        if (diverged && diverged[b]) {{  // sticky: not computed again
            if (xo != xb)
                for (int i = 0; i < {XH}; ++i) xo[i] = xb[i];
            if (ub) fill_nan(ub, {U});
            if (Rb) fill_nan(Rb, 9);
            if (yo) fill_nan(yo, {Y});
            ++n;
            continue;
        }}
        const int s = step<T>(xb, u_prev ? u_prev + b * {U} : nullptr, y ? y + b * y_stride : nullptr,
                              gains_prev ? gains_prev + b * gains_prev_stride + {P0} : nullptr,
                              r ? r + b * r_stride : nullptr, gains ? gains + b * gains_stride + {T0} : nullptr,
                              flags, xo, ub, Rb, yo);
        if (s) {{
            if (diverged) diverged[b] = 1;
            ++n;
        }}
    }}
    return n;
}}

}}  // namespace

extern "C" {{
{defs}
}}
"""

_DEFS = """
void mt_initial_{S}(const {E}* y, const {E}* r, {E}* xh) {{ initial<{E}>(y, r, xh); }}
void mt_predict_{S}(const {E}* xh, {E}* y) {{ predict<{E}>(xh, y); }}
void mt_observe_{S}(const {E}* xh, const {E}* u, const {E}* y, const {E}* psi, {E}* xh_out) {{
    observe<{E}>(xh, u, y, psi, xh_out);
}}
void mt_control_{S}(const {E}* xh, const {E}* r, const {E}* theta, {E}* u, {E}* Rd) {{
    {E} Rd_local[9];
    control<{E}>(xh, r, theta, u, Rd ? Rd : Rd_local);
}}
int mt_step_{S}(const {E}* xh, const {E}* u_prev, const {E}* y, const {E}* psi, const {E}* r,
        const {E}* theta, int flags, {E}* xh_out, {E}* u, {E}* Rd, {E}* y_out) {{
    return step<{E}>(xh, u_prev, y, psi, r, theta, flags, xh_out, u, Rd, y_out);
}}
int64_t mt_step_batch_{S}(int64_t B, const {E}* xh, const {E}* u_prev, const {E}* y, int64_t y_stride,
        const {E}* gains_prev, int64_t gains_prev_stride, const {E}* r, int64_t r_stride,
        const {E}* gains, int64_t gains_stride, int flags, {E}* xh_out, {E}* u, {E}* Rd, {E}* y_out,
        uint8_t* diverged) {{
    return step_batch<{E}>(B, xh, u_prev, y, y_stride, gains_prev, gains_prev_stride, r, r_stride, gains,
                          gains_stride, flags, xh_out, u, Rd, y_out, diverged);
}}
"""


def _dims():
    return dict(XH=L.XH_DIM, U=L.U_DIM, Y=L.Y_DIM, R=L.REF_DIM, G=L.GAIN_DIM, T0=L.G_THETA.start,
                P0=L.G_PSI.start, OBS=OBSERVE, CTL=CONTROL)


def step_sources(observer, controller, dtypes=(torch.float64, torch.float32)) -> tuple:
    """``(header, source)``: the C++ text of the flown step of these modules (module docstring),
    with the C entry points of each of ``dtypes`` (float64 -> ``*_f64``, float32 -> ``*_f32``).
    Raises :class:`StepCodegenError` for a graph the scalar form cannot express."""
    dtypes = (dtypes,) if isinstance(dtypes, torch.dtype) else tuple(dtypes)
    if not dtypes or any(d not in _CTYPES for d in dtypes):
        raise ValueError(f"dtypes must be float64 and/or float32, got {dtypes}")
    graphs = lane_graphs(observer, controller)
    d = _dims()
    decls = "\n".join(_DECLS.format(E=_CTYPES[t][0], S=_CTYPES[t][1]) for t in dtypes)
    header = _HEADER.format(header=HEADER_NAME, describe=_describe(observer, controller), decls=decls, **d)
    funcs = "\n".join(_function(name, *graphs[name]) for name in ("initial", "predict", "observe", "control"))
    defs = "\n".join(_DEFS.format(E=_CTYPES[t][0], S=_CTYPES[t][1]) for t in dtypes)
    source = _PRELUDE.format(source=SOURCE_NAME, header=HEADER_NAME) + funcs + _COMPOSE.format(defs=defs, **d)
    return header, source


def write_step_sources(folder, observer, controller, dtype=None) -> tuple:
    """Write ``metatune_step.h`` / ``metatune_step.cpp`` (:func:`step_sources`) into ``folder``
    (created if missing), e.g. for a PX4 module; ``dtype`` None: both precisions' entry points,
    else only that one's (a flight controller without an FPU for doubles wants float32).
    Returns the two paths."""
    header, source = step_sources(observer, controller, (torch.float64, torch.float32) if dtype is None else dtype)
    os.makedirs(folder, exist_ok=True)
    paths = os.path.join(folder, HEADER_NAME), os.path.join(folder, SOURCE_NAME)
    for path, text in zip(paths, (header, source)):
        with open(path, "w") as f:
            f.write(text)
    return paths


# ---- built, cached, called through ctypes ----------------------------------------------------

def compiler_available() -> bool:
    return shutil.which(compiler()) is not None


_P, _I = ctypes.c_void_p, ctypes.c_int64
_BUILT = {}   # this process's built steps, by the modules' configuration (generating one takes seconds)


def _plain(v):
    """``repr`` of a value made only of numbers, strings, tuples and dataclasses of those;
    TypeError for anything else (an object whose identity, not value, would be its key)."""
    if v is None or isinstance(v, (bool, int, float, str)):
        return repr(v)
    if isinstance(v, (tuple, list)):
        return "(" + ", ".join(_plain(e) for e in v) + ")"
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return type(v).__qualname__ + _plain(tuple(getattr(v, f.name) for f in dataclasses.fields(v)))
    raise TypeError(type(v).__name__)


@functools.lru_cache(maxsize=1)
def _package_digest() -> str:
    """SHA-256 of this package's own modules (the code a generated source comes from)."""
    h = hashlib.sha256()
    here = os.path.dirname(os.path.abspath(__file__))
    for name in sorted(os.listdir(here)):
        if name.endswith(".py"):
            with open(os.path.join(here, name), "rb") as f:
                h.update(name.encode() + b"\0" + f.read())
    return h.hexdigest()


def builtin(observer, controller) -> bool:
    """Whether these are the package's own observer and controller types (not subclasses):
    the modules whose configuration alone keys their step (:func:`_config_key`) and that
    ``OnlineController(engine="auto")`` generates C++ for."""
    from .controller import GeometricController
    from .observer import ExtendedStateObserver

    return type(observer) is ExtendedStateObserver and type(controller) is GeometricController


def _config_key(observer, controller):
    """What the generated source of the package's own modules depends on, known without
    generating it (their public attributes, this package's code, torch), or None (other
    module types, or attributes that are not plain values): then the source itself is the key."""
    if not builtin(observer, controller):
        return None
    try:
        cfg = [_plain(sorted((k, v) for k, v in vars(m).items() if not k.startswith("_")))
               for m in (observer, controller)]
    except TypeError:
        return None
    return "\n".join((*cfg, torch.__version__, sys.version, _package_digest()))


def _build(observer, controller):
    """``(header, source, ctypes library)`` of these modules' step, both precisions in one
    library, built with g++ or loaded from the kernel cache. For the package's own modules the
    cache key is their configuration (:func:`_config_key`), so a cached library loads without
    tracing (header and source then None: generated when asked for); else the source's hash."""
    cxx = compiler()
    if shutil.which(cxx) is None:
        raise RuntimeError(f"the generated C++ step needs a C++ compiler ({cxx!r} not found on PATH; "
                           "set CXX to choose one)")
    # no -march=native: the key needs only the machine type (a cache dir shared across architectures)
    build = (cxx, *CXXFLAGS, platform.machine())
    config = _config_key(observer, controller)
    folder = cache_dir()
    if config is not None:
        key = "step_" + hashlib.sha256("\n".join((config, *build)).encode()).hexdigest()[:32]
        if verified(folder, key):
            return None, None, ctypes.CDLL(os.path.join(folder, f"{key}.so"))
    t0 = time.perf_counter()
    header, source = step_sources(observer, controller)
    log.debug("flown step of %s + %s generated in %.1f s (%d lines)", type(observer).__name__,
              type(controller).__name__, time.perf_counter() - t0, source.count("\n"))
    if config is None:
        key = "step_" + hashlib.sha256("\n".join((header, source, *build)).encode()).hexdigest()[:32]
    lib = load_library(key, source, cxx, CXXFLAGS, folder=folder, headers={HEADER_NAME: header})
    return header, source, lib


class FlownStep:
    """The generated step of ``observer`` + ``controller``, built and loaded (module docstring);
    :meth:`batch` calls ``mt_step_batch`` of ``dtype`` on tensors. :meth:`of` reuses what
    this process built for the same configuration."""

    def __init__(self, observer, controller, dtype=torch.float64, built=None):
        if dtype not in _CTYPES:
            raise ValueError(f"dtype must be float64 or float32, got {dtype}")
        self.observer, self.controller = observer, controller
        built = built or _build(observer, controller)
        self._sources, self.lib = built[:2], built[2]
        self.dtype = dtype
        self._batch = getattr(self.lib, f"mt_step_batch_{_CTYPES[dtype][1]}")
        self._batch.argtypes = [_I, _P, _P, _P, _I, _P, _I, _P, _I, _P, _I, ctypes.c_int, _P, _P, _P, _P, _P]
        self._batch.restype = _I

    @property
    def header(self) -> str:
        """The generated header this library was built from (generated again if it was loaded
        from the cache by configuration)."""
        return self._generated()[0]

    @property
    def source(self) -> str:
        """The generated C++ source this library was built from (see :attr:`header`)."""
        return self._generated()[1]

    def _generated(self):
        if self._sources[0] is None:
            self._sources = step_sources(self.observer, self.controller)
        return self._sources

    @classmethod
    def of(cls, observer, controller, dtype=torch.float64):
        """The :class:`FlownStep` of these modules, generated and built once per process and
        configuration (the modules' public attributes, ``compiled._fingerprint``)."""
        from .compiled import _fingerprint

        key = (_fingerprint((observer, controller)), type(observer), type(controller))
        built = _BUILT.get(key)
        if built is None:
            built = _BUILT[key] = _build(observer, controller)
        return cls(observer, controller, dtype, built)

    def rows(self, t, n, B, contiguous=False):
        """``(t, data pointer, row stride)`` of the (B, ≥n) rows ``t`` as the C step reads them
        (``t`` converted to this dtype on the CPU, with unit inner stride, where it was not;
        one row serves all B with stride 0; ``contiguous``: rows exactly ``n`` apart);
        ``(None, None, 0)`` for None. Wrong shapes raise: the C reads as many numbers as the
        layouts say. Cheap where nothing needs converting (it runs several times a tick)."""
        if t is None:
            return None, None, 0
        shape = t.shape
        if len(shape) != 2 or shape[1] < n or shape[0] != B and (contiguous or shape[0] != 1):
            raise ValueError(f"expected ({B}, {n}) rows, got {tuple(shape)}")
        if t.dtype is not self.dtype or not t.is_cpu or t.stride(1) != 1 or \
                (contiguous and B > 1 and t.stride(0) != n):
            t = t.to(dtype=self.dtype, device="cpu").contiguous()
            if contiguous and B > 1 and t.stride(0) != n:
                raise ValueError(f"expected ({B}, {n}) contiguous rows, got {tuple(shape)}")
        return t, t.data_ptr(), (0 if shape[0] == 1 else t.stride(0))

    def call(self, *args):
        """``mt_step_batch`` on raw pointers and strides (its C signature): no checks at all."""
        return self._batch(*args)

    def batch(self, B, xh, u_prev, y, gains_prev, r, gains, flags, xh_out, u, Rd=None, y_out=None, diverged=None):
        """``mt_step_batch`` on tensors (or numpy arrays) of this step's dtype on the CPU: ``xh``,
        ``u_prev``, ``xh_out``, ``u``, ``Rd`` (B,9), ``y_out`` contiguous rows; ``y``, ``r`` and the
        gains any (B, n) rows (:meth:`rows`); None where unused. ``diverged``: a (B,) bool tensor
        updated in place. Returns the number diverged."""
        for t, n in ((xh_out, L.XH_DIM), (u, L.U_DIM), (Rd, 9), (y_out, L.Y_DIM)):
            # written in place: must be the caller's own contiguous buffers
            if t is not None and (tuple(t.shape) != (B, n) or not _contiguous(t) or _dtype(t) != self.dtype):
                raise ValueError(f"an output must be a contiguous ({B}, {n}) {self.dtype} buffer, got {t.shape}")
        if diverged is not None and (diverged.dtype != torch.bool or tuple(diverged.shape) != (B,)
                                     or not diverged.is_contiguous()):
            raise ValueError(f"diverged must be a contiguous ({B},) bool tensor")
        keep = []  # converted inputs, alive until the call returns
        ins = []
        for t, n, contiguous in ((xh, L.XH_DIM, True), (u_prev, L.U_DIM, True), (y, L.Y_DIM, False),
                                 (gains_prev, L.GAIN_DIM, False), (r, L.REF_DIM, False), (gains, L.GAIN_DIM, False)):
            t = torch.from_numpy(t) if isinstance(t, np.ndarray) else t
            t, p, stride = self.rows(t, n, B, contiguous)
            keep.append(t)
            ins.append((p, stride))
        (p_xh, _), (p_up, _), (p_y, s_y), (p_gp, s_gp), (p_r, s_r), (p_g, s_g) = ins
        if flags & OBSERVE and (p_up is None or p_gp is None):
            raise ValueError("an observer update needs u_prev and gains_prev")
        if flags & CONTROL and (p_r is None or p_g is None or u is None):
            raise ValueError("the controller needs r, gains and u")
        return self._batch(B, p_xh, p_up, p_y, s_y, p_gp, s_gp, p_r, s_r, p_g, s_g, flags, _addr(xh_out),
                           _addr(u), _addr(Rd), _addr(y_out), None if diverged is None else diverged.data_ptr())


def _addr(t):
    if t is None:
        return None
    return t.ctypes.data if isinstance(t, np.ndarray) else t.data_ptr()


def _contiguous(t):
    return t.flags.c_contiguous if isinstance(t, np.ndarray) else t.is_contiguous() and t.device.type == "cpu"


def _dtype(t):
    if isinstance(t, np.ndarray):
        return {np.dtype(np.float64): torch.float64, np.dtype(np.float32): torch.float32}.get(t.dtype)
    return t.dtype


def _maps_on(step, B, xh, u_prev=None, y=None, gains_prev=None, r=None, gains=None, flags=0):
    """One :meth:`FlownStep.batch` call into fresh outputs: ``(xh_out, u, Rd (B,3,3), y_out)``."""
    z = lambda n: torch.empty(B, n, dtype=step.dtype)  # noqa: E731
    xh_out, u, Rd, y_out = z(L.XH_DIM), z(L.U_DIM), z(9), z(L.Y_DIM)
    step.batch(B, xh, u_prev, y, gains_prev, r, gains, flags, xh_out, u if flags & CONTROL else None, Rd, y_out)
    return xh_out, u, Rd.view(B, 3, 3), y_out


def _gain_rows(like, where):
    """(B, 18) gain rows holding ``like`` at ``where`` (the rest 0)."""
    g = torch.zeros(like.shape[0], L.GAIN_DIM, dtype=like.dtype)
    g[:, where] = like
    return g


def predict(step, xh):
    """``mt_predict`` on (B,28) rows -> (B,15) (``ExtendedStateObserver.predicted_measurement``)."""
    return _maps_on(step, xh.shape[0], xh)[3]


def observe(step, xh, u, y, psi):
    """``mt_observe`` on rows -> (B,28) (``ExtendedStateObserver.step``)."""
    return _maps_on(step, xh.shape[0], xh, u, y, _gain_rows(psi, L.G_PSI), flags=OBSERVE)[0]


def control(step, xh, r, theta):
    """``mt_control`` on rows -> ``(u (B,4), R_d (B,3,3))`` (``GeometricController.step`` / ``.desired``);
    a non-finite row comes back NaN, as flown."""
    _, u, Rd, _ = _maps_on(step, xh.shape[0], xh, r=r, gains=_gain_rows(theta, L.G_THETA), flags=CONTROL)
    return u, Rd
