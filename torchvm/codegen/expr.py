"""Scalar programs: a DAG of typed scalar operations with constant folding and common-subexpression
elimination, built by operator overloading.

A :class:`Program` owns its nodes. Every value is a constant — a Python ``float`` (a value) or
``bool`` (a mask) — or a :class:`Node` whose ``kind`` says which (``"v"``, ``"m"``; ``"a"`` for
the array of a dense product). :meth:`Program.apply` builds one operation of the table
:data:`~torchvm.codegen.ops.OPS`: on constants it folds (IEEE semantics), with some constant
operands it applies the operation's identities, otherwise it returns the existing node for the same
operation on the same operands (hash-consing; constants are keyed by their bits, so ``True`` and
``1.0``, ``0.0`` and ``-0.0`` are different operands) or makes a new one.

The one identity that is not exact for every IEEE operand, ``x * 0 = 0``, records ``x`` in
:attr:`Program.assumed`; the compiled kernel checks at run time that these values are finite
(:mod:`torchvm.codegen.emit`). Inside :meth:`Program.exactly` it is not applied (derivatives are
built that way). A program larger than its ``limit`` raises :class:`TooLarge`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Sequence

import numpy as np

from .ops import OPS

__all__ = ["Program", "Node", "Unsupported", "TooLarge", "topological", "value_of", "DENSE_MIN"]

#: Products ``(m, k) @ (k, n)`` with at least this many multiplications become one dense ``gemm``
#: node (a loop over the operands in C++) instead of unrolled scalar sums.
DENSE_MIN = 256


class Unsupported(Exception):
    """A traced function that cannot become a scalar program (the message says why)."""


class TooLarge(Unsupported):
    """The scalar program exceeds its node budget."""


class Node:
    """One operation of a :class:`Program` (immutable; compare by identity)."""

    __slots__ = ("op", "args", "params", "idx", "kind", "program")

    def __init__(self, op: str, args: tuple, params: tuple, idx: int, kind: str, program: "Program"):
        self.op, self.args, self.params, self.idx, self.kind, self.program = op, args, params, idx, kind, program

    def __add__(self, other):
        return self.program.apply("add", self, other)

    def __radd__(self, other):
        return self.program.apply("add", other, self)

    def __sub__(self, other):
        return self.program.apply("sub", self, other)

    def __rsub__(self, other):
        return self.program.apply("sub", other, self)

    def __mul__(self, other):
        return self.program.apply("mul", self, other)

    def __rmul__(self, other):
        return self.program.apply("mul", other, self)

    def __truediv__(self, other):
        return self.program.apply("div", self, other)

    def __rtruediv__(self, other):
        return self.program.apply("div", other, self)

    def __neg__(self):
        return self.program.apply("neg", self)

    def __bool__(self):
        raise TypeError("a traced value has no truth value (data-dependent Python control flow)")

    def __repr__(self) -> str:
        return f"<{self.op}{list(self.params) if self.params else ''} #{self.idx}:{self.kind}>"


def value_of(x):
    """A constant as a Python ``float`` (value) or ``bool`` (mask; numpy booleans included); a
    node unchanged."""
    if isinstance(x, (Node, bool)):
        return x
    if isinstance(x, np.bool_) or (hasattr(x, "dtype") and x.dtype == bool):
        return bool(x)
    return float(x)


class Program:
    """The node table of one scalar program (see the module docstring).

    Attributes:
        nodes: every node, in creation order (each after its operands).
        assumed: ``{index: node}`` of the values that ``x * 0 = 0`` assumed finite.
        limit: the largest number of nodes (``None``: no limit).
    """

    def __init__(self, limit: int | None = None):
        self._table: dict[tuple, Node] = {}
        self.nodes: list[Node] = []
        self.assumed: dict[int, Node] = {}
        self.limit = limit
        self._exact = False

    def __len__(self) -> int:
        return len(self.nodes)

    @staticmethod
    def key(x):
        """The hash-consing key of an operand: a node's index, a constant's kind and bits."""
        if isinstance(x, Node):
            return x.idx
        if isinstance(x, bool):
            return ("m", x)
        return ("v", float(x).hex())

    @contextlib.contextmanager
    def exactly(self) -> Iterator[None]:
        """Build without the finite-operand identity ``x * 0 = 0`` (every fold exact)."""
        saved, self._exact = self._exact, True
        try:
            yield
        finally:
            self._exact = saved

    def assume_finite(self, x: Node) -> bool:
        """Record that a fold assumed ``x`` finite; ``False`` (do not fold) inside :meth:`exactly`."""
        if self._exact:
            return False
        self.assumed[x.idx] = x
        return True

    def input(self, name) -> Node:
        """The input value called ``name`` (any hashable)."""
        return self._make("in", (), (name,))

    def _operand(self, a, kind: str, op: str):
        if isinstance(a, Node):
            if a.kind != kind:
                raise TypeError(f"{op}: a {'mask' if kind == 'm' else 'value'} operand expected, got {a!r}")
            return a
        a = value_of(a)
        if (kind == "m") != isinstance(a, bool):
            raise TypeError(f"{op}: a {'mask' if kind == 'm' else 'value'} operand expected, got {a!r}")
        return a

    def apply(self, name: str, *args, params: tuple = ()):
        """The value of operation ``name`` of :data:`~torchvm.codegen.ops.OPS` on ``args``."""
        op = OPS[name]
        kinds = op.arg_kinds(len(args))
        args = tuple(self._operand(a, k, name) for a, k in zip(args, kinds))
        if not any(isinstance(a, Node) for a in args):
            return op.fold(*args, *params)
        if op.simplify is not None:
            out = op.simplify(self, args, params)
            if out is not None:
                return out
        if op.commutative:
            args = tuple(sorted(args, key=lambda a: (1, a.idx) if isinstance(a, Node) else (0, self.key(a))))
        return self._make(name, args, params)

    def _make(self, name: str, args: tuple, params: tuple) -> Node:
        key = (name, params) + tuple(self.key(a) for a in args)
        node = self._table.get(key)
        if node is None:
            if self.limit is not None and len(self.nodes) >= self.limit:
                raise TooLarge(f"the scalar program exceeds the node budget of {self.limit} operations")
            node = Node(name, args, params, len(self.nodes), OPS[name].result, self)
            self._table[key] = node
            self.nodes.append(node)
        return node

    def matmul(self, A: Sequence, B: Sequence, m: int, k: int, n: int) -> list:
        """``A (m, k) @ B (k, n)``, both row-major flat sequences of values; the ``m n`` results.

        One dense ``gemm`` node for large products with few constant zeros, otherwise unrolled
        sums of products (left to right), which fold constant operands."""
        A, B = [value_of(a) for a in A], [value_of(b) for b in B]
        zeros = sum(1 for x in A + B if not isinstance(x, Node) and x == 0.0)
        dense = (m * k * n >= DENSE_MIN and k > 1 and zeros * 4 < len(A) + len(B)
                 and any(isinstance(x, Node) for x in A + B))
        if dense:
            gemm = self._make("gemm", tuple(self._operand(x, "v", "gemm") for x in A + B), (m, k, n))
            return [self._make("elem", (gemm,), (i,)) for i in range(m * n)]
        out = []
        for i in range(m):
            for j in range(n):
                acc = None
                for q in range(k):
                    term = self.apply("mul", A[i * k + q], B[q * n + j])
                    acc = term if acc is None else self.apply("add", acc, term)
                out.append(0.0 if acc is None else acc)
        return out


def topological(outputs) -> list[Node]:
    """The nodes the ``outputs`` (nodes or constants) depend on, each after its operands."""
    order, seen = [], set()
    stack = [(o, False) for o in outputs if isinstance(o, Node)]
    while stack:
        node, done = stack.pop()
        if done:
            order.append(node)
            continue
        if node.idx in seen:
            continue
        seen.add(node.idx)
        stack.append((node, True))
        stack.extend((a, False) for a in node.args if isinstance(a, Node) and a.idx not in seen)
    return order
