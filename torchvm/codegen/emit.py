"""C++ for scalar programs: a small structured writer and the translation of a program into the
body of a C++ function over the SIMD vector type ``V`` (one scenario per lane).

:class:`Source` holds lines with indentation (``with src.block("for (...)"):``), so the
hand-written parts of a kernel stay real C++ files (``prelude.h``, the drivers) and only the
generated functions are written here. :func:`write_function` writes one function: each node of
the program becomes one ``const V``/``const M`` statement whose right-hand side is its entry of
the op table (:data:`~torchvm.codegen.ops.OPS`); a dense ``gemm`` becomes a loop over its
operands (read in place when they are an input array or a constant table); runs of outputs that
copy a ``gemm`` result become loops too.

The values that the program's folding assumed finite (the operands of products with zero that
additions absorbed) are checked: the function writes, for each lane, whether all of them were
finite, into the mask its caller passes. Checks are thinned (:func:`_checked`): a value the
function does not otherwise compute is covered by its operands where the operations in between
keep finite values finite, and a value whose finiteness follows from a checked one is not checked.
"""

from __future__ import annotations

import contextlib
from collections import defaultdict
from collections.abc import Hashable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .expr import Node, Program, topological
from .loops import Chain, Cluster, Group, find_chains, find_groups, fuse
from .ops import OPS, VMATH, literal

__all__ = ["Source", "Output", "Deferral", "literal", "write_function", "head", "head99"]

PRELUDE = Path(__file__).with_name("prelude.h")
#: Runs of this many consecutive outputs of one dense product are written as a loop.
_LOOP_MIN = 8
#: Columns of a dense product computed together, one register accumulator each.
_BLOCK = 8


class Source:
    """C++ source text under construction: lines with indentation."""

    def __init__(self):
        self._lines: list[str] = []
        self._depth = 0

    def line(self, text: str = "") -> None:
        self._lines.append("  " * self._depth + text if text else "")

    @contextlib.contextmanager
    def block(self, head: str, tail: str = "") -> Iterator[None]:
        """``head {`` ... ``}tail`` with the lines inside indented."""
        self.line(head + " {")
        self._depth += 1
        try:
            yield
        finally:
            self._depth -= 1
            self.line("}" + tail)

    def verbatim(self, text: str) -> None:
        """Hand-written C++ (a file's contents), as it is."""
        self._lines.extend(text.rstrip("\n").split("\n"))

    def text(self) -> str:
        return "\n".join(self._lines) + "\n"


def head(lanes: int, mvec_prefix: str | None, programs: Sequence[Program] = ()) -> Source:
    """The start of a kernel source: the vector types (``prelude.h``), the vector math functions
    and the helpers of every operation of the op table (unused ones cost nothing)."""
    src = Source()
    src.line(f"#define TVM_LANES {lanes}")
    if mvec_prefix:
        src.line(f"#define TVM_MVEC_PREFIX {mvec_prefix}")
    src.verbatim(PRELUDE.read_text())
    for f in VMATH:
        src.line("TVM_VMATH_TANH" if f == "tanh" else f"TVM_VMATH({f})")
    seen = set()
    for op in OPS.values():
        for part in op.helper.split("\n") if op.helper else []:
            if part not in seen:
                seen.add(part)
                src.line(part)
    return src


#: The plain C99 counterpart of ``prelude.h``: one ``double`` per value, ``int`` 0 / 1 masks.
PRELUDE99 = """#include <math.h>
#include <stdint.h>
#include <string.h>

typedef double V; /* one value */
typedef int M;    /* a condition: 1 true, 0 false */
#define C(x) ((double)(x))
#define MTRUE 1
#define MFALSE 0
static inline double v_sqrt(double x) { return sqrt(x); }"""


def head99() -> Source:
    """The start of a plain C99 source (the exported controller step): scalar types and the C99
    helpers of every operation of the op table (``helper99``, else ``helper``)."""
    src = Source()
    src.verbatim(PRELUDE99)
    for f in VMATH:
        src.line(f"static inline double v_{f}(double x) {{ return {f}(x); }}")
    seen = set()
    for op in OPS.values():
        helper = op.helper99 if op.helper99 is not None else op.helper
        for part in helper.split("\n") if helper else []:
            if part not in seen:
                seen.add(part)
                src.line(part)
    return src


@dataclass(frozen=True)
class Output:
    """``array[index] = value`` (or ``+=`` when ``accumulate``; a zero is then skipped)."""

    array: str
    index: int
    value: object
    accumulate: bool = False


