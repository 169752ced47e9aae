"""Batch-last "lanes": a traced step graph rewritten so that every tensor is one ``(B,)`` row.

The step functions work on batch-first ``(B, n)`` tensors, slice them into ``(B, 3)``,
``(B, 3, 3)``, … pieces and glue them back with ``cat``/``stack``. Fused by inductor as they
are, that is ~90 loop nests per step over differently shaped pieces, most with the batch
as the outer loop (scalar code, or vector code whose loads are gathers).

:func:`lanes` takes the ATen graph of such a function (traced at a batch size ``B_T``
that no feature size equals) and re-expresses it on *lanes*: a batched value of logical
shape ``(B, *f)`` becomes a numpy object array of shape ``f`` whose elements are ``(B,)``
tensors (or 0-d ones, broadcast along the batch). Views, ``cat``/``stack``, slices and
reshapes then only move references around; pointwise ops apply lane by lane; the small
reductions over feature dims (``sum``, ``amax``, norms, cross products, ``mm`` with a
constant) unroll into lane arithmetic. Traced again, the result is a graph of pointwise
ops on ``(B,)`` rows only, which inductor fuses into a few loops over the batch — the
batch innermost and contiguous, so its vector code does pay. Inputs and outputs are
feature-major ``(n, B)`` tensors. (The compiled engine's first choice writes that graph as
one C++ loop over the steps of a sweep instead: :mod:`.sweep_kernel`.)

Anything the rewrite does not know (an op along the batch dimension, a reshape that merges
the batch with a feature dim, an unknown op) raises :class:`NotLanes`; the caller falls
back to compiling the graph as it is.
"""
from __future__ import annotations

import functools
import operator

import numpy as np
import torch

aten = torch.ops.aten


class NotLanes(Exception):
    """The graph holds something the lane rewrite does not handle."""


class Lanes:
    """A batched value: ``arr`` (numpy object array, the feature shape) of lane tensors."""

    __slots__ = ("arr",)

    def __init__(self, arr):
        if not isinstance(arr, np.ndarray):  # numpy indexing down to one element returns it bare
            r = np.empty((), dtype=object)
            r[()] = arr
            arr = r
        self.arr = arr


def _obj(shape):
    return np.empty(shape, dtype=object)


def _apply(fn, *arrs):
    """``fn`` lane by lane over broadcast object arrays (python scalars pass through);
    always an object array, 0-d included."""
    res = np.frompyfunc(fn, len(arrs), 1)(*arrs)
    if not isinstance(res, np.ndarray):
        r = _obj(())
        r[()] = res
        res = r
    return res


def _take(arr, i, axis):
    """``arr``'s index ``i`` along ``axis`` as an object array (0-d included)."""
    return np.take(arr, [i], axis=axis).reshape(arr.shape[:axis] + arr.shape[axis + 1:])


_VIEW_NAMES = {  # functionalised views come back as *_copy ops; both spell the same rewrite
    "slice": "slice", "slice_copy": "slice", "select": "select", "select_copy": "select",
    "unsqueeze": "unsqueeze", "unsqueeze_copy": "unsqueeze", "squeeze": "squeeze", "squeeze_copy": "squeeze",
    "view": "view", "view_copy": "view", "_unsafe_view": "view", "reshape": "view",
    "transpose": "transpose", "transpose_copy": "transpose", "t": "t", "t_copy": "t",
    "permute": "permute", "permute_copy": "permute",
    "expand": "expand", "expand_copy": "expand", "alias": "alias", "alias_copy": "alias",
    "clone": "alias", "lift_fresh_copy": "alias", "contiguous": "alias", "detach": "alias",
    "unbind": "unbind", "unbind_copy": "unbind",
}


class _Const:
    """An unbatched value, computed once before tracing: the tensor and its entries as
    python numbers (so that the traced lane graph holds them as literals, not buffers)."""

    __slots__ = ("t", "scalars")

    def __init__(self, t):
        self.t = t
        self.scalars = np.array(t.tolist(), dtype=object) if t.dim() else _scalar_arr(t.item())


