"""Scalar programs: a DAG of scalar operations with constant folding and common-subexpression
elimination, built by operator overloading.

A :class:`Program` owns its nodes. Values are either Python constants (``float``; ``bool`` for
conditions) or :class:`Node` objects; arithmetic on them folds constants and algebraic identities
(``x * 0 = 0``, ``x * 1 = x``, ``x + 0 = x``, ...) and returns an existing node for an operation
that was built before (hash-consing), so a traced function comes out as a small straight-line
program. The identities ignore IEEE special cases (``0 * inf``): the programs are for finite
arithmetic, and a non-finite state is caught by the divergence check of the rollout.

Node operations (``op``): ``in`` (a named input), ``add sub mul div neg``, the unary functions of
:data:`UNARY`, ``pow`` (constant exponent), ``max min``, ``lt le eq`` (conditions), ``and or not``,
``where`` (select).
"""

from __future__ import annotations

import math

__all__ = ["Program", "Node", "UNARY", "is_node", "value_of"]

#: Unary functions: name -> (Python implementation for folding).
UNARY = {
    "sin": math.sin, "cos": math.cos, "tan": math.tan, "exp": math.exp, "log": math.log, "sqrt": math.sqrt,
    "tanh": math.tanh, "sinh": math.sinh, "cosh": math.cosh, "log1p": math.log1p, "expm1": math.expm1,
    "abs": abs, "atan": math.atan, "asin": math.asin, "acos": math.acos,
    "nsqrt": math.sqrt,  # the square root of a vector norm (derivative 0 at 0, see torchvm.codegen.ad)
}
CONDITIONS = ("lt", "le", "eq", "and", "or", "not")


class Node:
    """One operation of a :class:`Program` (immutable; compare by identity)."""

    __slots__ = ("op", "args", "idx", "program")

    def __init__(self, op: str, args: tuple, idx: int, program: "Program"):
        self.op, self.args, self.idx, self.program = op, args, idx, program

    @property
    def is_condition(self) -> bool:
        return self.op in CONDITIONS

    def __add__(self, other):
        return self.program.add(self, other)

    def __radd__(self, other):
        return self.program.add(other, self)

    def __sub__(self, other):
        return self.program.sub(self, other)

    def __rsub__(self, other):
        return self.program.sub(other, self)

    def __mul__(self, other):
        return self.program.mul(self, other)

    def __rmul__(self, other):
        return self.program.mul(other, self)

    def __truediv__(self, other):
        return self.program.div(self, other)

    def __rtruediv__(self, other):
        return self.program.div(other, self)

    def __neg__(self):
        return self.program.neg(self)

    def __pos__(self):
        return self

    def __bool__(self):
        raise TypeError("a traced value has no truth value (data-dependent Python control flow)")

    def __repr__(self) -> str:
        return f"<{self.op} #{self.idx}>"


def is_node(x) -> bool:
    return isinstance(x, Node)


def value_of(x):
    """A constant as a Python ``float``/``bool`` (numpy scalars included); a node unchanged."""
    if isinstance(x, Node) or isinstance(x, bool):
        return x
    if hasattr(x, "dtype") and x.dtype == bool:
        return bool(x)
    return float(x)