def _strided(positions: Sequence[int], rows: int, cols: int) -> tuple[int, int, int] | None:
    """``(base, row stride, col stride)`` if ``positions`` (row-major (rows, cols)) are
    ``base + i·s0 + l·s1``, else ``None``."""
    base = positions[0]
    s1 = positions[1] - base if cols > 1 else 0
    s0 = positions[cols] - base if rows > 1 else 0
    for i in range(rows):
        for l in range(cols):
            if positions[i * cols + l] != base + i * s0 + l * s1:
                return None
    return base, s0, s1


def _at(offset: int, stride: int, var: str = "r") -> str:
    """``offset + stride·var`` as C."""
    term = "" if stride == 0 else var if stride == 1 else f"{stride} * {var}"
    if not term:
        return str(offset)
    return term if offset == 0 else f"{offset} + {term}"


class _Writer:
    """The statements of one function (see :func:`write_function`)."""

    def __init__(self, src: Source, arrays: Mapping[str, str], scalars: Mapping[object, str], prefix: str,
                 uniform: Mapping[str, str], c99: bool, located: Mapping[int, tuple[str, int]]):
        self.src, self.arrays, self.scalars, self.prefix, self.uniform = src, arrays, scalars, prefix, uniform
        self.c99, self.located = c99, located
        self.names: dict[int, str] = {}
        self.workspace = 0
        self._free: list[tuple[int, int]] = []  # released workspace blocks (offset, size)
        self.fused: dict[int, tuple[str, int]] = {}  # outer products adding into an output array
        self.array_names: dict[Hashable, str] = {}
        self.member: dict[int, tuple[int, int]] = {}
        self.blocks: dict[Hashable, tuple[int, int]] = {}  # the workspace block (offset, size) of an array

    # ------------------------------------------------------------------ workspace and names
    def _alloc(self, size: int) -> int:
        for i, (off, n) in enumerate(self._free):
            if n >= size:
                self._free[i : i + 1] = [(off + size, n - size)] if n > size else []
                return off
        off = self.workspace
        self.workspace += size
        return off

    def _release(self, off: int, size: int) -> None:
        self._free.append((off, size))
        self._free.sort()
        merged: list[tuple[int, int]] = []
        for o, n in self._free:
            if merged and merged[-1][0] + merged[-1][1] == o:
                merged[-1] = (merged[-1][0], merged[-1][1] + n)
            else:
                merged.append((o, n))
        self._free = merged

    @staticmethod
    def _scratch(off: int, kind: str = "v") -> str:
        return f"((M*)(ws + {off}))" if kind == "m" else f"(ws + {off})"

    def ref(self, a) -> str:
        if not isinstance(a, Node):
            return literal(a)
        name = self.names.get(a.idx)
        if name is None and a.op == "elem":  # an output of a dense product, in its array
            return f"{self.array(('gemm', a.args[0].idx))}[{a.params[0]}]"
        return name

    def _input_ref(self, name) -> str:
        if name in self.scalars:
            return self.scalars[name]
        kind, i = name
        return f"{self.arrays[kind]}[{i}]"

    def position(self, n: Node) -> tuple[Hashable, int] | None:
        """Where a value that is not computed here lies: ``(array key, index)``, or ``None``."""
        if n.idx in self.located:
            kind, i = self.located[n.idx]
            return ("in", kind), i
        if n.op == "in" and n.params[0] not in self.scalars and isinstance(n.params[0], tuple):
            kind, i = n.params[0]
            return (("in", kind), i) if kind in self.arrays else None
        if n.op == "elem" and n.args[0].idx not in self.fused:
            return ("gemm", n.args[0].idx), n.params[0]
        return None

    def where(self, n) -> tuple[Hashable, int] | None:
        """Where a value lies in an array (an input, a dense product, a group), if it does."""
        if not isinstance(n, Node):
            return None
        found = self.member.get(n.idx)
        return (("group", found[0]), found[1]) if found is not None else self.position(n)

    def array(self, key: Hashable) -> str:
        if key[0] == "in":
            return self.arrays[key[1]]
        return self.array_names[key]

    # ------------------------------------------------------------------------- statements
    def leaf(self, n: Node) -> None:
        if n.idx in self.located:
            kind, i = self.located[n.idx]
            self.names[n.idx] = f"{self.arrays[kind]}[{i}]"
        elif n.op == "in":
            self.names[n.idx] = self._input_ref(n.params[0])

    def node(self, n: Node) -> None:
        op = OPS[n.op]
        if op.statement is not None:
            op.statement(self, n)
            return
        name = f"{self.prefix}{n.idx}"
        self.names[n.idx] = name
        kind = "M" if n.kind == "m" else "V"
        c = op.c99 if self.c99 and op.c99 is not None else op.c
        self.src.line(f"const {kind} {name} = {c([self.ref(a) for a in n.args], n.params)};")

    def _slot(self, g: Group, gid: int, j: int, local: Mapping[int, str]) -> str:
        """The C++ reading operand ``j`` of member ``r`` of group ``gid`` (``local``: the loop-local
        values of the groups fused into the same loop)."""
        slot = g.slots[j]
        if slot.array is not None:
            if slot.array[0] == "group" and slot.array[1] in local:
                return local[slot.array[1]]
            return f"{self.array(slot.array)}[{_at(slot.offset, slot.stride)}]"
        if slot.table is not None:
            table = f"{self.prefix}g{gid}_{j}"
            if isinstance(slot.table[0], bool):
                self.src.line(f"static const int {table}[{g.size}] = {{ {', '.join(str(int(c)) for c in slot.table)} }};")
                return f"({table}[r] ? MTRUE : MFALSE)"
            self.src.line(f"static const double {table}[{g.size}] = {{ {', '.join(repr(float(c)) for c in slot.table)} }};")
            return f"C({table}[r])"
        return self.ref(slot.value)

    def _expr(self, op_name: str, operands: list[str], params: tuple) -> str:
        op = OPS[op_name]
        c = op.c99 if self.c99 and op.c99 is not None else op.c
        return c(operands, params)

    def cluster(self, cluster: Cluster, groups: Sequence[Group]) -> None:
        """One loop computing the groups of a cluster: the root's members into its workspace array,
        the others as loop-local values."""
        root = groups[cluster.root]
        off = self._alloc(root.size)
        array = self._scratch(off, root.kind)
        self.array_names[("group", cluster.root)] = array
        self.blocks[("group", cluster.root)] = (off, root.size)
        local = {g: f"{self.prefix}l{g}" for g in cluster.members[:-1]}
        operands = {g: [self._slot(groups[g], g, j, local) for j in range(len(groups[g].slots))] for g in cluster.members}
        if len(cluster.members) == 1:
            self.src.line(f"for (int r = 0; r < {root.size}; r++) {array}[r] = {self._expr(root.op, operands[cluster.root], root.params)};")
        else:
            with self.src.block(f"for (int r = 0; r < {root.size}; r++)"):
                for g in cluster.members[:-1]:
                    grp = groups[g]
                    kind = "M" if grp.kind == "m" else "V"
                    self.src.line(f"const {kind} {local[g]} = {self._expr(grp.op, operands[g], grp.params)};")
                self.src.line(f"{array}[r] = {self._expr(root.op, operands[cluster.root], root.params)};")
        for r, m in enumerate(root.members):
            self.names[m.idx] = f"{array}[{r}]"

    def chain(self, chain: Chain) -> None:
        """A fold as a loop over its array operands; the last value gets a name."""
        last = chain.nodes[-1]
        kind = "M" if last.kind == "m" else "V"
        acc = f"{self.prefix}a{last.idx}"
        other = f"{self.array(chain.array)}[{_at(chain.offset, chain.stride)}]"
        operands = [acc, other] if chain.side == 0 else [other, acc]
        self.src.line(f"{kind} {acc} = {self.ref(chain.start)};")
        self.src.line(f"for (int r = 0; r < {len(chain.nodes)}; r++) {acc} = {self._expr(chain.op, operands, chain.params)};")
        name = f"{self.prefix}{last.idx}"
        self.src.line(f"const {kind} {name} = {acc};")
        self.names[last.idx] = name

    def _operand(self, entries: Sequence, rows: int, cols: int, label: str):
        """How a loop reads a (rows, cols) operand: ``(f, u, name, copy)`` with ``f(i, l) -> C++`` for
        loop variables named i, l, ``u`` the same from the uniform copy ``name`` of an input array
        (``None, None`` where there is none), and ``copy`` the workspace block of a copied operand."""
        if not any(isinstance(e, Node) for e in entries):
            table = f"{label}_c"
            values = ", ".join(repr(float(e)) for e in entries)
            self.src.line(f"static const double {table}[{len(entries)}] = {{ {values} }};")
            return (lambda i, l: f"C({table}[{i} * {cols} + {l}])"), None, None, None
        found = [self.where(e) for e in entries]
        if all(f is not None and f[0] == found[0][0] for f in found):
            strides = _strided([f[1] for f in found], rows, cols)
            if strides is not None:
                key, (base, s0, s1) = found[0][0], strides
                array = self.array(key)
                uniform = self.uniform.get(key[1]) if key[0] == "in" else None
                at = lambda i, l: f"{base} + {i} * {s0} + {l} * {s1}"  # noqa: E731
                return ((lambda i, l: f"{array}[{at(i, l)}]"),
                        (None if uniform is None else lambda i, l: f"C({uniform}[{at(i, l)}])"), uniform, None)
        off = self._alloc(len(entries))
        array = self._scratch(off)
        for r, e in enumerate(entries):
            self.src.line(f"{array}[{r}] = {self.ref(e)};")
        return (lambda i, l: f"{array}[{i} * {cols} + {l}]"), None, None, (off, len(entries))

    def gemm(self, n: Node) -> str:
        """A dense product (:meth:`_gemm_loops`). An outer product (k = 1) that only feeds an
        accumulating output adds into it. An operand read from an input array with a uniform copy
        (the parameters, when every scenario of the block has the same) is read from that copy when
        there is one: one double per entry instead of one per lane, so a weight matrix stays in the
        L1 cache."""
        m, k, nn = n.params
        label = f"{self.prefix}{n.idx}"
        self.src.line(f"// dense product ({m} x {k}) @ ({k} x {nn})")
        a, ua, na, ca = self._operand(n.args[: m * k], m, k, label + "a")
        b, ub, nb, cb = self._operand(n.args[m * k :], k, nn, label + "b")
        if n.idx in self.fused:
            array, offset = self.fused[n.idx]
            out = f"({array} + {offset})"
        else:
            off = self._alloc(m * nn)
            out = self._scratch(off)
            self.array_names[("gemm", n.idx)] = out
            self.blocks[("gemm", n.idx)] = (off, m * nn)
        variants = [(a, b)]
        if ua is not None or ub is not None:
            variants.insert(0, (ua or a, ub or b))
            uniform = " && ".join(sorted({x for x in (na, nb) if x is not None}))
        for v, (fa, fb) in enumerate(variants):
            head = "" if len(variants) == 1 else (f"if ({uniform})" if v == 0 else "else")
            with (self.src.block(head) if head else contextlib.nullcontext()):
                self._gemm_loops(fa, fb, m, k, nn, out, n.idx in self.fused)
        for copy in (ca, cb):
            if copy is not None:
                self._release(*copy)
        return out

    def _gemm_loops(self, a, b, m: int, k: int, nn: int, out: str, accumulate: bool) -> None:
        """``out[i, j] (+)= Σ_l a[i, l] b[l, j]``, each sum in the order of l; the columns in
        blocks of ``_BLOCK`` accumulators held in registers (independent chains of adds)."""
        src, w = self.src, _BLOCK
        assign = "+=" if accumulate else "="
        with src.block(f"for (int i = 0; i < {m}; i++)"):
            if nn >= w:
                with src.block(f"for (int j = 0; j + {w} <= {nn}; j += {w})"):
                    src.line(f"const V a0 = {a('i', '0')};")
                    src.line("V " + ", ".join(f"c{r} = a0 * {b('0', f'(j + {r})')}" for r in range(w)) + ";")
                    if k > 1:
                        with src.block(f"for (int l = 1; l < {k}; l++)"):
                            src.line(f"const V al = {a('i', 'l')};")
                            for r in range(w):
                                src.line(f"c{r} += al * {b('l', f'(j + {r})')};")
                    for r in range(w):
                        src.line(f"{out}[i * {nn} + j + {r}] {assign} c{r};")
            if nn % w:
                with src.block(f"for (int j = {nn - nn % w}; j < {nn}; j++)"):
                    src.line(f"V c = {a('i', '0')} * {b('0', 'j')};")
                    if k > 1:
                        src.line(f"for (int l = 1; l < {k}; l++) c += {a('i', 'l')} * {b('l', 'j')};")
                    src.line(f"{out}[i * {nn} + j] {assign} c;")

    def _located(self, v) -> tuple[str, int] | None:
        """``(C array, index)`` a value is read from, if it lies in an array."""
        w = self.where(v)
        return None if w is None else (self.array(w[0]), w[1])

    def outputs(self, outputs: Sequence[Output]) -> None:
        i = 0
        while i < len(outputs):
            o = outputs[i]
            run = 1
            source = self._located(o.value)
            if source is not None:
                while i + run < len(outputs):
                    nxt = outputs[i + run]
                    if (nxt.array, nxt.index, nxt.accumulate) != (o.array, o.index + run, o.accumulate) or \
                            self._located(nxt.value) != (source[0], source[1] + run):
                        break
                    run += 1
            if run >= _LOOP_MIN:
                assign = "+=" if o.accumulate else "="
                self.src.line(f"for (int r = 0; r < {run}; r++) {o.array}[{o.index} + r] {assign} {source[0]}[{_at(source[1], 1)}];")
            else:
                for o in outputs[i : i + run]:
                    if o.accumulate:
                        if isinstance(o.value, Node) or o.value != 0.0:
                            self.src.line(f"{o.array}[{o.index}] += {self.ref(o.value)};")
                    else:
                        self.src.line(f"{o.array}[{o.index}] = {self.ref(o.value)};")
            i += run

    def checks(self, checks: Sequence[Node], finite: str) -> None:
        """``finite = every value of checks finite``, as one sum: ``x − x`` is 0 for a finite ``x`` and
        NaN otherwise, so the sum of them is 0 exactly when all are finite (two operations a value; runs
        of an array as loops)."""
        if not checks:
            self.src.line(f"{finite} = MTRUE;")
            return
        self.src.line("V chk = C(0.0);")
        runs: dict[str, list[int]] = {}
        scalar = []
        for c in checks:
            at = self._located(c)
            if at is None:
                scalar.append(self.ref(c))
            else:
                runs.setdefault(at[0], []).append(at[1])
        for array, idx in runs.items():
            idx = sorted(set(idx))
            start = 0
            for j in range(1, len(idx) + 1):
                if j == len(idx) or idx[j] != idx[j - 1] + 1:
                    lo, hi = idx[start], idx[j - 1] + 1
                    if hi - lo >= _LOOP_MIN:
                        self.src.line(f"for (int r = {lo}; r < {hi}; r++) chk += {array}[r] - {array}[r];")
                    else:
                        scalar += [f"{array}[{r}]" for r in range(lo, hi)]
                    start = j
        for r in range(0, len(scalar), 8):
            self.src.line("chk += " + " + ".join(f"({x} - {x})" for x in scalar[r : r + 8]) + ";")
        self.src.line(f"{finite} = (chk == C(0.0));")