class _Rewriter:
    def __init__(self, gm: torch.fx.GraphModule, B_T: int):
        self.gm, self.B = gm, B_T
        self.consts = self.precompute()

    def precompute(self):
        """Every node that depends on no input, evaluated on real tensors, outside any trace."""
        consts, env = {}, {}
        for node in self.gm.graph.nodes:
            if node.op == "get_attr":
                env[node] = functools.reduce(getattr, node.target.split("."), self.gm)
            elif node.op == "call_function" and all(a in env for a in node.all_input_nodes):
                if self.batched_node(node):
                    continue  # a constant broadcast along the batch: the rewrite handles it
                args = torch.fx.node.map_arg(node.args, lambda n: env[n])
                kwargs = torch.fx.node.map_arg(node.kwargs, lambda n: env[n])
                with torch.no_grad():
                    env[node] = node.target(*args, **kwargs)
            else:
                continue
            v = env[node]
            consts[node] = _Const(v) if isinstance(v, torch.Tensor) else v
        return consts

    # ---- helpers -----------------------------------------------------------------------
    def fshape(self, node):
        """Feature shape of a batched node (its meta value's shape minus the batch dim)."""
        v = node.meta["val"]
        if v.dim() == 0 or v.shape[0] != self.B or any(s % self.B == 0 for s in v.shape[1:]):
            raise NotLanes(f"{node.format_node()}: not batch-first")
        return tuple(v.shape[1:])

    def batched_node(self, node):
        v = node.meta.get("val")
        return isinstance(v, torch.Tensor) and v.dim() > 0 and v.shape[0] == self.B

    def fdim(self, d, rank):
        """Logical dim ``d`` of a batched tensor of logical rank ``rank`` -> feature axis."""
        d = d + rank if d < 0 else d
        if d == 0:
            raise NotLanes("an op along the batch dimension")
        return d - 1

    def as_arr(self, val, fshape):
        """Any operand of a pointwise op, as an object array broadcastable to ``fshape``."""
        if isinstance(val, Lanes):
            return val.arr
        if isinstance(val, _Const):
            arr = val.scalars
            if arr.ndim == len(fshape) + 1:  # aligned with the batch dim too: must be 1 there
                if arr.shape[0] != 1:
                    raise NotLanes("an unbatched operand spans the batch")
                arr = arr[0]
            return arr
        if isinstance(val, torch.Tensor):
            raise NotLanes("a tensor operand that is neither a lane nor a constant")
        return val  # python scalar

    # ---- the walk ----------------------------------------------------------------------
    def run(self, inputs):
        env = {}
        it = iter(inputs)
        out = None
        for node in self.gm.graph.nodes:
            if node.op == "placeholder":
                env[node] = next(it)
            elif node in self.consts:
                env[node] = self.consts[node]
            elif node.op == "call_function":
                args = torch.fx.node.map_arg(node.args, lambda n: env[n])
                kwargs = torch.fx.node.map_arg(node.kwargs, lambda n: env[n])
                env[node] = self.call(node, args, kwargs)
            elif node.op == "output":
                out = torch.fx.node.map_arg(node.args[0], lambda n: env[n])
            else:
                raise NotLanes(f"node kind {node.op}")
        return out

    def call(self, node, args, kwargs):
        target = node.target
        if target is operator.getitem:
            return args[0][args[1]]
        if not isinstance(target, torch._ops.OpOverload):
            raise NotLanes(f"call to {target}")
        flat = [a for a in args if isinstance(a, Lanes)] + [a for a in args if isinstance(a, (list, tuple))
                                                           for a in a if isinstance(a, Lanes)]
        flat += [v for v in kwargs.values() if isinstance(v, Lanes)]
        if not flat:  # no batched operand
            if self.batched_node(node) and _VIEW_NAMES.get(target._opname) == "expand" and \
                    isinstance(args[0], _Const):
                x = args[0].scalars  # a constant broadcast along the batch
                x = x[0] if x.ndim == len(args[1]) else x
                dt = args[0].t.dtype
                return Lanes(_apply(lambda e: torch.scalar_tensor(e, dtype=dt), np.broadcast_to(x, self.fshape(node))))
            raise NotLanes(f"{node.format_node()}: an unbatched op inside the lane graph")
        name = target._opname
        if torch.Tag.pointwise in target.tags:
            return self.pointwise(node, target, args, kwargs)
        view = _VIEW_NAMES.get(name)
        if view is not None:
            return getattr(self, "v_" + view)(node, *args, **kwargs)
        handler = getattr(self, "op_" + name, None)
        if handler is None:
            raise NotLanes(f"op {target}")
        return handler(node, *args, **kwargs)

    def pointwise(self, node, target, args, kwargs):
        fs = self.fshape(node)
        dtype = node.meta["val"].dtype
        # every floating operand in the op's dtype, as eager promotion would compute it
        for a in list(args) + list(kwargs.values()):
            t = a.t if isinstance(a, _Const) else None
            if t is not None and t.is_floating_point() and t.dtype != dtype and dtype.is_floating_point:
                raise NotLanes(f"{node.format_node()}: mixed floating dtypes")
        pos = [i for i, a in enumerate(args) if isinstance(a, (Lanes, _Const))]
        keys = [k for k, v in kwargs.items() if isinstance(v, (Lanes, _Const))]
        arrs = [self.as_arr(args[i], fs) for i in pos] + [self.as_arr(kwargs[k], fs) for k in keys]
        cdt = {i: args[i].t.dtype for i in pos if isinstance(args[i], _Const)}
        cdt.update({k: kwargs[k].t.dtype for k in keys if isinstance(kwargs[k], _Const)})

        def lit(where, e):  # a constant entry in a tensor slot: a literal 0-d tensor
            return torch.scalar_tensor(e, dtype=cdt[where]) if not isinstance(e, torch.Tensor) else e

        def elem(*es):
            a, kw = list(args), dict(kwargs)
            for i, e in zip(pos, es):
                a[i] = lit(i, e) if i in cdt else e
            for k, e in zip(keys, es[len(pos):]):
                kw[k] = lit(k, e) if k in cdt else e
            return target(*a, **kw)

        res = _apply(elem, *arrs)
        if res.shape != fs:
            if len(res.shape) > len(fs):
                raise NotLanes(f"{node.format_node()}: operands {[getattr(a, 'shape', a) for a in arrs]} -> {fs}")
            res = np.broadcast_to(res, fs)
        return Lanes(res)

    # ---- views and glue ----------------------------------------------------------------
    def v_alias(self, node, x, *rest, **kw):
        return Lanes(x.arr.copy())

    def v_slice(self, node, x, dim=0, start=None, end=None, step=1):
        rank = x.arr.ndim + 1
        d = dim + rank if dim < 0 else dim
        if d == 0:
            if (start in (None, 0)) and (end is None or end >= self.B) and step == 1:
                return x
            raise NotLanes("a slice of the batch")
        idx = [slice(None)] * x.arr.ndim
        idx[d - 1] = slice(start, end, step)
        return Lanes(x.arr[tuple(idx)])

    def v_select(self, node, x, dim, index):
        d = self.fdim(dim, x.arr.ndim + 1)
        idx = [slice(None)] * x.arr.ndim
        idx[d] = index
        return Lanes(x.arr[tuple(idx)])

    def v_unsqueeze(self, node, x, dim):
        d = self.fdim(dim, x.arr.ndim + 2)
        return Lanes(np.expand_dims(x.arr, d))

    def v_squeeze(self, node, x, dim=None):
        return Lanes(x.arr.reshape(self.fshape(node)))

    def v_view(self, node, x, shape, *rest):
        return Lanes(x.arr.reshape(self.fshape(node)))

    def v_transpose(self, node, x, d0, d1):
        rank = x.arr.ndim + 1
        return Lanes(np.swapaxes(x.arr, self.fdim(d0, rank), self.fdim(d1, rank)))

    def v_t(self, node, x):
        raise NotLanes("t() of a batched matrix")

    def v_permute(self, node, x, dims):
        rank = x.arr.ndim + 1
        dims = [d + rank if d < 0 else d for d in dims]
        if dims[0] != 0:
            raise NotLanes("a permute that moves the batch")
        return Lanes(x.arr.transpose([d - 1 for d in dims[1:]]))

    def v_expand(self, node, x, sizes, implicit=False):
        if len(sizes) != x.arr.ndim + 1:
            raise NotLanes("an expand that adds dims before the batch")
        return Lanes(np.broadcast_to(x.arr, self.fshape(node)))

    def v_unbind(self, node, x, dim=0):
        d = self.fdim(dim, x.arr.ndim + 1)
        return [Lanes(_take(x.arr, i, d)) for i in range(x.arr.shape[d])]

    def _cat_arrs(self, node, tensors, fs_of):
        arrs = []
        for t, n in zip(tensors, node.args[0]):
            if isinstance(t, Lanes):
                arrs.append(t.arr)
            elif isinstance(t, _Const) and t.t.numel() == 0:
                continue  # an empty operand adds nothing
            else:
                raise NotLanes("cat of an unbatched operand")
        return arrs

    def op_cat(self, node, tensors, dim=0):
        arrs = self._cat_arrs(node, tensors, None)
        d = self.fdim(dim, arrs[0].ndim + 1)
        return Lanes(np.concatenate(arrs, axis=d))

    def op_stack(self, node, tensors, dim=0):
        arrs = self._cat_arrs(node, tensors, None)
        d = self.fdim(dim, arrs[0].ndim + 2)
        return Lanes(np.stack(arrs, axis=d))

    def op_repeat(self, node, x, repeats):
        if len(repeats) != x.arr.ndim + 1 or repeats[0] != 1:
            raise NotLanes("a repeat along the batch")
        return Lanes(np.tile(x.arr, tuple(repeats[1:])))

    def op_repeat_interleave(self, node, *a, **k):
        raise NotLanes("repeat_interleave")

    def op_slice_scatter(self, node, base, src, dim=0, start=None, end=None, step=1):
        out = base.arr.copy()
        d = self.fdim(dim, out.ndim + 1)
        idx = [slice(None)] * out.ndim
        idx[d] = slice(start, end, step)
        out[tuple(idx)] = self.as_arr(src, out[tuple(idx)].shape)
        return Lanes(out)

    def op_select_scatter(self, node, base, src, dim, index):
        out = base.arr.copy()
        d = self.fdim(dim, out.ndim + 1)
        idx = [slice(None)] * out.ndim
        idx[d] = index
        out[tuple(idx)] = self.as_arr(src, out[tuple(idx)].shape)
        return Lanes(out)

    def op_copy(self, node, x, src, non_blocking=False):  # functional copy: src broadcast to x
        return Lanes(np.broadcast_to(self.as_arr(src, x.arr.shape), x.arr.shape).copy())

    # ---- small reductions, unrolled ----------------------------------------------------
    def _reduce(self, node, x, dims, keepdim, fn):
        arr = x.arr
        rank = arr.ndim + 1
        dims = [dims] if isinstance(dims, int) else (list(range(1, rank)) if not dims else list(dims))
        axes = sorted(self.fdim(d, rank) for d in dims)
        for ax in reversed(axes):
            parts = [_take(arr, i, ax) for i in range(arr.shape[ax])]
            arr = functools.reduce(lambda a, b: _apply(fn, a, b), parts)
            if keepdim:
                arr = np.expand_dims(arr, ax)
        return Lanes(np.broadcast_to(arr, self.fshape(node)) if arr.shape != self.fshape(node) else arr)

    def op_sum(self, node, x, dims=None, keepdim=False, dtype=None):
        if dtype is not None:
            raise NotLanes("sum with dtype")
        return self._reduce(node, x, dims, keepdim, torch.add)

    def op_amax(self, node, x, dims=(), keepdim=False):
        return self._reduce(node, x, dims, keepdim, torch.maximum)

    def op_amin(self, node, x, dims=(), keepdim=False):
        return self._reduce(node, x, dims, keepdim, torch.minimum)

    def op_linalg_vector_norm(self, node, x, ord=2, dims=None, keepdim=False, dtype=None):
        if ord != 2 or dtype is not None:
            raise NotLanes("a norm other than the 2-norm")
        sq = Lanes(_apply(lambda e: e * e, x.arr))
        s = self._reduce(node, sq, dims, keepdim, torch.add)
        return Lanes(_apply(torch.sqrt, s.arr))

    def op_linalg_cross(self, node, a, b, dim=-1):
        fs = self.fshape(node)
        A, Bm = (np.broadcast_to(self.as_arr(v, fs), fs) for v in (a, b))
        ax = self.fdim(dim, len(fs) + 1)
        a0, a1, a2 = (_take(A, i, ax) for i in range(3))
        b0, b1, b2 = (_take(Bm, i, ax) for i in range(3))

        def mul(p, q):
            return _apply(torch.mul, p, q)

        def sub(p, q):
            return _apply(torch.sub, p, q)

        c = [sub(mul(a1, b2), mul(a2, b1)), sub(mul(a2, b0), mul(a0, b2)), sub(mul(a0, b1), mul(a1, b0))]
        return Lanes(np.stack(c, axis=ax))

    def op_mm(self, node, a, b):
        if not isinstance(a, Lanes) or not isinstance(b, _Const):
            raise NotLanes("mm with a batched right operand")
        (k,) = a.arr.shape
        M = b.scalars
        out = _obj((M.shape[1],))
        for j in range(M.shape[1]):
            acc = None
            for i in range(k):
                term = a.arr[i] * M[i, j]
                acc = term if acc is None else acc + term
            out[j] = acc
        return Lanes(out)

    def op_zeros_like(self, node, x, **kw):
        return self.pointwise(node, node.target, (x,), kw)

    op_ones_like = op_zeros_like
    op__to_copy = op_zeros_like

    def op_new_zeros(self, node, x, size, **kw):
        return self._filled(node, 0)

    def op_new_ones(self, node, x, size, **kw):
        return self._filled(node, 1)

    def _filled(self, node, value):
        v = node.meta["val"]
        arr, t = _obj(self.fshape(node)), torch.scalar_tensor(value, dtype=v.dtype)
        for idx in np.ndindex(*arr.shape):
            arr[idx] = t
        return Lanes(arr)


