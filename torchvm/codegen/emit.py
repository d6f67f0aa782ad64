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
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

from .expr import Node, Program, affine, topological
from .ops import OPS, VMATH, literal

__all__ = ["Source", "Output", "literal", "write_function", "head", "head99"]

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
        src.line(f"TVM_VMATH({f})")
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


class _Writer:
    """The statements of one function (see :func:`write_function`)."""

    def __init__(self, src: Source, arrays: Mapping[str, str], scalars: Mapping[object, str], prefix: str,
                 uniform: Mapping[str, str], c99: bool = False):
        self.src, self.arrays, self.scalars, self.prefix, self.uniform = src, arrays, scalars, prefix, uniform
        self.c99 = c99
        self.names: dict[int, str] = {}
        self.workspace = 0
        self.fused: dict[int, tuple[str, int]] = {}  # outer products adding into an output array

    def ref(self, a) -> str:
        return self.names[a.idx] if isinstance(a, Node) else literal(a)

    def _scratch(self, name: str, size: int) -> str:
        self.src.line(f"V* const {name} = ws + {self.workspace};")
        self.workspace += size
        return name

    def _input_ref(self, name) -> str:
        if name in self.scalars:
            return self.scalars[name]
        kind, i = name
        return f"{self.arrays[kind]}[{i}]"

    def node(self, n: Node) -> None:
        if n.op == "in":
            self.names[n.idx] = self._input_ref(n.params[0])
            return
        if n.op == "elem":
            self.names[n.idx] = f"{self.names[n.args[0].idx]}[{n.params[0]}]"
            return
        op = OPS[n.op]
        if op.statement is not None:
            self.names[n.idx] = op.statement(self, n)
            return
        name = f"{self.prefix}{n.idx}"
        self.names[n.idx] = name
        kind = "M" if n.kind == "m" else "V"
        c = op.c99 if self.c99 and op.c99 is not None else op.c
        self.src.line(f"const {kind} {name} = {c([self.ref(a) for a in n.args], n.params)};")

    def _operand(self, entries: Sequence, rows: int, cols: int, label: str):
        """How a loop reads a (rows, cols) operand: ``(f, u, name)`` with ``f(i, l) -> C++`` for loop
        variables named i, l, and ``u`` the same from the uniform copy ``name`` of an input array
        (``None, None`` where there is none)."""
        if not any(isinstance(e, Node) for e in entries):
            table = f"{label}_c"
            values = ", ".join(repr(float(e)) for e in entries)
            self.src.line(f"static const double {table}[{len(entries)}] = {{ {values} }};")
            return (lambda i, l: f"C({table}[{i} * {cols} + {l}])"), None, None
        strides = affine(entries, rows, cols)
        if strides is not None and strides[0] in self.arrays:
            kind, base, s0, s1 = strides
            array, uniform = self.arrays[kind], self.uniform.get(kind)
            at = lambda i, l: f"{base} + {i} * {s0} + {l} * {s1}"  # noqa: E731
            return (lambda i, l: f"{array}[{at(i, l)}]"), (None if uniform is None else lambda i, l: f"C({uniform}[{at(i, l)}])"), uniform
        array = self._scratch(f"{label}_m", len(entries))
        for r, e in enumerate(entries):
            self.src.line(f"{array}[{r}] = {self.ref(e)};")
        return (lambda i, l: f"{array}[{i} * {cols} + {l}]"), None, None

    def _array_of(self, n: Node) -> tuple[str, int] | None:
        """``(C array, index)`` a value reads from, if it reads one in place."""
        if n.op == "in" and n.params[0] not in self.scalars:
            kind, i = n.params[0]
            return self.arrays[kind], i
        if n.op == "elem":
            return self.names[n.args[0].idx], n.params[0]
        return None

    def gemm(self, n: Node) -> str:
        """A dense product (:meth:`_gemm_loops`). An outer product (k = 1) that only feeds an
        accumulating output adds into it. An
        operand read from an input array with a uniform copy (the parameters, when every scenario
        of the block has the same) is read from that copy when there is one: one double per entry
        instead of one per lane, so a weight matrix stays in the L1 cache."""
        m, k, nn = n.params
        label = f"{self.prefix}{n.idx}"
        self.src.line(f"// dense product ({m} x {k}) @ ({k} x {nn})")
        a, ua, na = self._operand(n.args[: m * k], m, k, label + "a")
        b, ub, nb = self._operand(n.args[m * k :], k, nn, label + "b")
        if n.idx in self.fused:
            array, offset = self.fused[n.idx]
            out = f"({array} + {offset})"
        else:
            out = self._scratch(label, m * nn)
        variants = [(a, b)]
        if ua is not None or ub is not None:
            variants.insert(0, (ua or a, ub or b))
            uniform = " && ".join(sorted({x for x in (na, nb) if x is not None}))
        for v, (fa, fb) in enumerate(variants):
            head = "" if len(variants) == 1 else (f"if ({uniform})" if v == 0 else "else")
            with (self.src.block(head) if head else contextlib.nullcontext()):
                self._gemm_loops(fa, fb, m, k, nn, out, n.idx in self.fused)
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

    def outputs(self, outputs: Sequence[Output]) -> None:
        i = 0
        while i < len(outputs):
            o = outputs[i]
            run = 1
            source = self._array_of(o.value) if isinstance(o.value, Node) and o.value.op == "elem" else None
            if source is not None:
                while i + run < len(outputs):
                    nxt = outputs[i + run]
                    s = self._array_of(nxt.value) if isinstance(nxt.value, Node) and nxt.value.op == "elem" else None
                    if (nxt.array, nxt.index, nxt.accumulate) != (o.array, o.index + run, o.accumulate) or s != (source[0], source[1] + run):
                        break
                    run += 1
            if run >= _LOOP_MIN:
                assign = "+=" if o.accumulate else "="
                self.src.line(f"for (int r = 0; r < {run}; r++) {o.array}[{o.index} + r] {assign} {source[0]}[{source[1]} + r];")
            else:
                for o in outputs[i : i + run]:
                    if o.accumulate:
                        if isinstance(o.value, Node) or o.value != 0.0:
                            self.src.line(f"{o.array}[{o.index}] += {self.ref(o.value)};")
                    else:
                        self.src.line(f"{o.array}[{o.index}] = {self.ref(o.value)};")
            i += run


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
                   uniform: Mapping[str, str] | None = None, c99: bool = False) -> int:
    """Write ``static void <signature> { ... }`` computing ``outputs``; returns the workspace
    (``V ws[]``, a parameter of the signature when used) it needs, in vectors.

    Inputs ``(kind, i)`` of the program are read as ``arrays[kind][i]``; ``scalars`` maps whole
    input names to C++ expressions. With ``finite`` (a C++ mask lvalue), the values the program
    assumed finite are checked into it (see the module docstring). ``uniform`` maps input kinds to
    a ``const double*`` that, where not null, holds the one value all lanes share (dense products
    read it then). ``c99``: write plain C99 on ``double`` (after :func:`head99`) instead."""
    scalars = dict(scalars or {})
    values = [o.value for o in outputs]
    program = next((v.program for v in values if isinstance(v, Node)), None)
    assumed = [s for z in program.assumed.values() for s in program.finite_sources(z)] if (finite and program is not None) else []
    checks = _checked(assumed, {n.idx for n in topological(values)}) if assumed else []
    writer = _Writer(src, arrays, scalars, prefix, dict(uniform or {}), c99)
    order = topological(values + checks)
    outputs = _fuse_outer_products(writer, outputs, order)
    with src.block(f"static void {signature}"):
        for n in order:
            writer.node(n)
        if finite:
            tests = [f"(({writer.ref(c)} - {writer.ref(c)}) == C(0.0))" for c in checks]
            src.line(f"{finite} = {' & '.join(tests) if tests else 'MTRUE'};")
        writer.outputs(outputs)
    return writer.workspace


def _fuse_outer_products(writer: _Writer, outputs: Sequence[Output], order: Sequence[Node]) -> list[Output]:
    """Outputs ``array[o + r] += elem(g, r)`` covering the whole of an outer product ``g`` (k = 1)
    that nothing else reads: the product adds into the array itself (no scratch copy); the rest."""
    used = {a.idx for n in order if n.op != "elem" for a in n.args if isinstance(a, Node)}
    used |= {n.args[0].idx for n in order if n.op == "elem" and n.idx in used}
    out, i = [], 0
    while i < len(outputs):
        o = outputs[i]
        v = o.value
        if (o.accumulate and isinstance(v, Node) and v.op == "elem" and v.params[0] == 0 and v.args[0].params[1] == 1
                and v.args[0].idx not in used):
            g = v.args[0]
            size = g.params[0] * g.params[2]
            run = outputs[i : i + size]
            if len(run) == size and all(r.accumulate and r.array == o.array and r.index == o.index + j and isinstance(r.value, Node)
                                        and r.value.op == "elem" and r.value.args[0] is g and r.value.params[0] == j
                                        for j, r in enumerate(run)):
                writer.fused[g.idx] = (o.array, o.index)
                i += size
                continue
        out.append(o)
        i += 1
    return out