def _checked(needed: Sequence[Node], computed: set[int]) -> list[Node]:
    """The values to test for finiteness so that every one of ``needed`` is known finite (barring
    overflow), given the values ``computed`` anyway.

    A needed value that is not computed anyway is covered by its computed ancestors where the
    operations in between map finite operands to finite results (``closed`` in the op table);
    only the others are computed for the test. Among the tests, a value whose finiteness follows
    from another's (the operations in between ``propagate`` non-finite operands) is dropped."""
    wanted: dict[int, Node] = {}
    for node in needed:
        stack = [node]
        while stack:
            x = stack.pop()
            if x.idx in wanted:
                continue
            if x.idx in computed or x.op == "in" or not OPS[x.op].closed:
                wanted[x.idx] = x  # test it (computing it if need be)
                continue
            wanted[x.idx] = None  # covered by its operands
            stack.extend(a for a in x.args if isinstance(a, Node) and a.kind != "m")
    implied: set[int] = set()
    checks = []
    for node in sorted((n for n in wanted.values() if n is not None and n.kind == "v"), key=lambda n: -n.idx):
        if node.idx in implied:
            continue
        checks.append(node)
        stack = [node]
        while stack:
            x = stack.pop()
            if x.idx in implied:
                continue
            implied.add(x.idx)
            op = OPS[x.op]
            stack.extend(a for i, a in enumerate(x.args) if isinstance(a, Node) and a.kind == "v" and op.propagates_from(i))
    return checks