def _scalar_arr(v):
    r = _obj(())
    r[()] = v
    return r


def lanes(gm: torch.fx.GraphModule, B_T: int, into: bool = False):
    """The function ``f(*inputs) -> outputs`` of ``gm`` (traced at batch ``B_T``) on
    feature-major data: each input ``(B, n)`` of ``gm`` is given as ``(n, B)``, each ``(B,)``
    as is; each output likewise. With ``into``, ``f(*inputs, *outs)`` writes the outputs row
    by row into the given ``outs`` instead and returns nothing. Raises :class:`NotLanes` at
    call (trace) time if ``gm`` does not fit the rewrite."""
    placeholders = [n for n in gm.graph.nodes if n.op == "placeholder"]
    rw = _Rewriter(gm, B_T)
    out_nodes = next(n for n in gm.graph.nodes if n.op == "output").args[0]

    def fn(*inputs):
        if into:
            inputs, outs = inputs[:len(placeholders)], inputs[len(placeholders):]
        vals = []
        for node, t in zip(placeholders, inputs):
            fs = rw.fshape(node)
            if len(fs) == 0:
                vals.append(Lanes(_scalar_arr(t)))
            elif len(fs) == 1:
                arr = _obj(fs)
                for i, row in enumerate(t.unbind(0)):
                    arr[i] = row
                vals.append(Lanes(arr))
            else:
                raise NotLanes("an input with more than one feature dim")
        results = rw.run(vals)
        B = inputs[0].shape[-1]
        res = []
        for i, (node, v) in enumerate(zip(out_nodes, results)):
            if not isinstance(v, Lanes):
                raise NotLanes("an unbatched output")
            rows = [e.expand(B) if e.dim() == 0 else e for e in v.arr.reshape(-1)]
            if into:
                o = outs[i].view(-1, B) if v.arr.ndim else outs[i].view(1, B)
                for j, r in enumerate(rows):
                    o[j].copy_(r)
            else:
                res.append(rows[0] if v.arr.ndim == 0 else torch.stack(rows, 0).view(*v.arr.shape, B))
        return None if into else tuple(res)

    return fn
