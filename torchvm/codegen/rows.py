"""Compile a row-wise tensor function into a C++ kernel that maps a batch of rows.

``f`` takes tensors of one row each, shaped ``(1, n_i)``, and returns tensors ``(1, m_j)``; the
tensors it closes over (a model's buffers) are folded into the program as constants.
:func:`compile_rows` traces it once, and the :class:`RowKernel` it returns evaluates it on any
batch ``(..., n_i)`` of float64 CPU rows, in SIMD lanes and OpenMP threads. Forward evaluation
only (no autograd).
"""

from __future__ import annotations

import ctypes
import math
from collections.abc import Callable, Sequence

import numpy as np
import torch
from torch import Tensor

from .cpp import LANES, build, emit, prelude
from .expr import Program
from .lower import lower

__all__ = ["RowKernel", "compile_rows"]

_TEMPLATE = r"""
static void row({args_in}, {args_out}) {{
{body}
}}
extern "C" void tvm_rows(int64_t B, const double* const* ins, double* const* outs, int threads) {{
  const int64_t nblk = (B + LANES - 1) / LANES;
  static const int NI[] = {{ {ni} }}, NO[] = {{ {no} }};
  #pragma omp parallel for num_threads(threads) schedule(static)
  for (int64_t blk = 0; blk < nblk; blk++) {{
    const int64_t b0 = blk * LANES;
{decl}
    for (int a = 0; a < {n_in}; a++) {{
      V* dst = in_ptr[a];
      for (int j = 0; j < NI[a]; j++)
        for (int l = 0; l < LANES; l++) {{ int64_t b = b0 + l < B ? b0 + l : B - 1; dst[j][l] = ins[a][b * NI[a] + j]; }}
    }}
    row({call_in}, {call_out});
    for (int a = 0; a < {n_out}; a++)
      for (int j = 0; j < NO[a]; j++)
        for (int l = 0; l < LANES && b0 + l < B; l++) outs[a][(b0 + l) * NO[a] + j] = out_ptr[a][j][l];
  }}
}}
"""


class RowKernel:
    """A compiled row-wise function (see the module docstring); call it with ``(..., n_i)``
    tensors (any batch shape, the same for every input) to get ``(..., m_j)`` tensors."""

    def __init__(self, lib: ctypes.CDLL, sizes_in: list[int], shapes_out: list[tuple[int, ...]], operations: int):
        self.lib, self.sizes_in, self.shapes_out, self.operations = lib, sizes_in, shapes_out, operations

    def __call__(self, *inputs: Tensor) -> Tensor | tuple[Tensor, ...]:
        if len(inputs) != len(self.sizes_in):
            raise ValueError(f"expected {len(self.sizes_in)} inputs, got {len(inputs)}")
        batch = inputs[0].shape[:-1]
        for i, (x, n) in enumerate(zip(inputs, self.sizes_in)):
            if x.shape[:-1] != batch or x.shape[-1] != n:
                raise ValueError(f"input {i} must have shape {(*batch, n)}, got {tuple(x.shape)}")
        B = math.prod(batch)
        rows = [x.detach().to(torch.float64).reshape(B, -1).contiguous() for x in inputs]
        outs = [torch.empty(B, math.prod(s), dtype=torch.float64) for s in self.shapes_out]
        ins_p = (ctypes.c_void_p * len(rows))(*[r.data_ptr() for r in rows])
        outs_p = (ctypes.c_void_p * len(outs))(*[o.data_ptr() for o in outs])
        self.lib.tvm_rows(ctypes.c_int64(B), ins_p, outs_p, ctypes.c_int(torch.get_num_threads()))
        result = tuple(o.reshape(*batch, *s) for o, s in zip(outs, self.shapes_out))
        return result[0] if len(result) == 1 else result


def compile_rows(fn: Callable[..., Tensor | tuple[Tensor, ...]], sizes: Sequence[int], what: str = "a function") -> RowKernel:
    """Trace ``fn`` on rows of ``sizes`` (one ``(1, n)`` float64 input each) and compile it."""
    from torch.fx.experimental.proxy_tensor import make_fx

    example = [torch.zeros(1, n, dtype=torch.float64) for n in sizes]
    gm = make_fx(lambda *rows: fn(*rows), tracing_mode="fake", _allow_non_fake_inputs=True)(*example)
    program = Program()
    inputs = [np.array([[program.input((a, j)) for j in range(n)]], dtype=object) for a, n in enumerate(sizes)]
    out = lower(gm, inputs, program)
    out = list(out) if isinstance(out, (tuple, list)) else [out]
    arrays = [np.asarray(o) for o in out]
    shapes = [a.shape[1:] for a in arrays]
    outputs = [(f"o{k}[{j}]", v) for k, a in enumerate(arrays) for j, v in enumerate(a.ravel())]
    names = {(a, j): f"i{a}[{j}]" for a, n in enumerate(sizes) for j in range(n)}
    body = emit(outputs, names)
    n_in, n_out = len(sizes), len(arrays)
    out_sizes = [max(math.prod(s), 1) for s in shapes]
    decl = "\n".join([f"    V in{a}[{max(n, 1)}];" for a, n in enumerate(sizes)] + [f"    V out{k}[{m}];" for k, m in enumerate(out_sizes)]
                     + [f"    V* in_ptr[] = {{ {', '.join(f'in{a}' for a in range(n_in))} }};",
                        f"    V* out_ptr[] = {{ {', '.join(f'out{k}' for k in range(n_out))} }};"])
    source = prelude() + _TEMPLATE.format(
        args_in=", ".join(f"const V* i{a}" for a in range(n_in)), args_out=", ".join(f"V* o{k}" for k in range(n_out)),
        body="\n".join(body), ni=", ".join(str(n) for n in sizes), no=", ".join(str(math.prod(s)) for s in shapes),
        decl=decl, n_in=n_in, n_out=n_out, call_in=", ".join(f"in{a}" for a in range(n_in)),
        call_out=", ".join(f"out{k}" for k in range(n_out)))
    lib = build(source, f"torchvm: compiling {what} ({len(program)} scalar operations) — once; cached")
    return RowKernel(lib, list(sizes), [tuple(s) for s in shapes], len(program))