def write_function(src: Source, signature: str, outputs: Sequence[Output], arrays: Mapping[str, str],
                   scalars: Mapping[object, str] | None = None, finite: str | None = None, prefix: str = "t",
                   uniform: Mapping[str, str] | None = None, c99: bool = False,
                   located: Mapping[int, tuple[str, int]] | None = None, assumed: Sequence[Node] | None = None,
                   defer: Deferral | None = None, units: list[Source] | None = None) -> int:
    """Write ``static void <signature> { ... }`` computing ``outputs``; returns the workspace
    (``V ws[]``, a parameter of the signature) it needs, in vectors.

    Inputs ``(kind, i)`` of the program are read as ``arrays[kind][i]``; ``scalars`` maps whole
    input names to C++ expressions; ``located`` maps nodes computed elsewhere (before the time loop,
    :mod:`torchvm.codegen.hoist`) to ``(kind, i)``, read as ``arrays[kind][i]`` (the program is not
    walked through them). With ``finite`` (a C++ mask lvalue), the values the program assumed finite
    (``assumed``: the values to be checked; default: every assumption of the program) are checked
    into it (see the module docstring). ``uniform`` maps input kinds to a ``const double*`` that,
    where not null, holds the one value all lanes share (dense products read it then). ``c99``:
    write plain C99 on ``double`` (after :func:`head99`) instead, as one function. ``defer``: the
    outer products accumulating into its targets are deferred (:class:`Deferral`, filled in).
    ``units``: a long function's parts are written each into a new :class:`Source` appended to it
    (functions with external, hidden linkage, for other translation units compiled in parallel),
    and only their declarations and the calling function into ``src``."""
    scalars = dict(scalars or {})
    located = dict(located or {})
    values = [o.value for o in outputs]
    program = next((v.program for v in values if isinstance(v, Node)), None)
    if assumed is None:
        assumed = program.finite_sources(list(program.assumed.values())) if (finite and program is not None) else []
    stop = set(located)
    checks = _checked(list(assumed), {n.idx for n in topological(values, stop)}) if (finite and assumed) else []
    writer = _Writer(src, arrays, scalars, prefix, dict(uniform or {}), c99, located)
    order = topological(values + checks, stop)
    outputs = _fuse_outer_products(writer, outputs, order, defer)
    by_idx = {n.idx: n for n in order}
    values = [o.value for o in outputs]  # without the outer products fused or deferred
    order = topological(values + checks + [by_idx[g] for g in writer.fused], stop)
    plan = _Plan(writer, order, [v for v in values + checks if isinstance(v, Node)], c99)
    name, params = signature.split("(", 1)
    params = params.rsplit(")", 1)[0]

    def body(p: int) -> None:
        plan.emit(p)
        if p == len(plan.parts) - 1:
            if finite:
                writer.checks(checks, finite)
            writer.outputs(outputs)

    if len(plan.parts) == 1:
        with src.block(f"static void {signature}"):
            body(0)
    else:
        args = ", ".join(q.strip().split()[-1].lstrip("*") for q in params.split(","))
        head = f"{name}_p{{}}({params})"
        for p in range(len(plan.parts)):
            if units is None:
                with src.block(f"static __attribute__((noinline)) void {head.format(p)}"):
                    body(p)
                continue
            unit = Source()  # a part of its own, for another translation unit
            writer.src = unit
            with unit.block(f'__attribute__((noinline, visibility("hidden"))) void {head.format(p)}'):
                body(p)
            writer.src = src
            units.append(unit)
            src.line(f"void {head.format(p)};")
        with src.block(f"static void {signature}"):
            for p in range(len(plan.parts)):
                src.line(f"{name}_p{p}({args});")
    return writer.workspace


