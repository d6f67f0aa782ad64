"""Loops from straight-line programs: runs of isomorphic scalar operations become one loop.

A layer of a network lowers to one scalar operation per element (:mod:`torchvm.codegen.lower`),
and its derivative to a few more per element, so straight-line C++ grows with the width of every
layer. :func:`find_groups` recovers the loops: a *group* is a run of nodes with the same operation
and parameters whose operands are, member by member,

* entries ``offset + stride·r`` of one array (an input array, the values computed before the
  time loop, the outputs of a dense product, or another group), for the member ``r``;
* one value common to all members (a node or a constant), or
* a constant per member (a table).

Every member is computed by exactly its own operation on exactly its own operands, so the loop
gives the same values, bit for bit, as the statements it replaces. Nodes are grouped level by
level (a node's level is one more than its operands' highest), so a group only reads values of
lower levels and the groups and the remaining scalar nodes form an acyclic graph.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Hashable, Sequence
from dataclasses import dataclass, field

from .expr import Node
from .ops import OPS

__all__ = ["Slot", "Group", "find_groups", "RUN_MIN"]

#: The fewest members a group has (shorter runs stay statements).
RUN_MIN = 4


@dataclass(frozen=True)
class Slot:
    """How member ``r`` of a group reads one operand: ``array[offset + stride·r]`` (``array`` the key
    of an array), ``value`` for all members, or ``table[r]`` (constants)."""

    array: Hashable | None = None
    offset: int = 0
    stride: int = 0
    value: object = None
    table: tuple | None = None


@dataclass
class Group:
    """A run of isomorphic nodes (member ``r`` is ``members[r]``), computed by one loop."""

    op: str
    params: tuple
    kind: str
    members: list[Node]
    slots: list[Slot] = field(default_factory=list)

    @property
    def size(self) -> int:
        return len(self.members)


def _candidate(n: Node) -> bool:
    op = OPS[n.op]
    return n.op not in ("in", "elem", "gemm") and op.c is not None and op.statement is None


def find_groups(order: Sequence[Node], position: Callable[[Node], tuple[Hashable, int] | None],
                run_min: int = RUN_MIN) -> tuple[list[Group], dict[int, tuple[int, int]]]:
    """The groups among the nodes ``order`` (topological), and ``{node index: (group, member)}``.

    ``position(node)`` says where a node that is not computed here lies: ``(array key, index)``, or
    ``None``. Group ``g``'s array has the key ``("group", g)``."""
    level: dict[int, int] = {}
    for n in order:
        level[n.idx] = 1 + max((level.get(a.idx, 0) for a in n.args if isinstance(a, Node)), default=0)
    by_level: dict[int, list[Node]] = defaultdict(list)
    for n in order:
        if position(n) is None and _candidate(n):
            by_level[level[n.idx]].append(n)
    groups: list[Group] = []
    member: dict[int, tuple[int, int]] = {}

    def where(a) -> tuple[Hashable, int] | None:
        if not isinstance(a, Node):
            return None
        found = member.get(a.idx)
        return (("group", found[0]), found[1]) if found is not None else position(a)

    for lv in sorted(by_level):
        buckets: dict[tuple, list[tuple[Node, list]]] = defaultdict(list)
        for n in by_level[lv]:
            desc, pos = [], []
            for a in n.args:
                w = where(a)
                if w is not None:
                    desc.append(("a", w[0]))
                    pos.append(w[1])
                elif isinstance(a, Node):
                    desc.append(("v", a.idx))
                else:
                    desc.append(("c", type(a).__name__))
            buckets[(n.op, n.params, tuple(desc))].append((n, pos))
        for (op, params, desc), entries in buckets.items():
            if len(entries) < run_min:
                continue
            entries.sort(key=lambda e: (e[1], e[0].idx))
            for run in _affine_runs(entries, run_min):
                g = len(groups)
                nodes = [n for n, _ in run]
                slots, j = [], 0
                for i, d in enumerate(desc):
                    if d[0] == "a":
                        p0 = run[0][1][j]
                        step = run[1][1][j] - p0
                        slots.append(Slot(array=d[1], offset=p0, stride=step))
                        j += 1
                    elif d[0] == "v":
                        slots.append(Slot(value=nodes[0].args[i]))
                    else:
                        consts = tuple(n.args[i] for n in nodes)
                        same = all(type(c) is type(consts[0]) and repr(c) == repr(consts[0]) for c in consts)
                        slots.append(Slot(value=consts[0]) if same else Slot(table=consts))
                groups.append(Group(op, params, nodes[0].kind, nodes, slots))
                for r, n in enumerate(nodes):
                    member[n.idx] = (g, r)
    return groups, member


def _affine_runs(entries: list[tuple[Node, list]], run_min: int) -> list[list[tuple[Node, list]]]:
    """Maximal runs of consecutive ``entries`` whose array positions are ``offset + stride·r``."""
    runs, i = [], 0
    while i + 1 < len(entries):
        start = entries[i][1]
        steps = [b - a for a, b in zip(start, entries[i + 1][1])]
        j = i + 2
        while j < len(entries) and all(p == s + d * (j - i) for p, s, d in zip(entries[j][1], start, steps)):
            j += 1
        if j - i >= run_min:
            runs.append(entries[i:j])
            i = j
        else:
            i += 1
    return runs
