"""C++ code for scalar programs, and building it into a shared library (cached on disk).

:func:`emit` writes a program's nodes as straight-line C++ over a SIMD vector type ``V`` of
:data:`LANES` doubles (GCC vector extensions): each lane is one scenario, so a block of
:data:`LANES` scenarios runs through the same instructions. Conditions are integer masks ``M``.

:func:`build` compiles a source with ``g++`` into ``<cache>/<sha256>.so`` (the hash covers the
source, the compiler version, the flags and this CPU's instruction-set flags — ``-march=native``
code must not be loaded on another CPU through a shared home folder — so a cached library is
always the one the source describes for this machine) and loads it with :mod:`ctypes`. The cache
folder is ``$TORCHVM_CACHE`` or ``~/.cache/torchvm``; a compile writes to a temporary file and
renames it, so concurrent processes never see a half-written library.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import os
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

from .expr import Node, topological

__all__ = ["LANES", "prelude", "emit", "build", "cache_dir", "CompileError"]


@functools.lru_cache(maxsize=None)
def _cpu_flags() -> frozenset[str]:
    """The instruction-set flags of this CPU (``/proc/cpuinfo``; empty where there is none)."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


#: Scenarios per SIMD block (doubles per vector register of this CPU).
LANES = 8 if "avx512f" in _cpu_flags() else 4 if "avx2" in _cpu_flags() else 2

CXX = os.environ.get("CXX", "g++")
FLAGS = ("-O2", "-march=native", "-fopenmp", "-std=c++17", "-shared", "-fPIC", "-fno-math-errno")


class CompileError(RuntimeError):
    """The C++ compiler failed (the message holds the end of its output)."""


#: libmvec (glibc's vector math library, ≤ 4 ulp) has these functions for LANES doubles.
_MVEC_FUNCTIONS = ("sin", "cos", "tan", "exp", "log", "tanh", "sinh", "cosh", "log1p", "expm1", "atan", "asin", "acos")
_MVEC_PREFIX = {8: "_ZGVeN8v_", 4: "_ZGVdN4v_", 2: "_ZGVbN2v_"}


@functools.lru_cache(maxsize=None)
def _libmvec() -> bool:
    """Whether glibc's libmvec is installed (it provides the SIMD ``sin``, ``exp``, ...)."""
    return any(Path(d, "libmvec.so").exists() for d in ("/lib/x86_64-linux-gnu", "/usr/lib/x86_64-linux-gnu", "/usr/lib64", "/lib64"))


PRELUDE = r"""
#include <cmath>
#include <cstdint>
#include <cstring>
#include <omp.h>
#define LANES {lanes}
typedef double V __attribute__((vector_size(LANES * 8)));
typedef long long M __attribute__((vector_size(LANES * 8)));
#define C(x) ((V){{}} + (x))
#define MTRUE ((M){{}} - 1)
#define MFALSE ((M){{}})
#define MAP1(name, f) static inline V name(V x) {{ V r; for (int i = 0; i < LANES; i++) r[i] = f(x[i]); return r; }}
MAP1(v_sqrt, __builtin_sqrt)
static inline V v_abs(V x) {{ return x < 0 ? -x : x; }}
static inline V v_max(V a, V b) {{ return a < b ? b : a; }}
static inline V v_min(V a, V b) {{ return b < a ? b : a; }}
static inline V v_pow(V a, double e) {{ V r; for (int i = 0; i < LANES; i++) r[i] = std::pow(a[i], e); return r; }}
{math}
"""


def prelude() -> str:
    """The common head of every generated source: vector types and the vector math functions
    (libmvec's SIMD versions where glibc has them, per-lane ``<cmath>`` calls otherwise)."""
    if _libmvec():
        prefix = _MVEC_PREFIX[LANES]
        math_lines = [f'extern "C" V {prefix}{f}(V);\nstatic inline V v_{f}(V x) {{ return {prefix}{f}(x); }}'
                      for f in _MVEC_FUNCTIONS]
    else:
        math_lines = [f"MAP1(v_{f}, std::{f})" for f in _MVEC_FUNCTIONS]
    return PRELUDE.format(lanes=LANES, math="\n".join(math_lines))


_FUNC = {name: f"v_{name}" for name in ("sin", "cos", "tan", "exp", "log", "sqrt", "tanh", "sinh", "cosh", "log1p",
                                       "expm1", "abs", "atan", "asin", "acos")}
_FUNC["nsqrt"] = "v_sqrt"
_BINARY = {"add": "+", "sub": "-", "mul": "*", "div": "/"}


def _literal(c) -> str:
    if isinstance(c, bool):
        return "MTRUE" if c else "MFALSE"
    c = float(c)
    if math.isnan(c):
        return "C(NAN)"
    if math.isinf(c):
        return "C(INFINITY)" if c > 0 else "C(-INFINITY)"
    return f"C({c!r})"