#: The statements of one part of a long function (a loop counts as a few): the parts are separate
#: functions, so the compiler's register allocation stays near linear in the length of the program
#: (the learned laparoscopy loop: 14 s of g++ in one piece, 7 s in parts of 4 000); the values read by
#: a later part pass through the workspace, which costs run time (the laparoscopy adjoint: about 10 %
#: in parts of 4 000, 3 % in parts of 8 000).
PART = 6000


class _Plan:
    """What one function computes, as *units* in an order that respects every dependency: scalar
    statements and dense products ``("n", node index)``, loops of fused groups ``("c", cluster)``
    (:func:`~torchvm.codegen.loops.fuse`) and folds ``("r", chain)``; split into parts of about
    :data:`PART` statements; with the workspace block of each array released after its last reader,
    and the scalars read by a later part carried through the workspace."""

    def __init__(self, writer: _Writer, order: Sequence[Node], results: Sequence[Node], c99: bool):
        self.writer = w = writer
        self.nodes = {n.idx: n for n in order}
        for n in order:
            w.leaf(n)
        self.groups, w.member = find_groups(order, w.position)
        readers: dict[int, int] = defaultdict(int)
        for n in order:
            if n.idx not in w.located:
                for a in n.args:
                    if isinstance(a, Node):
                        readers[a.idx] += 1
        for v in results:
            readers[v.idx] += 1
        computed_elsewhere = {n.idx for n in order if n.op in ("in", "elem", "gemm") or n.idx in w.located}
        self.chains = find_chains(order, w.where, readers, set(w.member) | computed_elsewhere)
        self.chain_of = {n.idx: c for c, ch in enumerate(self.chains) for n in ch.nodes}
        stored = {w.member[v.idx][0] for v in results if v.idx in w.member}
        for n in order:
            if n.idx not in w.member and n.idx not in w.located:
                stored |= {w.member[a.idx][0] for a in n.args if isinstance(a, Node) and a.idx in w.member}
        self.clusters, self.cluster_of = fuse(self.groups, stored)
        units = self._order(order)
        self.parts = [units] if c99 else self._split(units, results)
        self.index = {u: (p, i) for p, us in enumerate(self.parts) for i, u in enumerate(us)}
        self._lifetimes(results)

    def _split(self, units: list[tuple[str, int]], results: Sequence[Node]) -> list[list[tuple[str, int]]]:
        """Parts of about :data:`PART` statements, each cut where the fewest scalars are live across it
        (within a window of ±40 % of a part): they are what passes through the workspace."""
        cost = [1 if u[0] == "n" and self.nodes[u[1]].op != "gemm" else 10 if u[0] == "n" else
                2 + len(self.clusters[u[1]].members) if u[0] == "c" else 2 for u in units]
        if sum(cost) < 1.4 * PART:
            return [units]
        at = {u: i for i, u in enumerate(units)}
        last = list(range(len(units)))  # the last unit reading each unit's scalar
        for i, u in enumerate(units):
            for a in self.reads(u):
                d = self.unit(a)
                if d is not None and d != u and (d[0] != "n" or self.nodes[d[1]].op != "gemm"):
                    last[at[d]] = max(last[at[d]], i)
        for v in results:
            d = self.unit(v)
            if d is not None:
                last[at[d]] = len(units)
        delta = [0] * (len(units) + 2)
        for i, l in enumerate(last):
            if l > i:
                delta[i + 1] += 1
                delta[l + 1] -= 1
        live, running = [], 0  # live[c]: scalars defined before unit c and read from it on
        for c in range(len(units) + 1):
            running += delta[c]
            live.append(running)
        cuts, start = [], 0
        prefix = [0]
        for c in cost:
            prefix.append(prefix[-1] + c)
        while prefix[-1] - prefix[start] > 1.4 * PART:
            lo = next(c for c in range(start + 1, len(units)) if prefix[c] - prefix[start] >= 0.6 * PART)
            window = [c for c in range(lo, len(units)) if prefix[c] - prefix[start] <= 1.4 * PART] or [lo]
            cut = min(window, key=lambda c: (live[c], c))
            cuts.append(cut)
            start = cut
        bounds = [0] + cuts + [len(units)]
        return [units[a:b] for a, b in zip(bounds, bounds[1:])]

    def unit(self, a) -> tuple[str, int] | None:
        """The unit that computes the value ``a`` (``None``: an input, a constant, a located value)."""
        if not isinstance(a, Node) or a.idx in self.writer.located or a.op == "in":
            return None
        if a.op == "elem":
            return ("n", a.args[0].idx)
        if a.idx in self.writer.member:
            return ("c", self.cluster_of[self.writer.member[a.idx][0]])
        if a.idx in self.chain_of:
            return ("r", self.chain_of[a.idx])
        return ("n", a.idx)

    def members(self, u: tuple[str, int]) -> list[Node]:
        if u[0] == "c":
            return [m for g in self.clusters[u[1]].members for m in self.groups[g].members]
        if u[0] == "r":
            return self.chains[u[1]].nodes
        return [self.nodes[u[1]]]

    def reads(self, u: tuple[str, int]) -> list[Node]:
        """The values unit ``u`` reads that other units compute or that lie in arrays."""
        return [a for m in self.members(u) for a in m.args if isinstance(a, Node)]

    def _order(self, order: Sequence[Node]) -> list[tuple[str, int]]:
        """A depth-first walk over the units that follows the program's own order."""
        done: set = set()
        out: list[tuple[str, int]] = []
        for n in order:
            start = self.unit(n)
            if start is None or start in done:
                continue
            stack = [(start, False)]
            while stack:
                u, ready = stack.pop()
                if u in done:
                    continue
                if ready:
                    done.add(u)
                    out.append(u)
                    continue
                stack.append((u, True))
                stack.extend((d, False) for a in self.reads(u) for d in (self.unit(a),) if d is not None and d != u and d not in done)
        return out

    def _lifetimes(self, results: Sequence[Node]) -> None:
        w = self.writer
        self.carried: dict[int, str] = {}
        last: dict[tuple, tuple[int, int]] = {}

        def use(a: Node, at: tuple[int, int]) -> None:
            if a.idx in w.located or a.op == "in":
                return
            if a.op == "elem":
                key = ("gemm", a.args[0].idx)
            elif a.idx in w.member:
                key = ("group", w.member[a.idx][0])
            else:
                if self.index[self.unit(a)][0] < at[0]:
                    self.carried[a.idx] = ""
                return
            if last.get(key, (-1, -1)) < at:
                last[key] = at

        for u, at in self.index.items():
            for a in self.reads(u):
                if self.unit(a) != u:
                    use(a, at)
        end = (len(self.parts) - 1, len(self.parts[-1]))
        for v in results:
            use(v, end)
        for idx in list(self.carried):
            self.carried[idx] = f"ws[{w._alloc(1)}]" if self.nodes[idx].kind == "v" else f"((M*)ws)[{w._alloc(1)}]"
        self.releases: dict[tuple[int, int], list[tuple]] = defaultdict(list)
        for key, at in last.items():
            self.releases[at].append(key)

    def emit(self, p: int) -> None:
        w = self.writer
        if p > 0:  # values of earlier parts come through the workspace
            for idx, slot in self.carried.items():
                if self.index[self.unit(self.nodes[idx])][0] < p:
                    w.names[idx] = slot
        for i, u in enumerate(self.parts[p]):
            if u[0] == "c":
                w.cluster(self.clusters[u[1]], self.groups)
            elif u[0] == "r":
                w.chain(self.chains[u[1]])
            else:
                w.node(self.nodes[u[1]])
            for m in ([self.chains[u[1]].nodes[-1]] if u[0] == "r" else [self.nodes[u[1]]] if u[0] == "n" else []):
                if m.idx in self.carried:
                    w.src.line(f"{self.carried[m.idx]} = {w.names[m.idx]};")
            for key in self.releases.get((p, i), ()):
                if key in w.blocks:
                    w._release(*w.blocks.pop(key))


