"""Parameter-only work out of the time loop: which values of a scalar program depend on the
parameters alone, and which of them the rest of the program reads.

In a rollout kernel the parameters ``θ`` are constant over the whole horizon, so every value that
depends only on them and on constants — ``scale · exp θ`` of a positive parameter, the squared
weights of an input-convex network, a network's activations at ``z = 0``, products of weights — is
the same at every right-hand-side call. :func:`parameter_only` finds them: the *static* values
(computed from the inputs of the given kinds and constants only) and among them the *frontier*,
the static values that a non-static one (or an output) reads. The kernel computes the frontier once
per block of scenarios (:mod:`torchvm.fast.kernel`), the right-hand side reads it like an input
array, and in reverse mode the cotangents of the frontier are accumulated over the horizon and
chained back to ``θ`` once, at the end (the vector–Jacobian product of the frontier).

Masks are not stored: a static condition that a non-static value reads is recomputed there, from
frontier values. The frontier is ordered so that the operands of dense products lie in it as
strided arrays (read in place by the product's loops): the entries of each product's operands
first, row by row, then the rest in program order.
"""

from __future__ import annotations

from collections.abc import Collection, Sequence
from dataclasses import dataclass

from .expr import Node, topological

__all__ = ["Hoisting", "parameter_only"]


@dataclass(frozen=True)
class Hoisting:
    """The parameter-only part of a program (see the module docstring).

    Attributes:
        static: the indices of the static nodes (the inputs of the static kinds included).
        frontier: the static values computed once, in their storage order (entry ``k`` is
            ``frontier[k]``).
    """

    static: frozenset[int]
    frontier: tuple[Node, ...]

    @property
    def located(self) -> dict[int, int]:
        """``{node index: k}`` of the frontier."""
        return {n.idx: k for k, n in enumerate(self.frontier)}


def _is_static_input(node: Node, kinds: Collection[str]) -> bool:
    name = node.params[0]
    return isinstance(name, tuple) and len(name) == 2 and name[0] in kinds


def parameter_only(values: Sequence, kinds: Collection[str] = ("theta",)) -> Hoisting:
    """The static nodes and the frontier of the program computing ``values`` (nodes or constants),
    static meaning computed from inputs ``(kind, i)`` with ``kind`` in ``kinds`` and constants only."""
    order = topological(list(values))
    static: set[int] = set()
    for n in order:
        if n.op == "in":
            if _is_static_input(n, kinds):
                static.add(n.idx)
        elif all(not isinstance(a, Node) or a.idx in static for a in n.args):
            static.add(n.idx)
    # what the rest of the program reads: walk down through non-static nodes and static masks
    frontier: dict[int, Node] = {}
    main: list[Node] = []
    seen: set[int] = set()
    stack = [v for v in values if isinstance(v, Node)]
    while stack:
        n = stack.pop()
        if n.idx in seen:
            continue
        seen.add(n.idx)
        if n.idx in static and n.kind == "v":
            if n.op != "in":
                frontier[n.idx] = n
            continue
        main.append(n)
        stack.extend(a for a in n.args if isinstance(a, Node))
    ordered: list[Node] = []
    placed: set[int] = set()
    for g in sorted((n for n in main if n.op == "gemm"), key=lambda n: n.idx):
        m, k, nn = g.params
        for block in (g.args[: m * k], g.args[m * k :]):
            if all(isinstance(a, Node) and a.idx in frontier and a.idx not in placed for a in block):
                for a in block:
                    if a.idx not in placed:  # an entry repeated within the block is placed once
                        placed.add(a.idx)
                        ordered.append(a)
    ordered += [frontier[i] for i in sorted(frontier) if i not in placed]
    return Hoisting(frozenset(static), tuple(ordered))
