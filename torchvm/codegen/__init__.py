"""Compile traced tensor functions into C++ (the machinery of the fast path).

:mod:`~torchvm.codegen.ops` (the table of scalar operations: folding, derivatives, C++),
:mod:`~torchvm.codegen.expr` (typed scalar programs with folding and CSE),
:mod:`~torchvm.codegen.lower` (aten FX graphs to scalar programs), :mod:`~torchvm.codegen.ad`
(forward and reverse mode on scalar programs), :mod:`~torchvm.codegen.emit` (C++ for programs),
:mod:`~torchvm.codegen.build` (compiler probe, private cache, locking, loading) and
:mod:`~torchvm.codegen.rows` (row-wise kernels).
"""
