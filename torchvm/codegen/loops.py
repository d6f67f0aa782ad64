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
from collections.abc import Callable, Collection, Hashable, Mapping, Sequence
from dataclasses import dataclass, field

from .expr import Node
from .ops import OPS

__all__ = ["Slot", "Group", "Cluster", "Chain", "find_groups", "fuse", "find_chains", "RUN_MIN"]

#: The fewest members a group has: shorter runs stay statements (in registers; measured on the
#: laparoscopy loop's mechanism, loops of fewer members were slower than its straight-line code).
RUN_MIN = 16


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


@dataclass
class Cluster:
    """Groups computed in one loop: ``members`` (group ids, in dependency order) whose values all but
    the last one's (the ``root``'s) are read only by later members of the cluster, each at its own
    index, so they are loop-local values and only the root is stored."""

    members: list[int]

    @property
    def root(self) -> int:
        return self.members[-1]


def fuse(groups: Sequence[Group], stored: Collection[int]) -> tuple[list[Cluster], dict[int, int]]:
    """The clusters of ``groups`` (ids in dependency order) and ``{group id: cluster id}``.

    A group joins the cluster of its readers when it is not in ``stored`` (read otherwise than by
    groups: by statements, dense products, outputs), every reader reads its member ``r`` for member
    ``r`` of the same size, and all its readers are in one cluster. Such a cluster has one exit, its
    root, so computing it in one loop keeps every dependency."""
    readers: dict[int, set[int]] = defaultdict(set)
    outside = set(stored)
    for h, grp in enumerate(groups):
        for slot in grp.slots:
            if slot.array is not None and slot.array[0] == "group":
                g = slot.array[1]
                if slot.offset == 0 and slot.stride == 1 and groups[g].size == grp.size:
                    readers[g].add(h)
                else:
                    outside.add(g)
    cluster_of: dict[int, int] = {}
    clusters: list[Cluster] = []
    for g in reversed(range(len(groups))):
        joined = {cluster_of[h] for h in readers.get(g, ())}
        if g not in outside and len(joined) == 1:
            c = joined.pop()
            clusters[c].members.insert(0, g)
        else:
            c = len(clusters)
            clusters.append(Cluster([g]))
        cluster_of[g] = c
    for c in clusters:
        c.members.sort()
    return clusters, cluster_of


@dataclass
class Chain:
    """A left fold ``acc = op(acc, array[offset + stride·r])`` (``side``: the operand the accumulator
    is) over ``nodes``: ``nodes[0]`` reads the ``start`` value, each next node the one before; only
    the last one is read elsewhere."""

    op: str
    params: tuple
    side: int
    start: object
    array: Hashable
    offset: int
    stride: int
    nodes: list[Node]


def find_chains(order: Sequence[Node], where: Callable[[Node], tuple[Hashable, int] | None],
                readers: Mapping[int, int], excluded: Collection[int], run_min: int = RUN_MIN) -> list[Chain]:
    """Left folds among the scalar nodes of ``order`` (not in ``excluded``): binary nodes of one
    operation whose one operand is the previous node of the fold (read by nothing else, ``readers``
    counts every read) and whose other operand lies in one array at strided positions."""
    link: dict[int, tuple[Node, int]] = {}  # previous node -> (next node, side of the accumulator)
    for n in order:
        if n.idx in excluded or len(n.args) != 2 or not _candidate(n):
            continue
        for side in (0, 1):
            prev, other = n.args[side], n.args[1 - side]
            if (isinstance(prev, Node) and prev.idx not in excluded and prev.op == n.op and prev.params == n.params
                    and readers.get(prev.idx, 0) == 1 and where(prev) is None and where(other) is not None):
                link[prev.idx] = (n, side)
                break
    heads = set(link) - {nxt.idx for nxt, _ in link.values()}
    chains = []
    nodes_by = {n.idx: n for n in order}
    for h in sorted(heads):
        run, side, cur = [], None, nodes_by[h]
        while cur.idx in link:
            nxt, s = link[cur.idx]
            if side is not None and s != side:
                break
            side = s
            run.append(nxt)
            cur = nxt
        # split into pieces whose other operands are strided in one array
        i = 0
        while i < len(run):
            first = where(run[i].args[1 - side])
            j = i + 1
            stride = None
            while j < len(run):
                w = where(run[j].args[1 - side])
                if w[0] != first[0]:
                    break
                step = w[1] - where(run[j - 1].args[1 - side])[1]
                if stride is None:
                    stride = step
                elif step != stride:
                    break
                j += 1
            if j - i >= run_min:
                start = run[i].args[side]
                chains.append(Chain(run[i].op, run[i].params, side, start, first[0], first[1], stride or 0, run[i:j]))
            i = j
    return chains
