"""Compile a row-wise tensor function into a C++ kernel that maps a batch of rows.

``f`` takes tensors of one row each, shaped ``(1, n_i)``, and returns tensors ``(1, m_j)``; the
tensors it closes over (a model's buffers) are folded into the program as constants.
:func:`compile_rows` traces it once, and the :class:`RowKernel` it returns evaluates it on any
batch ``(..., n_i)`` of CPU rows, in float64 (a ``bool`` output as 1.0 / 0.0), in SIMD lanes and
OpenMP threads. Forward
evaluation only (no autograd). Rows where a value that the compiled program assumed finite was not
(:mod:`torchvm.codegen.expr`) are evaluated again with ``f`` itself, so the results are those of
``f`` in every case.

:func:`compile_rows` raises :class:`~torchvm.codegen.expr.Unsupported` (``f`` cannot be traced
into a scalar program) or :class:`~torchvm.codegen.build.BuildError` (no kernel can be built
here); the callers then run ``f`` itself.
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .build import build, target
from .emit import Output, Source, head, write_function
from .expr import Program
from .lower import lower

__all__ = ["RowKernel", "RowTrace", "compile_rows", "trace_rows", "MAX_OPERATIONS"]

DRIVER = Path(__file__).with_name("rows.cpp")
#: Largest row program compiled (scalar operations); larger functions are left to PyTorch.
MAX_OPERATIONS = 200_000


class RowKernel:
    """A compiled row-wise function (see the module docstring); call it with ``(..., n_i)``
    tensors (any batch shape, the same for every input) to get ``(..., m_j)`` float64 tensors.

    Attributes:
        sizes_in, shapes_out: the row sizes of the inputs, the row shapes of the outputs.
        entry: the C function ``tvm_rows(B, inputs, outputs, valid, threads)``, for callers that
            keep their own buffers (``valid``: one ``int8`` per row, 0 where ``fn`` must be used).
        trace: the :class:`RowTrace` it was generated from (the exported controller step prints
            the same one as C99).
    """

    def __init__(self, lib: ctypes.CDLL, sizes_in: list[int], shapes_out: list[tuple[int, ...]], fn: Callable,
                 trace: "RowTrace | None" = None):
        self.entry, self.sizes_in, self.shapes_out, self.fn, self.trace = lib.tvm_rows, sizes_in, shapes_out, fn, trace

    def __call__(self, *inputs: Tensor) -> Tensor | tuple[Tensor, ...]:
        if len(inputs) != len(self.sizes_in):
            raise ValueError(f"expected {len(self.sizes_in)} inputs, got {len(inputs)}")
        batch = inputs[0].shape[:-1]
        for i, (x, n) in enumerate(zip(inputs, self.sizes_in)):
            if x.device.type != "cpu":
                raise ValueError(f"input {i} is on {x.device}: a compiled kernel takes CPU tensors")
            if x.shape[:-1] != batch or x.shape[-1] != n:
                raise ValueError(f"input {i} must have shape {(*batch, n)}, got {tuple(x.shape)}")
        B = math.prod(batch)
        rows = [x.detach().to(torch.float64).reshape(B, n).contiguous() for x, n in zip(inputs, self.sizes_in)]
        outs = [torch.empty(B, math.prod(s), dtype=torch.float64) for s in self.shapes_out]
        if B == 0:  # an empty batch: empty outputs, nothing to run
            result = tuple(o.reshape(*batch, *s) for o, s in zip(outs, self.shapes_out))
            return result[0] if len(result) == 1 else result
        valid = torch.empty(B, dtype=torch.int8)
        ins_p = (ctypes.c_void_p * len(rows))(*[r.data_ptr() for r in rows])
        outs_p = (ctypes.c_void_p * len(outs))(*[o.data_ptr() for o in outs])
        self.entry(ctypes.c_int64(B), ins_p, outs_p, ctypes.c_void_p(valid.data_ptr()), ctypes.c_int(torch.get_num_threads()))
        redo = (valid == 0).nonzero().flatten()
        if len(redo):
            with torch.no_grad():
                again = self.fn(*(r[redo] for r in rows))
            again = again if isinstance(again, (tuple, list)) else (again,)
            for o, a in zip(outs, again):
                o[redo] = a.reshape(len(redo), -1).to(o)
        result = tuple(o.reshape(*batch, *s) for o, s in zip(outs, self.shapes_out))
        return result[0] if len(result) == 1 else result


@dataclass(frozen=True)
class RowTrace:
    """A row-wise function traced into one scalar program: the values of its outputs
    (``outputs[k][j]``: entry j of output k), the input row sizes and the output row shapes."""

    program: Program
    outputs: list[list]
    sizes_in: list[int]
    shapes_out: list[tuple[int, ...]]

    def writes(self, array: str = "out") -> list[Output]:
        """``array[k][j] = value`` for every output entry (a ``bool`` as 1.0 / 0.0)."""
        def as_value(v):
            return self.program.apply("to_value", v) if isinstance(v, bool) or getattr(v, "kind", "v") == "m" else v

        return [Output(f"{array}[{k}]", j, as_value(v)) for k, values in enumerate(self.outputs) for j, v in enumerate(values)]


def trace_rows(fn: Callable[..., Tensor | tuple[Tensor, ...]], sizes: Sequence[int]) -> RowTrace:
    """Trace ``fn`` on rows of ``sizes`` (one ``(1, n)`` float64 input each) into a scalar program;
    input entry j of input a is ``program.input((a, j))``."""
    from torch.fx.experimental.proxy_tensor import make_fx

    example = [torch.zeros(1, n, dtype=torch.float64) for n in sizes]
    gm = make_fx(lambda *rows: fn(*rows), tracing_mode="fake", _allow_non_fake_inputs=True)(*example)
    program = Program(limit=MAX_OPERATIONS)
    inputs = [np.array([[program.input((a, j)) for j in range(n)]], dtype=object) for a, n in enumerate(sizes)]
    out = lower(gm, inputs, program)
    out = list(out) if isinstance(out, (tuple, list)) else [out]
    arrays = [np.asarray(o) for o in out]
    return RowTrace(program, [list(a.ravel()) for a in arrays], list(sizes), [tuple(a.shape[1:]) for a in arrays])


def compile_rows(fn: Callable[..., Tensor | tuple[Tensor, ...]], sizes: Sequence[int], what: str = "a function",
                 vector_math: bool = True) -> RowKernel:
    """Trace ``fn`` on rows of ``sizes`` (one ``(1, n)`` float64 input each) and compile it.
    ``vector_math=False``: libm's scalar functions in every lane instead of libmvec's (the exported
    C99 step's, so that both give the same bits)."""
    tgt = target()
    trace = trace_rows(fn, sizes)
    program, shapes = trace.program, trace.shapes_out
    outputs = trace.writes()
    src = head(tgt.lanes, tgt.mvec_prefix if vector_math else None)
    sizes_out = [math.prod(s) for s in shapes]
    src.line(f"constexpr int NIN = {len(sizes)}, NOUT = {len(shapes)};")
    src.line(f"static const int NI[NIN] = {{ {', '.join(map(str, sizes))} }};")
    src.line(f"static const int NO[NOUT] = {{ {', '.join(map(str, sizes_out))} }};")
    src.line(f"constexpr int NI_TOTAL = {sum(sizes)}, NO_TOTAL = {sum(sizes_out)};")
    function = Source()  # written apart: its workspace size goes before it
    workspace = write_function(function, "row(V* const* in, V* const* out, M* fin, V* ws)", outputs,
                               {a: f"in[{a}]" for a in range(len(sizes))}, finite="*fin")
    src.line(f"constexpr int WS = {workspace};")
    src.verbatim(function.text())
    src.verbatim(DRIVER.read_text())
    lib = build(src.text(), f"compiling {what} ({program.operations} scalar operations) — once; cached")
    return RowKernel(lib, list(sizes), shapes, fn, trace)
