"""Algorithmic differentiation of scalar programs (:mod:`torchvm.codegen.expr`).

:func:`vjp` (reverse mode) and :func:`jvp` (forward mode) build the derivative as new nodes of the
same program, so it folds and shares subexpressions with the primal. Each operation's rule is its
entry in :data:`~torchvm.codegen.ops.OPS` (PyTorch's autograd formula for it); contributions to
one value are summed as autograd sums them. Derivatives are built with every fold exact
(:meth:`~torchvm.codegen.expr.Program.exactly`), so they need no run-time assumption of their own.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence

from .expr import Node, Program, topological
from .ops import OPS

__all__ = ["vjp", "jvp"]


def _accumulate(p: Program, table: dict, node, contribution) -> None:
    if contribution is None or not isinstance(node, Node) or node.kind != "v":
        return
    old = table.get(node.idx)
    table[node.idx] = contribution if old is None else p.apply("add", old, contribution)


def vjp(outputs: Sequence, cotangents: Sequence, wrt: Sequence[Node], program: Program,
        stop: Collection[int] = ()) -> list:
    """``[Σ_k cotangents[k] · ∂outputs[k]/∂w for w in wrt]`` (reverse mode); ``0.0`` where a ``w``
    does not reach the outputs.

    ``outputs`` and ``cotangents`` are values (nodes or constants) of ``program``; ``wrt`` are
    input nodes, or nodes of ``stop``: the nodes whose index is in ``stop`` are leaves (their
    cotangent is not propagated to their operands: e.g. values computed once, before the time loop,
    :mod:`torchvm.codegen.hoist`)."""
    p = program
    adjoint: dict[int, object] = {}
    arrays: dict[int, list] = {}  # the cotangents of a gemm's outputs
    with p.exactly():
        for out, seed in zip(outputs, cotangents):
            _accumulate(p, adjoint, out, seed)
        for node in reversed(topological(list(outputs), stop)):
            if node.idx in stop:
                continue
            if node.op == "elem":
                g = adjoint.get(node.idx)
                if g is not None:
                    (gemm,) = node.args
                    m, _, n = gemm.params
                    slot = arrays.setdefault(gemm.idx, [0.0] * (m * n))
                    slot[node.params[0]] = g
                continue
            g = arrays.get(node.idx) if node.op == "gemm" else adjoint.get(node.idx)
            if g is None or node.op == "in" or node.kind == "m":
                continue
            rule = OPS[node.op].vjp
            if rule is None:
                raise NotImplementedError(f"no derivative rule for {node.op!r}")
            for arg, contribution in zip(node.args, rule(p, node, g)):
                _accumulate(p, adjoint, arg, contribution)
    return [adjoint.get(w.idx, 0.0) for w in wrt]


def jvp(outputs: Sequence, tangents: Mapping[int, object], program: Program) -> list:
    """``[Σ_w ∂out/∂w · tangents[w.idx] for out in outputs]`` (forward mode); ``tangents`` maps
    input node indices to their tangent values (absent inputs have tangent 0)."""
    p = program
    tangent: dict[int, object] = dict(tangents)
    with p.exactly():
        for node in topological(list(outputs)):
            if node.op == "in" or node.kind == "m" or node.idx in tangent:
                continue
            if node.op == "elem":
                t = tangent.get(node.args[0].idx)
                if t is not None:
                    tangent[node.idx] = t[node.params[0]]
                continue
            ts = [tangent.get(a.idx) if isinstance(a, Node) and a.kind == "v" else None for a in node.args]
            if all(t is None for t in ts):
                continue
            rule = OPS[node.op].jvp
            if rule is None:
                raise NotImplementedError(f"no derivative rule for {node.op!r}")
            t = rule(p, node, ts)
            if t is not None:
                tangent[node.idx] = t
    out = []
    for o in outputs:
        t = tangent.get(o.idx) if isinstance(o, Node) else None
        out.append(0.0 if t is None else t)
    return out
