"""The scalar operations of compiled programs: one table, one entry per operation.

Each :class:`Op` keeps together everything the fast path knows about an operation:

* ``fold``: its value on constants, with IEEE semantics (``1 / 0 = inf``, ``NaN != NaN``, NaN
  propagating through ``maximum``), as PyTorch computes it in float64;
* ``simplify``: the algebraic identities used when some operands are constants. They are exact
  for every IEEE operand (``x * 1 = x``, ``x - 0 = x``, ``where(c, a, a) = a``), up to the sign
  of a zero, with one exception: a product with a constant zero stays a node (so its sign and a
  NaN are those of IEEE where it is used), marked *zero*, and an addition absorbs it
  (``a + x·0 = a``), which needs a finite ``x``: the program records it
  (:meth:`~torchvm.codegen.expr.Program.assume_finite`) and the kernel checks it at run time;
* ``vjp`` and ``jvp``: its reverse- and forward-mode derivative, written as PyTorch's autograd
  formula for the same aten operation (``tools/autograd/derivatives.yaml``), so that the
  gradients agree with backpropagation through the eager code, non-finite values included
  (e.g. ``maximum`` hands ``grad / 2`` to each operand on a tie; ``relu`` masks with its result);
* ``c``: its C++ expression on the vector type ``V`` of :mod:`torchvm.codegen.emit` (with any
  helper it needs in ``helper``); ``propagates``: for each operand, whether a non-finite operand
  always gives a non-finite result, and ``closed``: whether finite operands always give a finite
  result, barring overflow (both used to check the absorbed zeros' assumptions cheaply);
* ``c99`` and ``helper99``: the same as plain C99 on ``double`` (masks ``int`` 0 / 1), for the
  exported controller step (:mod:`torchvm.export`), where they differ from the C++ ones;
* ``aten``: the aten overloads that lower to it one to one (others are adapted in
  :mod:`torchvm.codegen.lower`), and ``torch``: the eager operation, which the property tests draw
  random systems from.

Operand and result kinds: ``"v"`` a float64 value, ``"m"`` a mask (a condition), ``"a"`` an
array (the output of a dense ``gemm``, read through ``elem``). Constants are Python ``float``
(values) and ``bool`` (masks). ``params`` are per-node constants that are not operands (the
exponent of ``pow``, the name of an input).

**Adding an operation**: one :class:`Op` entry below (fold, derivatives after PyTorch's formula,
C++ expression, aten overloads, torch callable); a vector math function of libm also goes into
``VMATH``. Nothing else changes: lowering, differentiation and emission read this table.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import torch

from .node import affine

__all__ = ["Op", "OPS", "VMATH", "literal"]

aten = torch.ops.aten

#: libm functions with a vector version (glibc's libmvec where it has them, else per lane);
#: ``v_<name>`` in C++.
VMATH = ("sin", "cos", "tan", "exp", "log", "tanh", "sinh", "cosh", "log1p", "expm1", "atan", "asin", "acos")


@dataclass(frozen=True)
class Op:
    """One scalar operation (see the module docstring)."""

    name: str
    args: str
    result: str
    fold: Callable
    c: Callable[[list[str], tuple], str] | None = None
    vjp: Callable | None = None
    jvp: Callable | None = None
    simplify: Callable | None = None
    propagates: str = ""
    helper: str = ""
    commutative: bool = False
    aten: tuple = ()
    torch: Callable | None = None
    statement: Callable | None = None
    closed: bool = False
    c99: Callable[[list[str], tuple], str] | None = None
    helper99: str | None = None

    def arg_kinds(self, n: int) -> str:
        """The kinds of ``n`` operands (a trailing ``*`` repeats the last kind)."""
        if self.args.endswith("*"):
            return self.args[:-2] + self.args[-2] * (n - len(self.args) + 2)
        if n != len(self.args):
            raise TypeError(f"{self.name} takes {len(self.args)} operands, got {n}")
        return self.args

    def propagates_from(self, i: int) -> bool:
        flags = self.propagates
        if flags.endswith("*") and i >= len(flags) - 2:
            return flags[-2] == "1"
        return i < len(flags) and flags[i] == "1"


# --------------------------------------------------------------------------------- helpers
def _ieee(f):
    """Fold through a numpy ufunc in float64 (IEEE results, no Python exceptions)."""

    def fold(*xs):
        with np.errstate(all="ignore"):
            return float(f(*(np.float64(x) for x in xs)))

    return fold


def _binary(symbol: str):
    return lambda a, prm: f"({a[0]} {symbol} {a[1]})"


def _call(name: str):
    return lambda a, prm: f"{name}({', '.join(a)})"


def literal(c) -> str:
    """A constant as C++: ``MTRUE``/``MFALSE`` for masks, ``C(...)`` (broadcast) for values."""
    if isinstance(c, bool):
        return "MTRUE" if c else "MFALSE"
    c = float(c)
    if math.isnan(c):
        return "C(NAN)"
    if math.isinf(c):
        return "C(INFINITY)" if c > 0 else "C(-INFINITY)"
    return f"C({c!r})"


def _lit(x: float) -> str:
    return literal(x)


def _is_node(x) -> bool:
    return not isinstance(x, (float, bool))


def _max_fold(a: float, b: float) -> float:
    return a + b if a != a or b != b else (b if a < b else a)


def _min_fold(a: float, b: float) -> float:
    return a + b if a != a or b != b else (b if b < a else a)


# Each derivative rule takes the program ``p``, the node and its cotangent ``g`` (vjp: returns one
# contribution per operand, ``None`` for none) or the operands' tangents ``t`` (jvp: ``None`` for a
# zero tangent; returns the node's tangent or ``None``).
def _sum(p, terms):
    terms = [x for x in terms if x is not None]
    if not terms:
        return None
    out = terms[0]
    for x in terms[1:]:
        out = p.apply("add", out, x)
    return out


def _scaled(p, t, factor):
    return None if t is None else p.apply("mul", t, factor)


def _unary_jvp(partial):
    """jvp of a unary op from its partial derivative ``partial(p, node, x)``."""
    return lambda p, n, t: None if t[0] is None else p.apply("mul", t[0], partial(p, n, n.args[0]))


def _unary(name, fold, partial, propagates, vjp=None, c=None, torch_fn=None, aten_ops=None, helper=""):
    """A unary value op whose vjp is ``g * partial`` (PyTorch's formula unless ``vjp`` is given)."""
    vjp = vjp or (lambda p, n, g: (p.apply("mul", g, partial(p, n, n.args[0])),))
    return Op(name, "v", "v", fold, c or _call(f"v_{name}"), vjp, _unary_jvp(partial), propagates=propagates,
              aten=tuple(aten_ops if aten_ops is not None else (getattr(aten, name).default,)),
              torch=torch_fn or getattr(torch, name), helper=helper)


# ------------------------------------------------------------------------------- simplifiers
def _add_simplify(p, args, prm):
    a, b = args
    if not _is_node(b) and b == 0.0:
        return a
    if not _is_node(a) and a == 0.0:
        return b
    za, zb = p.is_zero(a), p.is_zero(b)
    if za and zb:
        return p.zero_node("add", (a, b))
    if zb and p.assume_finite(b):  # a + (a product with 0): exact where that product is finite
        return a
    if za and p.assume_finite(a):
        return b
    if _is_node(b) and b.op == "neg":
        return p.apply("sub", a, b.args[0])
    if _is_node(a) and a.op == "neg":
        return p.apply("sub", b, a.args[0])
    return None


def _sub_simplify(p, args, prm):
    a, b = args
    if not _is_node(b) and b == 0.0:
        return a
    if not _is_node(a) and a == 0.0:
        return p.apply("neg", b)
    za, zb = p.is_zero(a), p.is_zero(b)
    if za and zb:
        return p.zero_node("sub", (a, b))
    if zb and p.assume_finite(b):
        return a
    if za and p.assume_finite(a):
        return p.apply("neg", b)
    if _is_node(b) and b.op == "neg":
        return p.apply("add", a, b.args[0])
    return None


def _mul_simplify(p, args, prm):
    a, b = args
    if not _is_node(a):
        a, b = b, a
    if not _is_node(b):
        if b == 1.0:
            return a
        if b == -1.0:
            return p.apply("neg", a)
        if b == 0.0 or p.is_zero(a):  # x * 0 stays a product (its sign, its NaN), marked zero
            return p.zero_node("mul", (a, b))
        return None
    if p.is_zero(a) or p.is_zero(b):
        return p.zero_node("mul", tuple(sorted((a, b), key=lambda x: x.idx)))
    return None


def _div_simplify(p, args, prm):
    a, b = args
    if not _is_node(b) and b in (1.0, -1.0):
        return a if b == 1.0 else p.apply("neg", a)
    return None


def _neg_simplify(p, args, prm):
    if args[0].op == "neg":
        return args[0].args[0]
    return p.zero_node("neg", args) if p.is_zero(args[0]) else None


def _select_simplify(name):
    def simplify(p, args, prm):
        c, a, b = args
        if not _is_node(c):
            return a if c else b
        if p.key(a) == p.key(b):
            return a
        if c.op == "not":
            return p.apply(name, c.args[0], b, a)
        return None

    return simplify


def _lt_simplify(p, args, prm):
    return False if p.key(args[0]) == p.key(args[1]) else None


def _logic_simplify(identity: bool):
    """``and`` (identity True, absorbing False) and ``or`` (identity False, absorbing True)."""

    def simplify(p, args, prm):
        a, b = args
        if not _is_node(a):
            a, b = b, a
        if not _is_node(b):
            return a if b == identity else b
        return a if a is b else None

    return simplify


def _abs_simplify(p, args, prm):
    (x,) = args  # |−x| = |x| bit for bit (the sign bit cleared), NaN included
    return p.apply("abs", x.args[0]) if x.op == "neg" else None


def _not_simplify(p, args, prm):
    return args[0].args[0] if args[0].op == "not" else None


def _pow_simplify(p, args, prm):
    (x,), (e,) = args, prm
    # the exponents that ATen computes by other means (pow_tensor_scalar_optimized_kernel)
    if e == 1.0:
        return x
    if e == 0.0:
        return 1.0
    if e == 2.0:
        return p.apply("mul", x, x)
    if e == 3.0:
        return p.apply("mul", p.apply("mul", x, x), x)
    if e == 0.5:
        return p.apply("sqrt", x)
    if e == -0.5:
        return p.apply("rsqrt", x)
    if e == -1.0:
        return p.apply("div", 1.0, x)
    if e == -2.0:
        return p.apply("div", 1.0, p.apply("mul", x, x))
    return None


# ------------------------------------------------------------------------------ C helpers
_MAX = """static inline V v_max(V a, V b) { return ((a != a) | (b != b)) ? a + b : (a < b ? b : a); }"""
_MIN = """static inline V v_min(V a, V b) { return ((a != a) | (b != b)) ? a + b : (b < a ? b : a); }"""
_CLAMP = _MAX + "\n" + _MIN + "\nstatic inline V v_clamp(V x, V lo, V hi) { return v_min(v_max(x, lo), hi); }"
_POW = """static inline V v_pow(V a, double e) { V r; for (int i = 0; i < LANES; i++) r[i] = std::pow(a[i], e); return r; }"""
_ATAN2 = """static inline V v_atan2(V y, V x) { V r; for (int i = 0; i < LANES; i++) r[i] = std::atan2(y[i], x[i]); return r; }"""
_ABS = """static inline V v_abs(V x) { return (V)((M)x & ((M){} + 0x7fffffffffffffffLL)); }"""
_SIGN = """static inline V v_sign(V x) { return (C(0.0) < x ? C(1.0) : C(0.0)) - (x < C(0.0) ? C(1.0) : C(0.0)); }"""
_ABS99 = "static inline double v_abs(double x) { return fabs(x); }"
_POW99 = "static inline double v_pow(double a, double e) { return pow(a, e); }"
_ATAN299 = "static inline double v_atan2(double y, double x) { return atan2(y, x); }"
_NAN_TO_NUM = """static inline V v_nan_to_num(V x, V nan, V posinf, V neginf) {
  return x != x ? nan : (x == C(INFINITY) ? posinf : (x == C(-INFINITY) ? neginf : x)); }"""


def _pow_fold(x: float, e: float) -> float:
    """``x ** e`` as ATen computes it: its special exponents by other operations (see _pow_simplify)."""
    special = {0.5: np.sqrt, -0.5: lambda v: 1.0 / np.sqrt(v), -1.0: lambda v: 1.0 / v, -2.0: lambda v: 1.0 / (v * v),
               2.0: lambda v: v * v, 3.0: lambda v: v * v * v, 1.0: lambda v: v, 0.0: lambda v: np.float64(1.0)}
    with np.errstate(all="ignore"):
        f = special.get(e)
        return float(f(np.float64(x))) if f is not None else float(np.power(np.float64(x), np.float64(e)))


def _softplus_fold(x, beta, threshold):
    with np.errstate(all="ignore"):
        x, beta = np.float64(x), np.float64(beta)
        return float(x) if x * beta > threshold else float(np.log1p(np.exp(x * beta)) / beta)


def _softplus_c(a, prm):
    beta, threshold = (_lit(v) for v in prm)
    xb = f"({a[0]} * {beta})"
    return f"({xb} > {threshold} ? {a[0]} : v_log1p(v_exp({xb})) / {beta})"


def _softplus_vjp(p, n, g):
    (x,), (beta, threshold) = n.args, n.params
    xb = p.apply("mul", x, beta)
    z = p.apply("exp", xb)
    return (p.apply("where", p.apply("lt", threshold, xb), g, p.apply("div", p.apply("mul", g, z), p.apply("add", z, 1.0))),)


def _softplus_jvp(p, n, t):
    if t[0] is None:
        return None
    (x,), (beta, threshold) = n.args, n.params
    xb = p.apply("mul", x, beta)
    z = p.apply("exp", xb)
    return p.apply("where", p.apply("lt", threshold, xb), t[0], p.apply("div", p.apply("mul", t[0], z), p.apply("add", z, 1.0)))


def _maximum_vjp(p, n, g, lower):
    a, b = n.args
    half = p.apply("div", g, 2.0)
    tie = p.apply("eq", a, b)
    share = p.apply("where", tie, half, g)
    lose_a = p.apply("lt", b, a) if lower else p.apply("lt", a, b)  # maximum: a loses where a < b
    lose_b = p.apply("lt", a, b) if lower else p.apply("lt", b, a)
    return (p.apply("where", lose_a, 0.0, share), p.apply("where", lose_b, 0.0, share))


def _maximum_jvp(p, n, t, lower):
    a, b = n.args
    ta, tb = (0.0 if x is None else x for x in t)
    if t[0] is None and t[1] is None:
        return None
    tie = p.apply("eq", a, b)
    a_wins = p.apply("lt", b, a) if not lower else p.apply("lt", a, b)
    half = p.apply("div", p.apply("add", ta, tb), 2.0)
    return p.apply("where", tie, half, p.apply("where", a_wins, ta, tb))


def _extreme(name, lower):
    fold1 = _min_fold if lower else _max_fold
    return Op(name, "vv", "v", fold1, _call("v_min" if lower else "v_max"),
              lambda p, n, g: _maximum_vjp(p, n, g, lower), lambda p, n, t: _maximum_jvp(p, n, t, lower),
              propagates="00", helper=_MIN if lower else _MAX, commutative=False,
              aten=((aten.minimum.default,) if lower else (aten.maximum.default,)),
              torch=torch.minimum if lower else torch.maximum)


def _reduce_fold(fold2):
    def fold(*xs):
        out = xs[0]
        for x in xs[1:]:
            out = fold2(out, x)
        return out

    return fold


def _reduce_c(name):
    def c(a, prm):
        out = a[0]
        for x in a[1:]:
            out = f"{name}({out}, {x})"
        return out

    return c


def _amax_vjp(p, n, g):
    """``(grad / count) * mask`` with ``mask = (x == result)`` (PyTorch's amax/amin backward)."""
    masks = [p.apply("to_value", p.apply("eq", x, n)) for x in n.args]
    count = _sum(p, masks)
    share = p.apply("div", g, count)
    return tuple(p.apply("mul", share, m) for m in masks)


def _amax_jvp(p, n, t):
    if all(x is None for x in t):
        return None
    masks = [p.apply("to_value", p.apply("eq", x, n)) for x in n.args]
    total = _sum(p, [None if tx is None else p.apply("mul", tx, m) for tx, m in zip(t, masks)])
    return p.apply("div", total, _sum(p, masks))


def _norm_fold(*xs):
    with np.errstate(all="ignore"):
        return float(np.sqrt(sum(np.float64(x) * np.float64(x) for x in xs)))


def _norm_c(a, prm):
    return "v_sqrt(" + " + ".join(f"{x} * {x}" for x in a) + ")"


def _norm_vjp(p, n, g):
    """``x * (grad / norm)``, zero where the norm is zero (PyTorch's linalg_vector_norm backward)."""
    scale = p.apply("where", p.apply("eq", n, 0.0), 0.0, p.apply("div", g, n))
    return tuple(p.apply("mul", x, scale) for x in n.args)


def _norm_jvp(p, n, t):
    total = _sum(p, [None if tx is None else p.apply("mul", x, tx) for x, tx in zip(n.args, t)])
    if total is None:
        return None
    return p.apply("where", p.apply("eq", n, 0.0), 0.0, p.apply("div", total, n))


def _clamp_vjp(p, n, g):
    x, lo, hi = n.args
    inside = p.apply("and", p.apply("le", lo, x), p.apply("le", x, hi))
    return (p.apply("where", inside, g, 0.0), p.apply("where", p.apply("lt", x, lo), g, 0.0),
            p.apply("where", p.apply("lt", hi, x), g, 0.0))


def _clamp_jvp(p, n, t):
    if all(v is None for v in t):
        return None
    x, lo, hi = n.args
    tx, tlo, thi = (0.0 if v is None else v for v in t)
    return p.apply("where", p.apply("lt", x, lo), tlo, p.apply("where", p.apply("lt", hi, x), thi, tx))


def _where_jvp(p, n, t):
    if t[1] is None and t[2] is None:
        return None
    return p.apply("where", n.args[0], 0.0 if t[1] is None else t[1], 0.0 if t[2] is None else t[2])


def _gemm_statement(emitter, node):
    return emitter.gemm(node)


def _gemm_vjp(p, n, g):
    """``Ā = Ḡ Bᵀ``, ``B̄ = Aᵀ Ḡ`` (g: the cotangents of the m × n outputs, 0.0 where none).

    An operand stored transposed among the inputs (``nn.Linear``'s weight in ``x Wᵀ``) gets its
    gradient computed transposed (``B̄ᵀ = Ḡᵀ A``), so that it comes out in storage order and
    accumulates into the parameter gradient as one loop."""
    m, k, nn = n.params
    A, B = n.args[: m * k], n.args[m * k :]
    out: list = [None] * len(n.args)

    def transposed(entries, rows, cols):
        found = affine(entries, rows, cols)
        return found is not None and found[2] == 1 and found[3] != 1 and rows > 1

    gt = [g[i * nn + j] for j in range(nn) for i in range(m)]  # Ḡᵀ (nn, m)
    if any(_is_node(a) for a in A):
        if transposed(A, m, k):  # Āᵀ = B Ḡᵀ (k, m)
            for (l, i), v in zip(((l, i) for l in range(k) for i in range(m)), p.matmul(B, gt, k, nn, m)):
                out[i * k + l] = v
        else:
            Bt = [B[j * nn + i] for i in range(nn) for j in range(k)]
            for i, v in enumerate(p.matmul(g, Bt, m, nn, k)):
                out[i] = v
    if any(_is_node(b) for b in B):
        if transposed(B, k, nn):  # B̄ᵀ = Ḡᵀ A (nn, k)
            for (j, l), v in zip(((j, l) for j in range(nn) for l in range(k)), p.matmul(gt, A, nn, m, k)):
                out[m * k + l * nn + j] = v
        else:
            At = [A[i * k + j] for j in range(k) for i in range(m)]
            for i, v in enumerate(p.matmul(At, g, k, m, nn)):
                out[m * k + i] = v
    return tuple(out)


def _gemm_jvp(p, n, t):
    m, k, nn = n.params
    A, B = list(n.args[: m * k]), list(n.args[m * k :])
    tA, tB = t[: m * k], t[m * k :]
    out = None
    for left, right in ((tA, B), (A, tB)):
        if all(x is None for x in (left if left is tA else right)):
            continue
        left = [0.0 if x is None else x for x in left]
        right = [0.0 if x is None else x for x in right]
        term = p.matmul(left, right, m, k, nn)
        out = term if out is None else [p.apply("add", a, b) for a, b in zip(out, term)]
    return out


def _no_fold(*args):
    raise TypeError("not a foldable operation")


_OPS: list[Op] = [
    Op("in", "", "v", _no_fold),
    Op("add", "vv", "v", lambda a, b: a + b, _binary("+"), lambda p, n, g: (g, g),
       lambda p, n, t: _sum(p, t), _add_simplify, "11", commutative=True, torch=torch.add,
       aten=()),
    Op("sub", "vv", "v", lambda a, b: a - b, _binary("-"), lambda p, n, g: (g, p.apply("neg", g)),
       lambda p, n, t: None if t[0] is None and t[1] is None else p.apply("sub", 0.0 if t[0] is None else t[0], 0.0 if t[1] is None else t[1]),
       _sub_simplify, "11", torch=torch.sub),
    Op("mul", "vv", "v", lambda a, b: a * b, _binary("*"),
       lambda p, n, g: (p.apply("mul", g, n.args[1]), p.apply("mul", g, n.args[0])),
       lambda p, n, t: _sum(p, [_scaled(p, t[0], n.args[1]), _scaled(p, t[1], n.args[0])]),
       _mul_simplify, "11", commutative=True, torch=torch.mul),
    Op("div", "vv", "v", _ieee(np.divide), _binary("/"),
       lambda p, n, g: (p.apply("div", g, n.args[1]), p.apply("mul", p.apply("neg", g), p.apply("div", n, n.args[1]))),
       lambda p, n, t: _sum(p, [None if t[0] is None else p.apply("div", t[0], n.args[1]),
                                None if t[1] is None else p.apply("mul", p.apply("neg", t[1]), p.apply("div", n, n.args[1]))]),
       _div_simplify, "10", torch=torch.div),
    Op("neg", "v", "v", lambda a: -a, lambda a, prm: f"(-{a[0]})", lambda p, n, g: (p.apply("neg", g),),
       lambda p, n, t: None if t[0] is None else p.apply("neg", t[0]), _neg_simplify, "1",
       aten=(aten.neg.default,), torch=torch.neg),
    _unary("exp", _ieee(np.exp), lambda p, n, x: n, "0"),
    _unary("log", _ieee(np.log), lambda p, n, x: p.apply("div", 1.0, x), "1",
           vjp=lambda p, n, g: (p.apply("div", g, n.args[0]),)),
    _unary("sqrt", _ieee(np.sqrt), lambda p, n, x: p.apply("div", 0.5, n), "1",
           vjp=lambda p, n, g: (p.apply("div", g, p.apply("mul", 2.0, n)),), c=_call("v_sqrt")),
    _unary("rsqrt", _ieee(lambda x: 1.0 / np.sqrt(x)),
           lambda p, n, x: p.apply("mul", -0.5, p.apply("mul", p.apply("mul", n, n), n)), "0",
           vjp=lambda p, n, g: (p.apply("mul", p.apply("mul", -0.5, g), p.apply("mul", p.apply("mul", n, n), n)),),
           c=lambda a, prm: f"(C(1.0) / v_sqrt({a[0]}))"),
    _unary("sin", _ieee(np.sin), lambda p, n, x: p.apply("cos", x), "1"),
    _unary("cos", _ieee(np.cos), lambda p, n, x: p.apply("neg", p.apply("sin", x)), "1"),
    _unary("tan", _ieee(np.tan), lambda p, n, x: p.apply("add", 1.0, p.apply("mul", n, n)), "1"),
    _unary("tanh", _ieee(np.tanh), lambda p, n, x: p.apply("sub", 1.0, p.apply("mul", n, n)), "0"),
    _unary("sinh", _ieee(np.sinh), lambda p, n, x: p.apply("cosh", x), "1"),
    _unary("cosh", _ieee(np.cosh), lambda p, n, x: p.apply("sinh", x), "1"),
    _unary("log1p", _ieee(np.log1p), lambda p, n, x: p.apply("div", 1.0, p.apply("add", x, 1.0)), "1",
           vjp=lambda p, n, g: (p.apply("div", g, p.apply("add", n.args[0], 1.0)),)),
    _unary("expm1", _ieee(np.expm1), lambda p, n, x: p.apply("add", n, 1.0), "0"),
    _unary("atan", _ieee(np.arctan), lambda p, n, x: p.apply("div", 1.0, p.apply("add", p.apply("mul", x, x), 1.0)), "0",
           vjp=lambda p, n, g: (p.apply("div", g, p.apply("add", p.apply("mul", n.args[0], n.args[0]), 1.0)),)),
    _unary("asin", _ieee(np.arcsin), lambda p, n, x: p.apply("rsqrt", p.apply("add", p.apply("mul", p.apply("neg", x), x), 1.0)), "1"),
    _unary("acos", _ieee(np.arccos),
           lambda p, n, x: p.apply("neg", p.apply("rsqrt", p.apply("add", p.apply("mul", p.apply("neg", x), x), 1.0))), "1"),
    replace(_unary("abs", abs, lambda p, n, x: p.apply("sign", x), "1", helper=_ABS), helper99=_ABS99, simplify=_abs_simplify),
    Op("sign", "v", "v", lambda a: float((0.0 < a) - (a < 0.0)), _call("v_sign"), lambda p, n, g: (None,),
       lambda p, n, t: None, propagates="0", helper=_SIGN, aten=(aten.sign.default,), torch=torch.sign),
    Op("sigmoid", "v", "v", _ieee(lambda x: 1.0 / (1.0 + np.exp(-x))), lambda a, prm: f"(C(1.0) / (C(1.0) + v_exp(-{a[0]})))",
       lambda p, n, g: (p.apply("mul", p.apply("mul", g, p.apply("sub", 1.0, n)), n),),
       _unary_jvp(lambda p, n, x: p.apply("mul", p.apply("sub", 1.0, n), n)), propagates="0",
       aten=(aten.sigmoid.default,), torch=torch.sigmoid),
    Op("relu", "v", "v", lambda a: 0.0 if a < 0.0 else a, lambda a, prm: f"({a[0]} < C(0.0) ? C(0.0) : {a[0]})",
       lambda p, n, g: (p.apply("where", p.apply("le", n, 0.0), 0.0, g),),
       lambda p, n, t: None if t[0] is None else p.apply("where", p.apply("le", n, 0.0), 0.0, t[0]),
       propagates="0", aten=(aten.relu.default,), torch=torch.relu),
    Op("softplus", "v", "v", _softplus_fold, _softplus_c, _softplus_vjp, _softplus_jvp, propagates="0",
       torch=lambda x, beta=1.0, threshold=20.0: torch.nn.functional.softplus(x, beta, threshold)),
    Op("pow", "v", "v", lambda a, e: _pow_fold(a, e), lambda a, prm: f"v_pow({a[0]}, {float(prm[0])!r})",
       lambda p, n, g: (p.apply("mul", g, p.apply("mul", n.params[0], p.apply("pow", n.args[0], params=(n.params[0] - 1.0,)))),),
       _unary_jvp(lambda p, n, x: p.apply("mul", n.params[0], p.apply("pow", x, params=(n.params[0] - 1.0,)))),
       _pow_simplify, helper=_POW, torch=torch.pow, helper99=_POW99),
    Op("atan2", "vv", "v", _ieee(np.arctan2), _call("v_atan2"),
       lambda p, n, g: _atan2_vjp(p, n, g), lambda p, n, t: _atan2_jvp(p, n, t), propagates="00", helper=_ATAN2,
       aten=(aten.atan2.default,), torch=torch.atan2, helper99=_ATAN299),
    _extreme("max", False),
    _extreme("min", True),
    Op("clamp", "vvv", "v", lambda x, lo, hi: _min_fold(_max_fold(x, lo), hi), _call("v_clamp"), _clamp_vjp, _clamp_jvp,
       propagates="000", helper=_CLAMP, torch=torch.clamp),
    Op("nan_to_num", "v", "v", lambda x, nan, posinf, neginf: nan if x != x else (posinf if x == math.inf else (neginf if x == -math.inf else x)),
       lambda a, prm: f"v_nan_to_num({a[0]}, {', '.join(_lit(v) for v in prm)})",
       lambda p, n, g: (p.apply("mul", g, p.apply("to_value", p.apply("isfinite", n.args[0]))),),
       lambda p, n, t: None if t[0] is None else p.apply("mul", t[0], p.apply("to_value", p.apply("isfinite", n.args[0]))),
       propagates="0", helper=_NAN_TO_NUM, torch=torch.nan_to_num),
    Op("amax", "v*", "v", _reduce_fold(_max_fold), _reduce_c("v_max"), _amax_vjp, _amax_jvp, propagates="0*", helper=_MAX),
    Op("amin", "v*", "v", _reduce_fold(_min_fold), _reduce_c("v_min"), _amax_vjp, _amax_jvp, propagates="0*", helper=_MIN),
    Op("norm2", "v*", "v", _norm_fold, _norm_c, _norm_vjp, _norm_jvp, propagates="1*"),
    Op("where", "mvv", "v", lambda c, a, b: a if c else b, lambda a, prm: f"({a[0]} ? {a[1]} : {a[2]})",
       lambda p, n, g: (None, p.apply("where", n.args[0], g, 0.0), p.apply("where", n.args[0], 0.0, g)),
       _where_jvp, _select_simplify("where"), "000", torch=torch.where),
    Op("mwhere", "mmm", "m", lambda c, a, b: a if c else b, lambda a, prm: f"(({a[0]} & {a[1]}) | (~{a[0]} & {a[2]}))",
       simplify=_select_simplify("mwhere"), c99=lambda a, prm: f"({a[0]} ? {a[1]} : {a[2]})"),
    Op("to_value", "m", "v", lambda c: 1.0 if c else 0.0, lambda a, prm: f"({a[0]} ? C(1.0) : C(0.0))",
       lambda p, n, g: (None,), lambda p, n, t: None),
    Op("isfinite", "v", "m", lambda x: math.isfinite(x), lambda a, prm: f"(({a[0]} - {a[0]}) == C(0.0))",
       aten=(aten.isfinite.default,), torch=torch.isfinite),
    Op("lt", "vv", "m", lambda a, b: a < b, _binary("<"), simplify=_lt_simplify, torch=torch.lt),
    Op("le", "vv", "m", lambda a, b: a <= b, _binary("<="), torch=torch.le),
    Op("eq", "vv", "m", lambda a, b: a == b, _binary("=="), commutative=True, torch=torch.eq),
    Op("and", "mm", "m", lambda a, b: a and b, _binary("&"), simplify=_logic_simplify(True), commutative=True),
    Op("or", "mm", "m", lambda a, b: a or b, _binary("|"), simplify=_logic_simplify(False), commutative=True),
    Op("not", "m", "m", lambda a: not a, lambda a, prm: f"(~{a[0]})", simplify=_not_simplify,
       c99=lambda a, prm: f"(!{a[0]})"),
    Op("gemm", "v*", "a", _no_fold, None, _gemm_vjp, _gemm_jvp, statement=_gemm_statement),
    Op("elem", "a", "v", _no_fold, None),
]


def _atan2_vjp(p, n, g):
    y, x = n.args
    recip = p.apply("div", 1.0, p.apply("add", p.apply("mul", y, y), p.apply("mul", x, x)))
    return (p.apply("mul", p.apply("mul", g, x), recip), p.apply("mul", p.apply("mul", g, p.apply("neg", y)), recip))


def _atan2_jvp(p, n, t):
    if t[0] is None and t[1] is None:
        return None
    y, x = n.args
    recip = p.apply("div", 1.0, p.apply("add", p.apply("mul", y, y), p.apply("mul", x, x)))
    terms = [None if t[0] is None else p.apply("mul", p.apply("mul", t[0], x), recip),
             None if t[1] is None else p.apply("mul", p.apply("mul", t[1], p.apply("neg", y)), recip)]
    return _sum(p, terms)


#: Operations that map finite operands to a finite result (barring overflow of sums and products).
_CLOSED = {"add", "sub", "mul", "neg", "sin", "cos", "tanh", "atan", "abs", "sign", "sigmoid", "relu", "softplus", "atan2",
           "max", "min", "clamp", "nan_to_num", "amax", "amin", "norm2", "where", "mwhere", "to_value", "isfinite", "lt", "le",
           "eq", "and", "or", "not", "gemm", "elem"}

#: The table: name -> :class:`Op`.
OPS: dict[str, Op] = {op.name: replace(op, closed=op.name in _CLOSED) for op in _OPS}