class Program:
    """The node table of one scalar program (see the module docstring)."""

    def __init__(self):
        self._table: dict[tuple, Node] = {}
        self.nodes: list[Node] = []

    def __len__(self) -> int:
        return len(self.nodes)

    def _make(self, op: str, *args) -> Node:
        key = (op,) + tuple(a.idx if isinstance(a, Node) else ("c", a) for a in args)
        node = self._table.get(key)
        if node is None:
            node = Node(op, args, len(self.nodes), self)
            self._table[key] = node
            self.nodes.append(node)
        return node

    def input(self, name) -> Node:
        """The input called ``name`` (any hashable)."""
        return self._make("in", name)

    @staticmethod
    def _ordered(a, b):
        """Canonical operand order of a commutative operation (constants first, then by index)."""
        ka = -1 if not isinstance(a, Node) else a.idx
        kb = -1 if not isinstance(b, Node) else b.idx
        return (b, a) if ka > kb else (a, b)

    # -------------------------------------------------------------------------- arithmetic
    def add(self, a, b):
        a, b = value_of(a), value_of(b)
        if not isinstance(a, Node) and not isinstance(b, Node):
            return a + b
        if not isinstance(a, Node) and a == 0:
            return b
        if not isinstance(b, Node) and b == 0:
            return a
        if isinstance(b, Node) and b.op == "neg":
            return self.sub(a, b.args[0])
        if isinstance(a, Node) and a.op == "neg":
            return self.sub(b, a.args[0])
        return self._make("add", *self._ordered(a, b))

    def sub(self, a, b):
        a, b = value_of(a), value_of(b)
        if not isinstance(a, Node) and not isinstance(b, Node):
            return a - b
        if not isinstance(b, Node) and b == 0:
            return a
        if not isinstance(a, Node) and a == 0:
            return self.neg(b)
        if a is b:
            return 0.0
        if isinstance(b, Node) and b.op == "neg":
            return self.add(a, b.args[0])
        return self._make("sub", a, b)

    def mul(self, a, b):
        a, b = value_of(a), value_of(b)
        if not isinstance(a, Node) and not isinstance(b, Node):
            return a * b
        if not isinstance(a, Node):
            a, b = b, a
        if not isinstance(b, Node):
            if b == 0:
                return 0.0
            if b == 1:
                return a
            if b == -1:
                return self.neg(a)
            if a.op == "mul" and not isinstance(a.args[1], Node):  # (x c1) c2 = x (c1 c2)
                return self.mul(a.args[0], a.args[1] * b)
            return self._make("mul", a, b)
        return self._make("mul", *self._ordered(a, b))

    def div(self, a, b):
        a, b = value_of(a), value_of(b)
        if not isinstance(a, Node) and not isinstance(b, Node):
            return a / b
        if not isinstance(b, Node) and b in (1, -1):
            return a if b == 1 else self.neg(a)
        if not isinstance(a, Node) and a == 0:
            return 0.0
        return self._make("div", a, b)

    def neg(self, a):
        a = value_of(a)
        if not isinstance(a, Node):
            return -a
        if a.op == "neg":
            return a.args[0]
        return self._make("neg", a)

    def unary(self, name: str, a):
        a = value_of(a)
        if not isinstance(a, Node):
            return float(UNARY[name](a))
        return self._make(name, a)

    def pow(self, a, exponent: float):
        a, exponent = value_of(a), float(exponent)
        if not isinstance(a, Node):
            return float(a**exponent)
        if exponent == 1:
            return a
        if exponent == 2:
            return self.mul(a, a)
        if exponent == 0.5:
            return self.unary("sqrt", a)
        return self._make("pow", a, exponent)

    def maximum(self, a, b):
        a, b = value_of(a), value_of(b)
        if not isinstance(a, Node) and not isinstance(b, Node):
            return max(a, b)
        if a is b:
            return a
        return self._make("max", a, b)

    def minimum(self, a, b):
        a, b = value_of(a), value_of(b)
        if not isinstance(a, Node) and not isinstance(b, Node):
            return min(a, b)
        if a is b:
            return a
        return self._make("min", a, b)

    # -------------------------------------------------------------------------- conditions
    def compare(self, op: str, a, b):
        """``a < b`` (``lt``), ``a <= b`` (``le``) or ``a == b`` (``eq``)."""
        a, b = value_of(a), value_of(b)
        if not isinstance(a, Node) and not isinstance(b, Node):
            return {"lt": a < b, "le": a <= b, "eq": a == b}[op]
        if a is b:
            return op != "lt"
        if op == "eq":
            a, b = self._ordered(a, b)
        return self._make(op, a, b)

    def logical_and(self, a, b):
        a, b = value_of(a), value_of(b)
        if not isinstance(a, Node):
            return b if a else False
        if not isinstance(b, Node):
            return a if b else False
        return self._make("and", *self._ordered(a, b))

    def logical_or(self, a, b):
        a, b = value_of(a), value_of(b)
        if not isinstance(a, Node):
            return True if a else b
        if not isinstance(b, Node):
            return True if b else a
        return self._make("or", *self._ordered(a, b))

    def logical_not(self, a):
        a = value_of(a)
        if not isinstance(a, Node):
            return not a
        if a.op == "not":
            return a.args[0]
        return self._make("not", a)

    def where(self, c, a, b):
        c, a, b = value_of(c), value_of(a), value_of(b)
        if not isinstance(c, Node):
            return a if c else b
        if a is b or (not isinstance(a, Node) and not isinstance(b, Node) and a == b and type(a) is type(b)):
            return a
        if c.op == "not":
            return self.where(c.args[0], b, a)
        return self._make("where", c, a, b)


def topological(outputs) -> list[Node]:
    """The nodes the ``outputs`` (nodes or constants) depend on, each after its arguments."""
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