@dataclass
class Deferral:
    """Weight gradients as reductions (see :func:`write_function`): the outer products ``x δᵀ`` that
    accumulate into the arrays ``targets`` are not formed at each call; the function writes their
    factors into its slot of the array ``array`` instead, and the caller sums a chunk of slots at
    once (``Σ_c x_c δ_cᵀ``, a blocked product). ``products`` lists ``(target, offset, m, n, slot
    offset)``: ``target[offset + i n + j] += Σ_c slot_c[slot offset + i] · slot_c[slot offset + m + j]``;
    ``size``: the vectors of one slot."""

    array: str
    targets: tuple[str, ...]
    products: list[tuple[str, int, int, int, int]] = field(default_factory=list)
    size: int = 0


def _outer_leaves(v, r: int) -> list | None:
    """The outer products whose output ``r`` the sum ``v`` adds up (each ``elem(g, r)`` of a ``k = 1``
    product, through additions only), in order; ``None`` if ``v`` is not such a sum."""
    if not isinstance(v, Node):
        return None
    if v.op == "elem":
        g = v.args[0]
        return [g] if g.params[1] == 1 and v.params[0] == r else None
    if v.op == "add":
        left, right = (_outer_leaves(a, r) for a in v.args)
        return None if left is None or right is None else left + right
    return None