def emit(outputs: Sequence[tuple[str, object]], inputs: Mapping[object, str], prefix: str = "t") -> list[str]:
    """Statements computing ``outputs`` from the program's input nodes, which ``inputs`` maps (by
    input name) to C++ expressions of type ``V``.

    ``outputs`` are ``(C++ lvalue, value)`` pairs: ``lvalue = value;``, or ``lvalue += value;``
    when the lvalue starts with ``"+="`` (an output that accumulates; a zero is then skipped)."""
    lines, names = [], {}

    def ref(a) -> str:
        return names[a.idx] if isinstance(a, Node) else _literal(a)

    for n in topological([v for _, v in outputs]):
        op, a = n.op, n.args
        if op == "in":
            names[n.idx] = f"({inputs[a[0]]})"
            continue
        if op in _BINARY:
            rhs = f"{ref(a[0])} {_BINARY[op]} {ref(a[1])}"
        elif op == "neg":
            rhs = f"-{ref(a[0])}"
        elif op in _FUNC:
            rhs = f"{_FUNC[op]}({ref(a[0])})"
        elif op == "pow":
            rhs = f"v_pow({ref(a[0])}, {float(a[1])!r})"
        elif op in ("max", "min"):
            rhs = f"v_{op}({ref(a[0])}, {ref(a[1])})"
        elif op in ("lt", "le", "eq"):
            rhs = f"({ref(a[0])} {dict(lt='<', le='<=', eq='==')[op]} {ref(a[1])})"
        elif op in ("and", "or"):
            rhs = f"({ref(a[0])} {'&' if op == 'and' else '|'} {ref(a[1])})"
        elif op == "not":
            rhs = f"(~{ref(a[0])})"
        elif op == "where":
            c, x, y = a
            if isinstance(x, Node) and x.is_condition or isinstance(x, bool):
                rhs = f"(({ref(c)} & {ref(x)}) | (~{ref(c)} & {ref(y)}))"
            else:
                rhs = f"({ref(c)} ? {ref(x)} : {ref(y)})"
        else:
            raise NotImplementedError(op)
        name = f"{prefix}{len(names)}"
        names[n.idx] = name
        kind = "M" if n.is_condition or (op == "where" and (isinstance(a[1], bool) or isinstance(a[1], Node) and a[1].is_condition)) else "V"
        lines.append(f"  const {kind} {name} = {rhs};")
    for lvalue, v in outputs:
        if lvalue.startswith("+="):
            if isinstance(v, Node) or v != 0:
                lines.append(f"  {lvalue[2:]} += {ref(v)};")
        else:
            lines.append(f"  {lvalue} = {ref(v)};")
    return lines


def cache_dir() -> Path:
    """The kernel cache folder (``$TORCHVM_CACHE`` or ``~/.cache/torchvm``)."""
    return Path(os.environ.get("TORCHVM_CACHE", Path.home() / ".cache" / "torchvm")) / "kernels"


@functools.lru_cache(maxsize=None)
def _compiler_id() -> str:
    try:
        return subprocess.run([CXX, "--version"], capture_output=True, text=True, check=True).stdout.splitlines()[0]
    except (OSError, subprocess.CalledProcessError) as exc:
        raise CompileError(f"no working C++ compiler {CXX!r} ({exc}); the fast path needs g++") from None


_LOADED: dict[str, ctypes.CDLL] = {}


def library_path(source: str) -> Path:
    parts = [source, _compiler_id(), " ".join(FLAGS), str(_libmvec()), " ".join(sorted(_cpu_flags()))]
    key = hashlib.sha256("\n".join(parts).encode()).hexdigest()[:32]
    return cache_dir() / f"{key}.so"


def build(source: str, announce: str | None = None) -> ctypes.CDLL:
    """The loaded library of ``source``, compiled on a cache miss (then ``announce``, if given,
    is printed as one line to stderr before compiling)."""
    path = library_path(source)
    lib = _LOADED.get(str(path))
    if lib is not None:
        return lib
    if not path.exists():
        if announce:
            print(announce, file=sys.stderr, flush=True)
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(dir=path.parent) as tmp:
            src, out = Path(tmp) / "kernel.cpp", Path(tmp) / "kernel.so"
            src.write_text(source)
            libs = ["-lmvec"] if _libmvec() else []
            p = subprocess.run([CXX, *FLAGS, "-o", str(out), str(src), *libs], capture_output=True, text=True)
            if p.returncode != 0:
                raise CompileError(f"{CXX} failed on a generated kernel:\n{p.stderr[-3000:]}")
            os.replace(out, path)
    lib = _LOADED[str(path)] = ctypes.CDLL(str(path))
    return lib


def clear_cache() -> None:
    """Remove every cached kernel (the folder of :func:`cache_dir`)."""
    shutil.rmtree(cache_dir(), ignore_errors=True)
    _LOADED.clear()
