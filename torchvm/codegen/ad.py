"""Algorithmic differentiation of scalar programs (:mod:`torchvm.codegen.expr`).

:func:`vjp` (reverse mode) and :func:`jvp` (forward mode) build the derivative as new nodes of the
same program, so it folds and shares subexpressions with the primal. The rules follow PyTorch's
autograd formulas where those make a choice: ``where`` sends the gradient to the selected branch
only, ``maximum``/``minimum`` split it evenly on ties, ``abs`` has derivative 0 at 0, and the
``nsqrt`` of a vector norm has derivative 0 where the norm is 0.
"""

from __future__ import annotations

from collections.abc import Sequence

from .expr import Node, Program, topological

__all__ = ["vjp", "jvp"]


def _partials(p: Program, node: Node) -> list:
    """``∂node/∂arg`` for each argument (``None`` for arguments without a derivative)."""
    op, args = node.op, node.args
    x = args[0] if args else None
    if op == "add":
        return [1.0, 1.0]
    if op == "sub":
        return [1.0, -1.0]
    if op == "mul":
        return [args[1], args[0]]
    if op == "div":
        return [p.div(1.0, args[1]), p.neg(p.div(node, args[1]))]
    if op == "neg":
        return [-1.0]
    if op == "exp":
        return [node]
    if op == "sqrt":
        return [p.div(0.5, node)]
    if op == "nsqrt":
        return [p.where(p.compare("lt", 0.0, node), p.div(0.5, node), 0.0)]
    if op == "sin":
        return [p.unary("cos", x)]
    if op == "cos":
        return [p.neg(p.unary("sin", x))]
    if op == "tan":
        return [p.add(1.0, p.mul(node, node))]
    if op == "tanh":
        return [p.sub(1.0, p.mul(node, node))]
    if op == "sinh":
        return [p.unary("cosh", x)]
    if op == "cosh":
        return [p.unary("sinh", x)]
    if op == "log":
        return [p.div(1.0, x)]
    if op == "log1p":
        return [p.div(1.0, p.add(1.0, x))]
    if op == "expm1":
        return [p.add(node, 1.0)]
    if op == "atan":
        return [p.div(1.0, p.add(1.0, p.mul(x, x)))]
    if op in ("asin", "acos"):
        d = p.div(1.0, p.unary("sqrt", p.sub(1.0, p.mul(x, x))))
        return [d if op == "asin" else p.neg(d)]
    if op == "abs":
        return [p.where(p.compare("lt", 0.0, x), 1.0, p.where(p.compare("lt", x, 0.0), -1.0, 0.0))]
    if op == "pow":
        return [p.mul(args[1], p.pow(x, args[1] - 1.0)), None]
    if op in ("max", "min"):
        a, b = args
        first = p.compare("lt", b, a) if op == "max" else p.compare("lt", a, b)
        second = p.compare("lt", a, b) if op == "max" else p.compare("lt", b, a)
        tie = p.compare("eq", a, b)
        return [p.where(first, 1.0, p.where(tie, 0.5, 0.0)), p.where(second, 1.0, p.where(tie, 0.5, 0.0))]
    if op in ("in", "lt", "le", "eq", "and", "or", "not"):
        return [None] * len(args)
    raise NotImplementedError(f"no derivative rule for {op!r}")


def vjp(outputs: Sequence, cotangents: Sequence, wrt: Sequence[Node], program: Program) -> list:
    """``[Σ_k cotangents[k] · ∂outputs[k]/∂w for w in wrt]`` (reverse mode).

    ``outputs`` and ``cotangents`` are values (nodes or constants) of ``program``; ``wrt`` are
    input nodes."""
    p = program
    adjoint: dict[int, object] = {}
    for out, seed in zip(outputs, cotangents):
        if isinstance(out, Node):
            adjoint[out.idx] = p.add(adjoint.get(out.idx, 0.0), seed)
    for node in reversed(topological(list(outputs))):
        a = adjoint.get(node.idx)
        if a is None or (not isinstance(a, Node) and a == 0) or node.op == "in":
            continue
        if node.op == "where":  # the gradient goes to the selected branch only
            c, x, y = node.args
            contributions = [(x, p.where(c, a, 0.0)), (y, p.where(c, 0.0, a))]
        else:
            contributions = [(arg, p.mul(a, d)) for arg, d in zip(node.args, _partials(p, node)) if d is not None]
        for arg, contribution in contributions:
            if isinstance(arg, Node) and not arg.is_condition:
                adjoint[arg.idx] = p.add(adjoint.get(arg.idx, 0.0), contribution)
    return [adjoint.get(w.idx, 0.0) for w in wrt]


def jvp(outputs: Sequence, tangents: dict[int, object], program: Program) -> list:
    """``[Σ_w ∂out/∂w · tangents[w.idx] for out in outputs]`` (forward mode); ``tangents`` maps
    input node indices to their tangent values (absent inputs have tangent 0)."""
    p = program
    tangent = dict(tangents)
    for node in topological(list(outputs)):
        if node.op == "in" or node.is_condition:
            continue
        if node.op == "where":
            c, x, y = node.args
            tx = tangent.get(x.idx, 0.0) if isinstance(x, Node) else 0.0
            ty = tangent.get(y.idx, 0.0) if isinstance(y, Node) else 0.0
            total = p.where(c, tx, ty)
        else:
            total = 0.0
            for arg, partial in zip(node.args, _partials(p, node)):
                if isinstance(arg, Node) and partial is not None and not arg.is_condition:
                    t = tangent.get(arg.idx, 0.0)
                    if isinstance(t, Node) or t != 0:
                        total = p.add(total, p.mul(partial, t))
        if isinstance(total, Node) or total != 0:
            tangent[node.idx] = total
    return [tangent.get(o.idx, 0.0) if isinstance(o, Node) else 0.0 for o in outputs]
