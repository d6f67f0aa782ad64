"""Compile traced tensor functions into straight-line C++ (the machinery of the fast path).

:mod:`~torchvm.codegen.expr` (scalar programs with folding and CSE), :mod:`~torchvm.codegen.lower`
(aten FX graphs to scalar programs), :mod:`~torchvm.codegen.ad` (forward and reverse mode on
scalar programs), :mod:`~torchvm.codegen.cpp` (C++ emission, compilation, disk cache).
"""
