"""Lowering: run an aten FX graph (from :func:`torch.fx.experimental.proxy_tensor.make_fx`) on
numpy object arrays whose elements are scalar-program values (:mod:`torchvm.codegen.expr`).

Every tensor of the graph becomes an object array of the same shape; views, broadcasting and
indexing are numpy's; arithmetic is elementwise on the scalar program, which folds constants. The
result is the straight-line scalar program of the traced function for one scenario.

An aten operation without a rule raises :class:`Unsupported` naming it: the fast path is then
not available for that function (and the caller falls back to the eager path).
"""

from __future__ import annotations

import operator

import numpy as np
import torch

from .expr import Node, Program, value_of

__all__ = ["Unsupported", "lower"]

aten = torch.ops.aten


class Unsupported(Exception):
    """A traced operation the scalar lowering does not support (the message names it)."""


def _arr(x) -> np.ndarray:
    return x if isinstance(x, np.ndarray) else np.array(x, dtype=object)


def _const_array(t: torch.Tensor) -> np.ndarray:
    """A real tensor captured by the trace, as an array of Python constants (ints stay ints)."""
    a = t.detach().cpu().numpy()
    if np.issubdtype(a.dtype, np.integer):
        return a
    if a.dtype == np.bool_:
        return np.array(a.tolist(), dtype=object)
    return np.array(a.astype(np.float64).tolist(), dtype=object) if a.ndim else np.array(float(a), dtype=object)


