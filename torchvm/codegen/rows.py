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
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .build import build, target
from .emit import Output, Source, head, write_function
from .expr import Program
from .lower import lower

__all__ = ["RowKernel", "compile_rows", "MAX_OPERATIONS"]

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
    """

    def __init__(self, lib: ctypes.CDLL, sizes_in: list[int], shapes_out: list[tuple[int, ...]], fn: Callable):
        self.entry, self.sizes_in, self.shapes_out, self.fn = lib.tvm_rows, sizes_in, shapes_out, fn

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
        rows = [x.detach().to(torch.float64).reshape(B, -1).contiguous() for x in inputs]
        outs = [torch.empty(B, math.prod(s), dtype=torch.float64) for s in self.shapes_out]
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


def compile_rows(fn: Callable[..., Tensor | tuple[Tensor, ...]], sizes: Sequence[int], what: str = "a function") -> RowKernel:
    """Trace ``fn`` on rows of ``sizes`` (one ``(1, n)`` float64 input each) and compile it."""
    from torch.fx.experimental.proxy_tensor import make_fx

    tgt = target()
    example = [torch.zeros(1, n, dtype=torch.float64) for n in sizes]
    gm = make_fx(lambda *rows: fn(*rows), tracing_mode="fake", _allow_non_fake_inputs=True)(*example)
    program = Program(limit=MAX_OPERATIONS)
    inputs = [np.array([[program.input((a, j)) for j in range(n)]], dtype=object) for a, n in enumerate(sizes)]
    out = lower(gm, inputs, program)
    out = list(out) if isinstance(out, (tuple, list)) else [out]
    arrays = [np.asarray(o) for o in out]
    shapes = [tuple(a.shape[1:]) for a in arrays]
    def as_value(v):  # a bool output comes back as 1.0 / 0.0
        return program.apply("to_value", v) if isinstance(v, bool) or getattr(v, "kind", "v") == "m" else v

    outputs = [Output(f"out[{k}]", j, as_value(v)) for k, a in enumerate(arrays) for j, v in enumerate(a.ravel())]
    src = head(tgt.lanes, tgt.mvec_prefix)
    sizes_out = [math.prod(s) for s in shapes]
    src.line(f"constexpr int NIN = {len(sizes)}, NOUT = {len(arrays)};")
    src.line(f"static const int NI[NIN] = {{ {', '.join(map(str, sizes))} }};")
    src.line(f"static const int NO[NOUT] = {{ {', '.join(map(str, sizes_out))} }};")
    src.line(f"constexpr int NI_TOTAL = {sum(sizes)}, NO_TOTAL = {sum(sizes_out)};")
    function = Source()  # written apart: its workspace size goes before it
    workspace = write_function(function, "row(V* const* in, V* const* out, M* fin, V* ws)", outputs,
                               {a: f"in[{a}]" for a in range(len(sizes))}, finite="*fin")
    src.line(f"constexpr int WS = {workspace};")
    src.verbatim(function.text())
    src.verbatim(DRIVER.read_text())
    lib = build(src.text(), f"compiling {what} ({len(program)} scalar operations) — once; cached")
    return RowKernel(lib, list(sizes), shapes, fn)
