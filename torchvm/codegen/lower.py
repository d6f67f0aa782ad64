"""Lowering: run an aten FX graph (from :func:`torch.fx.experimental.proxy_tensor.make_fx`) on
numpy object arrays whose elements are scalar-program values (:mod:`torchvm.codegen.expr`).

Every tensor of the graph becomes an object array of the same shape; views, broadcasting and
indexing are numpy's; elementwise operations apply an operation of the table
:data:`~torchvm.codegen.ops.OPS` to each element (an aten overload listed there maps to it one to
one; the others are adapted below). Every result is typed by the graph's own metadata: a ``bool``
tensor holds masks, a floating one values, so a comparison turned into a number, or a number into
a condition, is converted as PyTorch converts it. Large matrix products become dense ``gemm``
nodes (:meth:`~torchvm.codegen.expr.Program.matmul`).

An aten operation without a rule, or one that computes in a lower precision than float64, raises
:class:`~torchvm.codegen.expr.Unsupported` naming it: the fast path is then not available for
that function (and the caller falls back to the eager path).
"""

from __future__ import annotations

import math
import operator

import numpy as np
import torch

from .expr import Node, Program, Unsupported, value_of
from .ops import OPS

__all__ = ["Unsupported", "lower"]

aten = torch.ops.aten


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


def _is_mask(x) -> bool:
    return isinstance(x, (bool, np.bool_)) or (isinstance(x, Node) and x.kind == "m")


