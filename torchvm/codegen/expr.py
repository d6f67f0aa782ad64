"""Scalar programs: a DAG of typed scalar operations with constant folding and common-subexpression
elimination, built by operator overloading.

A :class:`Program` owns its nodes. Every value is a constant — a Python ``float`` (a value) or
``bool`` (a mask) — or a :class:`Node` whose ``kind`` says which (``"v"``, ``"m"``; ``"a"`` for
the array of a dense product). :meth:`Program.apply` builds one operation of the table
:data:`~torchvm.codegen.ops.OPS`: on constants it folds (IEEE semantics), with some constant
operands it applies the operation's identities, otherwise it returns the existing node for the same
operation on the same operands (hash-consing; constants are keyed by their bits, so ``True`` and
``1.0``, ``0.0`` and ``-0.0`` are different operands) or makes a new one.

A product with a constant zero stays a node, marked zero (:meth:`Program.is_zero`), so that
where it is used — divided by, compared, returned — it has its IEEE value (``-0.0``, NaN). The one
identity that is not exact for every IEEE operand is that an addition absorbs such a node
(``a + x·0 = a``, which needs a finite ``x``): it records the node in :attr:`Program.assumed`, and
the compiled kernel checks at run time that these values were finite (:mod:`torchvm.codegen.emit`).
Inside :meth:`Program.exactly` nothing is absorbed (derivatives are built that way). A program
larger than its ``limit`` raises :class:`TooLarge`.
"""

from __future__ import annotations

import contextlib
from collections.abc import Collection, Iterator, Sequence

import numpy as np

from .node import Node, affine
from .ops import OPS

__all__ = ["Program", "Node", "Unsupported", "TooLarge", "affine", "topological", "value_of", "DENSE_MIN"]

#: Products ``(m, k) @ (k, n)`` with at least this many multiplications become one dense ``gemm``
#: node (a loop over the operands in C++) instead of unrolled scalar sums.
DENSE_MIN = 256


class Unsupported(Exception):
    """A traced function that cannot become a scalar program (the message says why)."""


class TooLarge(Unsupported):
    """The scalar program exceeds its node budget."""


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
        assumed: ``{index: node}`` of the zero nodes that an addition absorbed (assumed finite).
        zeros: the indices of the zero nodes.
        operations: the number of nodes that compute (not inputs, not reads of a dense product).
        limit: the largest number of operations (``None``: no limit).
    """

    def __init__(self, limit: int | None = None):
        self._table: dict[tuple, Node] = {}
        self.nodes: list[Node] = []
        self.assumed: dict[int, Node] = {}
        self.zeros: set[int] = set()
        self.limit = limit
        self.operations = 0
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
        """Record that a fold assumed the zero node ``x`` finite; ``False`` (do not fold) inside
        :meth:`exactly`."""
        if self._exact:
            return False
        self.assumed[x.idx] = x
        return True

    def is_zero(self, x) -> bool:
        """Whether ``x`` is a zero node: a product with a constant zero, or made of such (zero
        wherever its operands are finite)."""
        return isinstance(x, Node) and x.idx in self.zeros

    def zero_node(self, op: str, args: tuple) -> Node:
        """The node ``op(args)``, marked zero (see :meth:`is_zero`)."""
        node = self._make(op, args, ())
        self.zeros.add(node.idx)
        return node

    def finite_sources(self, x: Node | Sequence[Node]) -> list[Node]:
        """The values whose finiteness makes the zero node ``x`` (or every one of the zero nodes ``x``)
        finite: its non-zero operands, each once."""
        out, stack, seen = [], [x] if isinstance(x, Node) else list(x), set()
        while stack:
            n = stack.pop()
            if n.idx in seen:
                continue
            seen.add(n.idx)
            if self.is_zero(n):
                stack.extend(a for a in n.args if isinstance(a, Node))
            else:
                out.append(n)
        return out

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
            if name not in ("in", "elem"):
                self.operations += 1
                if self.limit is not None and self.operations > self.limit:
                    raise TooLarge(f"the scalar program exceeds the node budget of {self.limit} operations")
            node = Node(name, args, params, len(self.nodes), OPS[name].result, self)
            self._table[key] = node
            self.nodes.append(node)
        return node

    def matmul(self, A: Sequence, B: Sequence, m: int, k: int, n: int) -> list:
        """``A (m, k) @ B (k, n)``, both row-major flat sequences of values; the ``m n`` results.

        One dense ``gemm`` node for large products of operands with few zeros, otherwise unrolled
        sums of products (left to right), which fold constant operands."""
        A, B = [value_of(a) for a in A], [value_of(b) for b in B]

        def sparse(xs):  # more than 1 in 10 entries a constant or zero node: unrolling folds them
            return 10 * sum(1 for x in xs if (not isinstance(x, Node) and x == 0.0) or self.is_zero(x)) > len(xs)

        dense = (m * k * n >= DENSE_MIN and not sparse(A) and not sparse(B)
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


def topological(outputs, stop: Collection[int] = ()) -> list[Node]:
    """The nodes the ``outputs`` (nodes or constants) depend on, each after its operands; the
    nodes whose index is in ``stop`` are included but not walked through (leaves)."""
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
        if node.idx not in stop:
            stack.extend((a, False) for a in node.args if isinstance(a, Node) and a.idx not in seen)
    return order