def _tree(v) -> list[Node]:
    return [v] + ([x for a in v.args for x in _tree(a)] if v.op == "add" else [])


def _fuse_outer_products(writer: _Writer, outputs: Sequence[Output], order: Sequence[Node],
                         defer: Deferral | None = None) -> list[Output]:
    """Outputs ``array[o + r] += elem(g, r)`` covering the whole of an outer product ``g`` (k = 1)
    that nothing else reads: the product adds into the array itself (no scratch copy). With
    ``defer``, such blocks of its target arrays, and blocks whose every entry is a sum of outer
    products' entries, are deferred: their factors are written into the slot instead. The rest."""
    readers: dict[int, set[int]] = defaultdict(set)
    for n in order:
        for a in n.args:
            if isinstance(a, Node):
                readers[a.idx].add(n.idx)
    out, extra, i = [], [], 0
    while i < len(outputs):
        o = outputs[i]
        leaves = _outer_leaves(o.value, 0) if o.accumulate else None
        deferrable = defer is not None and o.array in defer.targets
        if leaves and (deferrable or len(leaves) == 1):
            shape = leaves[0].params
            size = shape[0] * shape[2]
            run = outputs[i : i + size]
            trees = [_tree(r.value) for r in run] if len(run) == size else []
            ok = bool(trees) and all(g.params == shape for g in leaves) and len({g.idx for g in leaves}) == len(leaves) and all(
                r.accumulate and r.array == o.array and r.index == o.index + j and _outer_leaves(r.value, j) == leaves
                for j, r in enumerate(run))
            if ok:
                inside = {x.idx for t in trees for x in t} | {g.idx for g in leaves}
                roots = {t[0].idx for t in trees}
                ok = all(readers[x] <= inside for x in inside if x not in roots) and all(not readers[x] for x in roots)
            if ok and deferrable:
                m, _, n = shape
                for g in leaves:
                    base = defer.size
                    defer.size += m + n
                    defer.products.append((o.array, o.index, m, n, base))
                    extra += [Output(defer.array, base + q, a) for q, a in enumerate(g.args)]
                i += size
                continue
            if ok:
                writer.fused[leaves[0].idx] = (o.array, o.index)
                i += size
                continue
        out.append(o)
        i += 1
    return out + extra