class _Rules:
    """The aten rules, bound to one :class:`Program`."""

    def __init__(self, program: Program):
        self.p = p = program
        self._ufuncs: dict = {}
        self.as_value = np.frompyfunc(lambda x: p.apply("to_value", x) if _is_mask(x) else value_of(x), 1, 1)
        self.as_mask = np.frompyfunc(lambda x: x if _is_mask(x) else self._nonzero(x), 1, 1)
        self.table = self._table()

    def _nonzero(self, x):
        x = value_of(x)
        return self.p.apply("not", self.p.apply("eq", x, 0.0)) if isinstance(x, Node) else bool(x != 0.0)

    def op(self, name: str, *xs, params: tuple = ()) -> np.ndarray:
        """Operation ``name`` elementwise on broadcast arrays (operands converted to its kinds)."""
        key = (name, len(xs), params)
        f = self._ufuncs.get(key)
        if f is None:
            p = self.p
            f = self._ufuncs[key] = np.frompyfunc(lambda *a: p.apply(name, *a, params=params), len(xs), 1)
        kinds = OPS[name].arg_kinds(len(xs))
        xs = [_arr(self.as_mask(_arr(x)) if k == "m" else self.as_value(_arr(x))) for x, k in zip(xs, kinds)]
        with np.errstate(all="ignore"):  # folds follow IEEE (1 / 0 = inf) without warnings
            return _arr(f(*xs))

    # -------------------------------------------------------------- arithmetic and selection
    def add(self, a, b, alpha=1):
        return self.op("add", a, b if alpha == 1 else self.op("mul", b, float(alpha)))

    def sub(self, a, b, alpha=1):
        return self.op("sub", a, b if alpha == 1 else self.op("mul", b, float(alpha)))

    def where(self, c, a, b):
        a, b = _arr(a), _arr(b)
        masks = all(_is_mask(x) for x in list(a.ravel()) + list(b.ravel()))
        return self.op("mwhere" if masks and (a.size or b.size) else "where", c, a, b)

    def clamp(self, a, lo=None, hi=None):
        lo = -math.inf if lo is None else lo
        hi = math.inf if hi is None else hi
        return self.op("clamp", a, lo, hi)

    def pow(self, a, exponent):
        if isinstance(exponent, (np.ndarray, Node)) or not isinstance(a, np.ndarray):
            raise Unsupported("pow with a tensor exponent or a scalar base")
        return self.op("pow", a, params=(float(exponent),))

    def nan_to_num(self, a, nan=0.0, posinf=None, neginf=None):
        big = float(np.finfo(np.float64).max)
        return self.op("nan_to_num", a, params=(0.0 if nan is None else float(nan), big if posinf is None else float(posinf),
                                                 -big if neginf is None else float(neginf)))

    def softplus(self, a, beta=1, threshold=20):
        return self.op("softplus", a, params=(float(beta), float(threshold)))

    def isinf(self, a):
        return self.op("eq", self.op("abs", a), math.inf)

    # ------------------------------------------------------------------- reductions, products
    @staticmethod
    def _dims(a, dim):
        return sorted({d % a.ndim for d in (range(a.ndim) if dim in (None, []) else [dim] if isinstance(dim, int) else dim)})

    def _reduce(self, a, dim, keepdim, combine):
        """``combine(list of values) -> value`` over the dims ``dim`` of ``a``."""
        a = _arr(a)
        if a.ndim == 0:
            return a
        dims = self._dims(a, dim)
        moved = np.moveaxis(a, dims, list(range(a.ndim - len(dims), a.ndim)))
        lead = moved.shape[: a.ndim - len(dims)]
        flat = moved.reshape(lead + (math.prod(moved.shape[len(lead) :]),))  # explicit: lead may hold a 0
        out = np.empty(lead, dtype=object)
        for idx in np.ndindex(*lead):
            out[idx] = combine(list(flat[idx]))
        out = _arr(out)
        if keepdim:
            for d in dims:
                out = np.expand_dims(out, d)
        return out

    def _sum_list(self, xs):
        xs = [value_of(x) for x in self.as_value(_arr(xs)).ravel()] if xs else []
        if not xs:
            return 0.0
        acc = xs[0]
        for x in xs[1:]:
            acc = self.p.apply("add", acc, x)
        return acc

    def sum(self, a, dim=None, keepdim=False, dtype=None):
        return self._reduce(a, dim, keepdim, self._sum_list)

    def mean(self, a, dim=None, keepdim=False, dtype=None):
        a = _arr(a)
        n = math.prod(a.shape[d] for d in self._dims(a, dim)) if a.ndim else 1
        return self.op("div", self.sum(a, dim, keepdim), float(n))

    def extreme(self, name):
        def rule(a, dim=None, keepdim=False):
            def combine(xs):
                if not xs:
                    raise Unsupported(f"{name} of an empty tensor")
                return xs[0] if len(xs) == 1 else self.p.apply(name, *xs)

            return self._reduce(a, dim, keepdim, combine)

        return rule

    def matmul(self, a, b):
        """``(..., n, k) @ (..., k, m)`` (a 1-d operand as in ``torch.matmul``)."""
        a, b = _arr(a), _arr(b)
        squeeze = []
        if a.ndim == 1:
            a, squeeze = a[None, :], squeeze + [-2]
        if b.ndim == 1:
            b, squeeze = b[:, None], squeeze + [-1]
        batch = np.broadcast_shapes(a.shape[:-2], b.shape[:-2])
        (n, k), m = a.shape[-2:], b.shape[-1]
        aa, bb = np.broadcast_to(a, batch + a.shape[-2:]), np.broadcast_to(b, batch + b.shape[-2:])
        out = np.empty(batch + (n, m), dtype=object)
        for idx in np.ndindex(*batch):
            flat = self.p.matmul(list(self.as_value(aa[idx]).ravel()), list(self.as_value(bb[idx]).ravel()), n, k, m)
            out[idx] = np.array(flat, dtype=object).reshape(n, m)
        for d in sorted(squeeze):
            out = np.squeeze(out, axis=d)
        return _arr(out)

    def addmm(self, bias, a, b, beta=1, alpha=1):
        prod = self.matmul(a, b)
        if alpha != 1:
            prod = self.op("mul", prod, float(alpha))
        if beta == 0:
            return prod
        return self.op("add", bias if beta == 1 else self.op("mul", bias, float(beta)), prod)

    def cross(self, a, b, dim=-1):
        a, b = np.broadcast_arrays(np.moveaxis(_arr(a), dim, -1), np.moveaxis(_arr(b), dim, -1))
        (ax, ay, az), (bx, by, bz) = (a[..., i] for i in range(3)), (b[..., i] for i in range(3))
        m, s = (lambda x, y: self.op("mul", x, y)), (lambda x, y: self.op("sub", x, y))
        out = np.stack([s(m(ay, bz), m(az, by)), s(m(az, bx), m(ax, bz)), s(m(ax, by), m(ay, bx))], -1)
        return np.moveaxis(out, -1, dim)

    def vector_norm(self, a, ord=2, dim=None, keepdim=False, dtype=None):
        if ord != 2:
            raise Unsupported(f"linalg_vector_norm with ord={ord}")
        return self._reduce(a, dim, keepdim, lambda xs: self.p.apply("norm2", *xs))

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
                    s = p.apply("sub", s, p.apply("mul", Lm[j, k], Lm[j, k]))
                d = Lm[j, j] = p.apply("sqrt", s)
                for i in range(j + 1, n):
                    s = M[i, j]
                    for k in range(j):
                        s = p.apply("sub", s, p.apply("mul", Lm[i, k], Lm[j, k]))
                    Lm[i, j] = p.apply("div", s, d)
        return L, np.array(0, dtype=object)

    def _triangular(self, L, b, lower_first: bool, transpose: bool):
        """Solve ``L y = b`` (forward) or ``Lᵀ x = y`` (backward) for one column ``b`` (list)."""
        p, n = self.p, len(b)
        x = [None] * n
        rows = range(n) if lower_first else reversed(range(n))
        for i in rows:
            s = b[i]
            others = range(i) if lower_first else range(i + 1, n)
            for k in others:
                s = p.apply("sub", s, p.apply("mul", L[k, i] if transpose else L[i, k], x[k]))
            x[i] = p.apply("div", s, L[i, i])
        return x

    def cholesky_solve(self, b, L, upper=False):
        if upper:
            raise Unsupported("cholesky_solve with upper=True")
        b, L = _arr(b), _arr(L)
        batch = np.broadcast_shapes(b.shape[:-2], L.shape[:-2])
        bb, LL = np.broadcast_to(b, batch + b.shape[-2:]), np.broadcast_to(L, batch + L.shape[-2:])
        n, m = b.shape[-2:]
        out = np.empty(batch + (n, m), dtype=object)
        for idx in np.ndindex(*batch):
            for c in range(m):
                y = self._triangular(LL[idx], list(bb[idx][:, c]), True, False)
                x = self._triangular(LL[idx], y, False, True)
                for i in range(n):
                    out[idx + (i, c)] = x[i]
        return out

    def linalg_solve(self, A, B, left=True):
        """``A X = B`` by Gaussian elimination with partial pivoting (LAPACK's choice of pivot: the
        first entry of largest magnitude), as selects so the program stays straight-line."""
        if not left:
            raise Unsupported("linalg_solve with left=False")
        A, B = _arr(self.as_value(_arr(A))), _arr(self.as_value(_arr(B)))
        vector = B.ndim == A.ndim - 1
        Bm = B[..., None] if vector else B
        n, k = Bm.shape[-2:]
        if n > 12:
            raise Unsupported(f"linalg_solve of a {n}x{n} system (the scalar rule stops at 12)")
        batch = np.broadcast_shapes(A.shape[:-2], Bm.shape[:-2])
        AA, BB = np.broadcast_to(A, batch + (n, n)), np.broadcast_to(Bm, batch + (n, k))
        out = np.empty(batch + (n, k), dtype=object)
        p = self.p
        for idx in np.ndindex(*batch):
            rows = [list(AA[idx][i]) + list(BB[idx][i]) for i in range(n)]
            for col in range(n):
                for r in range(col + 1, n):  # bring the largest |a_rc| to row col (first one on ties)
                    swap = p.apply("lt", p.apply("abs", rows[col][col]), p.apply("abs", rows[r][col]))
                    for j in range(col, n + k):
                        top, low = rows[col][j], rows[r][j]
                        rows[col][j] = p.apply("where", swap, low, top)
                        rows[r][j] = p.apply("where", swap, top, low)
                for r in range(col + 1, n):
                    f = p.apply("div", rows[r][col], rows[col][col])
                    for j in range(col + 1, n + k):
                        rows[r][j] = p.apply("sub", rows[r][j], p.apply("mul", f, rows[col][j]))
            for c in range(k):
                x = [None] * n
                for i in reversed(range(n)):
                    s = rows[i][n + c]
                    for j in range(i + 1, n):
                        s = p.apply("sub", s, p.apply("mul", rows[i][j], x[j]))
                    x[i] = p.apply("div", s, rows[i][i])
                for i in range(n):
                    out[idx + (i, c)] = x[i]
        X = out[..., 0] if vector else out
        return X, None, None, np.zeros(batch, dtype=np.int64)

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

    def _table(self) -> dict:
        op = self.op
        copy = lambda a, *args, **kw: np.array(_arr(a), dtype=object, copy=True)  # noqa: E731
        same = lambda a, *args, **kw: a  # noqa: E731
        lt, le = (lambda a, b: op("lt", a, b)), (lambda a, b: op("le", a, b))
        eq = lambda a, b: op("eq", a, b)  # noqa: E731
        ne = lambda a, b: op("not", op("eq", a, b))  # noqa: E731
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
            aten.mul.Tensor: lambda a, b: op("mul", a, b), aten.mul.Scalar: lambda a, b: op("mul", a, b),
            aten.add.Tensor: self.add, aten.add.Scalar: self.add, aten.sub.Tensor: self.sub, aten.sub.Scalar: self.sub,
            aten.rsub.Scalar: lambda a, b, alpha=1: self.sub(b, a, alpha), aten.rsub.Tensor: lambda a, b, alpha=1: self.sub(b, a, alpha),
            aten.div.Tensor: lambda a, b: op("div", a, b), aten.div.Scalar: lambda a, b: op("div", a, b),
            aten.reciprocal.default: lambda a: op("div", 1.0, a),
            aten.square.default: lambda a: op("mul", a, a),
            aten.addcmul.default: lambda a, b, c, value=1: self.add(a, op("mul", op("mul", b, c), float(value))),
            aten.addcdiv.default: lambda a, b, c, value=1: self.add(a, op("mul", op("div", b, c), float(value))),
            aten.pow.Tensor_Scalar: self.pow,
            aten.clamp.default: self.clamp, aten.clamp.Tensor: self.clamp,
            aten.clamp_min.default: lambda a, m: self.clamp(a, m, None), aten.clamp_max.default: lambda a, m: self.clamp(a, None, m),
            aten.clamp_min.Tensor: lambda a, m: self.clamp(a, m, None), aten.clamp_max.Tensor: lambda a, m: self.clamp(a, None, m),
            aten.softplus.default: self.softplus, aten.nan_to_num.default: self.nan_to_num,
            aten.lt.Tensor: lt, aten.lt.Scalar: lt, aten.le.Tensor: le, aten.le.Scalar: le,
            aten.gt.Tensor: lambda a, b: lt(b, a), aten.gt.Scalar: lambda a, b: lt(b, a),
            aten.ge.Tensor: lambda a, b: le(b, a), aten.ge.Scalar: lambda a, b: le(b, a),
            aten.eq.Tensor: eq, aten.eq.Scalar: eq, aten.ne.Tensor: ne, aten.ne.Scalar: ne,
            aten.where.self: self.where,
            aten.logical_and.default: lambda a, b: op("and", a, b), aten.logical_or.default: lambda a, b: op("or", a, b),
            aten.logical_not.default: lambda a: op("not", a), aten.bitwise_and.Tensor: lambda a, b: op("and", a, b),
            aten.bitwise_or.Tensor: lambda a, b: op("or", a, b), aten.bitwise_not.default: lambda a: op("not", a),
            aten.isnan.default: lambda a: ne(a, a), aten.isinf.default: self.isinf,
            aten.sum.dim_IntList: self.sum, aten.sum.default: self.sum, aten.mean.dim: self.mean, aten.mean.default: self.mean,
            aten.amax.default: self.extreme("amax"), aten.amin.default: self.extreme("amin"),
            aten.any.default: lambda a: self._reduce_bool(a, "or", False),
            aten.all.default: lambda a: self._reduce_bool(a, "and", True),
            aten.bmm.default: self.matmul, aten.mm.default: self.matmul, aten.matmul.default: self.matmul,
            aten.mv.default: self.matmul, aten.addmm.default: self.addmm,
            aten.dot.default: lambda a, b: self.sum(op("mul", a, b)),
            aten.cat.default: self.cat, aten.stack.default: lambda ts, dim=0: np.stack([_arr(x) for x in ts], axis=dim),
            aten.unbind.int: lambda a, dim=0: [np.take(_arr(a), i, axis=dim) for i in range(_arr(a).shape[dim])],
            aten.split.Tensor: lambda a, size, dim=0: np.split(_arr(a), range(size, _arr(a).shape[dim], size), axis=dim),
            aten.linalg_cross.default: self.cross, aten.linalg_vector_norm.default: self.vector_norm,
            aten.linalg_cholesky_ex.default: self.cholesky, aten._linalg_check_errors.default: lambda *a, **k: None,
            aten.cholesky_solve.default: self.cholesky_solve, aten._linalg_solve_ex.default: self.linalg_solve,
            aten.index.Tensor: self.index, aten.index_select.default: lambda a, d, i: np.take(_arr(a), np.asarray(i), axis=d),
            aten.full.default: lambda shape, value: np.full(tuple(shape), value_of(value), dtype=object),
            aten.scalar_tensor.default: lambda v, **k: np.array(value_of(v), dtype=object),
        }
        for entry in OPS.values():  # the one-to-one overloads of the op table
            for overload in entry.aten:
                t.setdefault(overload, lambda *a, name=entry.name: op(name, *a))
        return t

    def _reduce_bool(self, a, name, start):
        acc = start
        for v in self.as_mask(_arr(a)).ravel():
            acc = self.p.apply(name, acc, v)
        return np.array(acc, dtype=object)

    def typed(self, value, meta):
        """``value`` with the kinds of the traced result ``meta``: masks for ``bool``, values for
        floating tensors; integer tensors stay integer arrays where they are constant (indices)."""
        if isinstance(meta, torch.Tensor):
            if not isinstance(value, (np.ndarray, Node, bool, float, int, np.generic)):
                return value
            a = _arr(value)
            if meta.dtype == torch.bool:
                return _arr(self.as_mask(a))
            if not meta.is_floating_point():
                if a.dtype != object:
                    return a
                if not any(isinstance(x, Node) or _is_mask(x) for x in a.ravel()):
                    return np.array(a.tolist(), dtype=np.int64).reshape(a.shape)
            return _arr(self.as_value(a))
        if isinstance(meta, (tuple, list)) and isinstance(value, (tuple, list)) and len(meta) == len(value):
            return type(value)(self.typed(v, m) for v, m in zip(value, meta))
        return value


