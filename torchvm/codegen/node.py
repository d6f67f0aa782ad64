"""The node of a scalar program, and the one structural query on nodes: the bottom layer of
:mod:`torchvm.codegen`.

A :class:`Node` is one operation of a :class:`~torchvm.codegen.expr.Program` (its arithmetic
operators build new nodes through the program that owns it); :func:`affine` recognises entries
that read one input array with constant strides (a weight matrix among the parameters). Both are
used by the op table (:mod:`torchvm.codegen.ops`, the derivative of a dense product), the
programs (:mod:`torchvm.codegen.expr`, which re-exports them) and the emitter
(:mod:`torchvm.codegen.emit`); this module imports none of them.
"""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["Node", "affine"]


class Node:
    """One operation of a :class:`~torchvm.codegen.expr.Program` (immutable; compare by identity)."""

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


def affine(entries: Sequence, rows: int, cols: int):
    """``(kind, base, row stride, col stride)`` if ``entries`` (row-major (rows, cols)) are the
    inputs ``(kind, base + i s0 + l s1)`` of one input array (e.g. a weight matrix among the
    parameters), else ``None``."""
    first = entries[0]
    if not (isinstance(first, Node) and first.op == "in" and isinstance(first.params[0], tuple) and len(first.params[0]) == 2):
        return None
    kind, base = first.params[0]

    def index(e):
        return e.params[0][1] if isinstance(e, Node) and e.op == "in" and isinstance(e.params[0], tuple) else None

    s0 = (index(entries[cols]) - base) if rows > 1 and index(entries[cols]) is not None else 0
    s1 = (index(entries[1]) - base) if cols > 1 and index(entries[1]) is not None else 0
    for i in range(rows):
        for l in range(cols):
            e = entries[i * cols + l]
            if not (isinstance(e, Node) and e.op == "in" and e.params[0] == (kind, base + i * s0 + l * s1)):
                return None
    return kind, base, s0, s1