class _Rules:
    """The aten rules, bound to one :class:`Program`."""

    def __init__(self, program: Program):
        self.p = p = program
        self._add = np.frompyfunc(p.add, 2, 1)
        self._sub = np.frompyfunc(p.sub, 2, 1)
        self._mul = np.frompyfunc(p.mul, 2, 1)
        self._div = np.frompyfunc(p.div, 2, 1)
        self._neg = np.frompyfunc(p.neg, 1, 1)
        self._max = np.frompyfunc(p.maximum, 2, 1)
        self._min = np.frompyfunc(p.minimum, 2, 1)
        self._where = np.frompyfunc(p.where, 3, 1)
        self._and = np.frompyfunc(p.logical_and, 2, 1)
        self._or = np.frompyfunc(p.logical_or, 2, 1)
        self._not = np.frompyfunc(p.logical_not, 1, 1)
        self._lt = np.frompyfunc(lambda a, b: p.compare("lt", a, b), 2, 1)
        self._le = np.frompyfunc(lambda a, b: p.compare("le", a, b), 2, 1)
        self._eq = np.frompyfunc(lambda a, b: p.compare("eq", a, b), 2, 1)
        self._unary = {}
        self.table = self._table()

    def e(self, f, *xs):
        return _arr(f(*(_arr(x) for x in xs)))

    def unary(self, name):
        f = self._unary.get(name)
        if f is None:
            f = self._unary[name] = np.frompyfunc(lambda a: self.p.unary(name, a), 1, 1)
        return lambda a: self.e(f, a)

    # ------------------------------------------------------------------- reductions, products
    def sum(self, a, dim=None, keepdim=False, dtype=None):
        a = _arr(a)
        if a.ndim == 0:
            return a
        dims = range(a.ndim) if dim in (None, []) else [dim] if isinstance(dim, int) else dim
        dims = sorted({d % a.ndim for d in dims}, reverse=True)
        out = a
        for d in dims:
            if out.shape[d] == 0:
                acc = np.full(np.delete(out.shape, d), 0.0, dtype=object)
            else:
                acc = np.take(out, 0, axis=d)
                for i in range(1, out.shape[d]):
                    acc = self.e(self._add, acc, np.take(out, i, axis=d))
            out = np.expand_dims(_arr(acc), d) if keepdim else _arr(acc)
        return out

    def matmul(self, a, b):
        """``(..., n, k) @ (..., k, m)`` as explicit sums of products."""
        a, b = _arr(a), _arr(b)
        acc = None
        for i in range(a.shape[-1]):
            term = self.e(self._mul, a[..., :, i : i + 1], b[..., i : i + 1, :])
            acc = term if acc is None else self.e(self._add, acc, term)
        if acc is None:
            return np.full(np.broadcast_shapes(a.shape[:-2], b.shape[:-2]) + (a.shape[-2], b.shape[-1]), 0.0, dtype=object)
        return acc

    def cross(self, a, b, dim=-1):
        a, b = np.broadcast_arrays(np.moveaxis(_arr(a), dim, -1), np.moveaxis(_arr(b), dim, -1))
        (ax, ay, az), (bx, by, bz) = (a[..., i] for i in range(3)), (b[..., i] for i in range(3))
        m, s = self._mul, self._sub
        out = np.stack([self.e(s, self.e(m, ay, bz), self.e(m, az, by)), self.e(s, self.e(m, az, bx), self.e(m, ax, bz)),
                        self.e(s, self.e(m, ax, by), self.e(m, ay, bx))], -1)
        return np.moveaxis(out, -1, dim)

    def vector_norm(self, a, ord=2, dim=None, keepdim=False, dtype=None):
        if ord != 2:
            raise Unsupported(f"linalg_vector_norm with ord={ord}")
        sq = self.sum(self.e(self._mul, a, a), dim, keepdim)
        return self.unary("nsqrt")(sq)

    def cholesky(self, A, upper=False, check_errors=False):
        if upper:
            raise Unsupported("linalg_cholesky_ex with upper=True")
        A = _arr(A)
        n, p = A.shape[-1], self.p
        L = np.full(A.shape, 0.0, dtype=object)
        for idx in np.ndindex(*A.shape[:-2]):
            M, Lm = A[idx], L[idx]
            for j in range(n):
                s = M[j, j]
                for k in range(j):
                    s = p.sub(s, p.mul(Lm[j, k], Lm[j, k]))
                d = Lm[j, j] = p.unary("sqrt", s)
                for i in range(j + 1, n):
                    s = M[i, j]
                    for k in range(j):
                        s = p.sub(s, p.mul(Lm[i, k], Lm[j, k]))
                    Lm[i, j] = p.div(s, d)
        return L, np.array(0, dtype=object)

    def cholesky_solve(self, b, L, upper=False):
        if upper:
            raise Unsupported("cholesky_solve with upper=True")
        b, L = _arr(b), _arr(L)
        batch = np.broadcast_shapes(b.shape[:-2], L.shape[:-2])
        bb, LL = np.broadcast_to(b, batch + b.shape[-2:]), np.broadcast_to(L, batch + L.shape[-2:])
        n, m = b.shape[-2:]
        out = np.empty(batch + (n, m), dtype=object)
        p = self.p
        for idx in np.ndindex(*batch):
            Lm, bm = LL[idx], bb[idx]
            for c in range(m):
                y = [None] * n
                for i in range(n):
                    s = bm[i, c]
                    for k in range(i):
                        s = p.sub(s, p.mul(Lm[i, k], y[k]))
                    y[i] = p.div(s, Lm[i, i])
                x = [None] * n
                for i in reversed(range(n)):
                    s = y[i]
                    for k in range(i + 1, n):
                        s = p.sub(s, p.mul(Lm[k, i], x[k]))
                    x[i] = p.div(s, Lm[i, i])
                for i in range(n):
                    out[idx + (i, c)] = x[i]
        return out

    # ------------------------------------------------------------------------------ views
    @staticmethod
    def view(a, shape):
        return np.ascontiguousarray(_arr(a)).reshape(shape)

    @staticmethod
    def expand(a, shape, implicit=False):
        a = _arr(a)
        lead = len(shape) - a.ndim
        shape = [a.shape[i - lead] if s == -1 else s for i, s in enumerate(shape)]
        return np.broadcast_to(a, shape)

    @staticmethod
    def squeeze(a, dim=None):
        a = _arr(a)
        if dim is None:
            return a.squeeze()
        dims = [dim] if isinstance(dim, int) else dim
        dims = tuple(d % a.ndim for d in dims if a.ndim and a.shape[d] == 1)
        return a.squeeze(axis=dims) if dims else a

    @staticmethod
    def slice(a, dim=0, start=None, end=None, step=1):
        a = _arr(a)
        index = [slice(None)] * a.ndim
        index[dim] = slice(start, end, step)
        return a[tuple(index)]

    @staticmethod
    def index(a, indices):
        def one(i):
            if i is None:
                return slice(None)
            i = np.asarray(i.tolist() if i.dtype == object else i)
            if i.dtype == object:
                raise Unsupported("aten.index with data-dependent (traced) indices")
            return i

        return _arr(_arr(a)[tuple(one(i) for i in indices)])

    @staticmethod
    def cat(tensors, dim=0):
        arrays = [_arr(t) for t in tensors]
        arrays = [a for a in arrays if not (a.ndim == 1 and a.shape[0] == 0)] or arrays[:1]
        return np.concatenate(arrays, axis=dim)

    def full(self, shape, value):
        return np.full(tuple(shape), value_of(value), dtype=object)

    def _table(self) -> dict:
        e, un = self.e, self.unary
        add = lambda a, b, alpha=1: e(self._add, a, b if alpha == 1 else e(self._mul, b, alpha))  # noqa: E731
        sub = lambda a, b, alpha=1: e(self._sub, a, b if alpha == 1 else e(self._mul, b, alpha))  # noqa: E731
        copy = lambda a, *args, **kw: np.array(_arr(a), dtype=object, copy=True)  # noqa: E731
        same = lambda a, *args, **kw: a  # noqa: E731
        lt, le = (lambda a, b: e(self._lt, a, b)), (lambda a, b: e(self._le, a, b))
        t = {
            aten.view.default: self.view, aten._unsafe_view.default: self.view, aten.reshape.default: self.view,
            aten.unsqueeze.default: lambda a, d: np.expand_dims(_arr(a), d % (_arr(a).ndim + 1)),
            aten.squeeze.dim: self.squeeze, aten.squeeze.dims: self.squeeze, aten.squeeze.default: self.squeeze,
            aten.expand.default: self.expand, aten.select.int: lambda a, d, i: np.take(_arr(a), i, axis=d),
            aten.slice.Tensor: self.slice, aten.permute.default: lambda a, dims: np.transpose(_arr(a), dims),
            aten.transpose.int: lambda a, i, j: np.swapaxes(_arr(a), i, j), aten.t.default: lambda a: _arr(a).T,
            aten.movedim.int: lambda a, s, d: np.moveaxis(_arr(a), s, d),
            aten.detach.default: same, aten.alias.default: same, aten.lift_fresh.default: same,
            aten.contiguous.default: same, aten.clone.default: copy, aten.lift_fresh_copy.default: copy,
            aten._to_copy.default: copy, aten.to.dtype: copy, aten.to.dtype_layout: copy,
            aten.mul.Tensor: lambda a, b: e(self._mul, a, b), aten.mul.Scalar: lambda a, b: e(self._mul, a, b),
            aten.add.Tensor: add, aten.add.Scalar: add, aten.sub.Tensor: sub, aten.sub.Scalar: sub,
            aten.rsub.Scalar: lambda a, b, alpha=1: sub(b, a, alpha), aten.rsub.Tensor: lambda a, b, alpha=1: sub(b, a, alpha),
            aten.div.Tensor: lambda a, b: e(self._div, a, b), aten.div.Scalar: lambda a, b: e(self._div, a, b),
            aten.neg.default: lambda a: e(self._neg, a),
            aten.reciprocal.default: lambda a: e(self._div, 1.0, a),
            aten.square.default: lambda a: e(self._mul, a, a),
            aten.addcmul.default: lambda a, b, c, value=1: add(a, e(self._mul, e(self._mul, b, c), value)),
            aten.addcdiv.default: lambda a, b, c, value=1: add(a, e(self._mul, e(self._div, b, c), value)),
            aten.pow.Tensor_Scalar: lambda a, x: e(np.frompyfunc(lambda v: self.p.pow(v, x), 1, 1), a),
            aten.maximum.default: lambda a, b: e(self._max, a, b), aten.minimum.default: lambda a, b: e(self._min, a, b),
            aten.clamp_min.default: lambda a, m: e(self._max, a, m), aten.clamp_max.default: lambda a, m: e(self._min, a, m),
            aten.lt.Tensor: lt, aten.lt.Scalar: lt, aten.le.Tensor: le, aten.le.Scalar: le,
            aten.gt.Tensor: lambda a, b: lt(b, a), aten.gt.Scalar: lambda a, b: lt(b, a),
            aten.ge.Tensor: lambda a, b: le(b, a), aten.ge.Scalar: lambda a, b: le(b, a),
            aten.eq.Tensor: lambda a, b: e(self._eq, a, b), aten.eq.Scalar: lambda a, b: e(self._eq, a, b),
            aten.ne.Tensor: lambda a, b: e(self._not, e(self._eq, a, b)),
            aten.ne.Scalar: lambda a, b: e(self._not, e(self._eq, a, b)),
            aten.where.self: lambda c, a, b: e(self._where, c, a, b),
            aten.logical_and.default: lambda a, b: e(self._and, a, b), aten.logical_or.default: lambda a, b: e(self._or, a, b),
            aten.logical_not.default: lambda a: e(self._not, a), aten.bitwise_and.Tensor: lambda a, b: e(self._and, a, b),
            aten.bitwise_or.Tensor: lambda a, b: e(self._or, a, b), aten.bitwise_not.default: lambda a: e(self._not, a),
            aten.isnan.default: lambda a: e(self._not, e(self._eq, a, a)),
            aten.sum.dim_IntList: self.sum, aten.sum.default: self.sum,
            aten.any.default: lambda a: self._reduce_bool(a, self._or, False),
            aten.all.default: lambda a: self._reduce_bool(a, self._and, True),
            aten.bmm.default: self.matmul, aten.mm.default: self.matmul, aten.matmul.default: self.matmul,
            aten.mv.default: lambda a, v: self.matmul(a, _arr(v)[:, None])[..., 0],
            aten.dot.default: lambda a, b: self.sum(e(self._mul, a, b)),
            aten.cat.default: self.cat, aten.stack.default: lambda ts, dim=0: np.stack([_arr(x) for x in ts], axis=dim),
            aten.unbind.int: lambda a, dim=0: [np.take(_arr(a), i, axis=dim) for i in range(_arr(a).shape[dim])],
            aten.split.Tensor: lambda a, size, dim=0: np.split(_arr(a), range(size, _arr(a).shape[dim], size), axis=dim),
            aten.linalg_cross.default: self.cross, aten.linalg_vector_norm.default: self.vector_norm,
            aten.linalg_cholesky_ex.default: self.cholesky, aten._linalg_check_errors.default: lambda *a, **k: None,
            aten.cholesky_solve.default: self.cholesky_solve,
            aten.index.Tensor: self.index, aten.index_select.default: lambda a, d, i: np.take(_arr(a), np.asarray(i), axis=d),
            aten.full.default: self.full, aten.scalar_tensor.default: lambda v, **k: np.array(value_of(v), dtype=object),
        }
        for name in ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh", "sinh", "cosh", "log1p", "expm1", "abs", "atan",
                     "asin", "acos"):
            t[getattr(aten, name).default] = un(name)
        t[aten.rsqrt.default] = lambda a: e(self._div, 1.0, un("sqrt")(a))
        t[aten.sigmoid.default] = lambda a: e(self._div, 1.0, add(1.0, un("exp")(e(self._neg, a))))
        return t

    def _reduce_bool(self, a, f, start):
        acc = start
        for v in _arr(a).ravel():
            acc = f(acc, v)
        return np.array(acc, dtype=object)