_CREATORS = {
    aten.zeros.default: 0.0, aten.zeros_like.default: 0.0, aten.new_zeros.default: 0.0,
    aten.ones.default: 1.0, aten.ones_like.default: 1.0, aten.new_ones.default: 1.0,
}
_FULL = (aten.full_like.default, aten.new_full.default)
_IGNORED_KWARGS = ("dtype", "layout", "device", "pin_memory", "memory_format", "non_blocking", "requires_grad")
_LOW_PRECISION = (torch.float32, torch.float16, torch.bfloat16)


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
            meta = n.meta.get("val")
            if isinstance(meta, torch.Tensor) and meta.dtype in _LOW_PRECISION:
                raise Unsupported(f"{n.target} computes in {meta.dtype} (the fast path computes in float64 only)")
            args = torch.fx.node.map_arg(n.args, lambda m: env[m])
            kwargs = {k: v for k, v in torch.fx.node.map_arg(n.kwargs, lambda m: env[m]).items() if k not in _IGNORED_KWARGS}
            t = n.target
            if t is operator.getitem:
                value = args[0][args[1]]
                if value is None and n.users:
                    raise Unsupported(f"{n.args[0].target} output {args[1]} (not lowered)")
                env[n] = value
                continue
            if t in _CREATORS:
                value = np.full(tuple(meta.shape), _CREATORS[t], dtype=object)
            elif t in _FULL:
                value = np.full(tuple(meta.shape), value_of(args[1]), dtype=object)
            elif t is aten.eye.default:
                value = np.array(np.eye(*args).tolist(), dtype=object)
            elif t in (aten.arange.default, aten.arange.start, aten.arange.start_step):
                value = np.arange(*args)
            elif t in rules.table:
                try:
                    value = rules.table[t](*args, **kwargs)
                except TypeError as exc:
                    raise Unsupported(f"{t}: {exc}") from exc
            else:
                raise Unsupported(f"no scalar rule for {t}")
            env[n] = rules.typed(value, meta)
        elif n.op == "output":
            return torch.fx.node.map_arg(n.args[0], lambda m: env[m])
        else:
            raise Unsupported(f"graph node kind {n.op!r}")
    raise Unsupported("graph has no output")