_CREATORS = {
    aten.zeros.default: 0.0, aten.zeros_like.default: 0.0, aten.new_zeros.default: 0.0,
    aten.ones.default: 1.0, aten.ones_like.default: 1.0, aten.new_ones.default: 1.0,
}
_FULL = (aten.full_like.default, aten.new_full.default)
_IGNORED_KWARGS = ("dtype", "layout", "device", "pin_memory", "memory_format", "non_blocking", "requires_grad")


def lower(gm: torch.fx.GraphModule, inputs: list, program: Program):
    """Interpret ``gm`` on ``inputs`` (one object array, or Python value, per placeholder).

    Returns the graph's output structure with object arrays in place of tensors."""
    rules = _Rules(program)
    env: dict = {}
    values = iter(inputs)
    for n in gm.graph.nodes:
        if n.op == "placeholder":
            env[n] = next(values)
        elif n.op == "get_attr":
            env[n] = _const_array(getattr(gm, n.target))
        elif n.op == "call_function":
            args = torch.fx.node.map_arg(n.args, lambda m: env[m])
            kwargs = {k: v for k, v in torch.fx.node.map_arg(n.kwargs, lambda m: env[m]).items() if k not in _IGNORED_KWARGS}
            t = n.target
            if t is operator.getitem:
                env[n] = args[0][args[1]]
            elif t in _CREATORS:
                env[n] = np.full(tuple(n.meta["val"].shape), _CREATORS[t], dtype=object)
            elif t in _FULL:
                env[n] = np.full(tuple(n.meta["val"].shape), value_of(args[1]), dtype=object)
            elif t is aten.eye.default:
                env[n] = np.array(np.eye(*args).tolist(), dtype=object)
            elif t in (aten.arange.default, aten.arange.start, aten.arange.start_step):
                env[n] = np.arange(*args)
            elif t in rules.table:
                env[n] = rules.table[t](*args, **kwargs)
            else:
                raise Unsupported(f"no scalar rule for {t}")
        elif n.op == "output":
            return torch.fx.node.map_arg(n.args[0], lambda m: env[m])
        else:
            raise Unsupported(f"graph node kind {n.op!r}")
    raise Unsupported("graph has no output")
