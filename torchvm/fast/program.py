"""The scalar program of a closed loop's augmented right-hand side, for one scenario.

The augmented ODE of a rollout is ``ż = [ẋ, ċ] = [f(t, x, w(t)), metric(c, w, y)]`` with the
signal ``w`` a sum of sinusoids. :func:`trace_rhs` traces it once with fake tensors of batch 1
(``make_fx``), with everything that varies per scenario or per tuning step as an input:

* ``t`` (the time), ``z`` (``n_z`` states),
* ``theta``: every parameter of the system, flattened (``P`` numbers),
* ``sig``: the scenario's signal ``[amplitude (J, n_w), frequency (J,), phase (J,)]``,
* ``rc``: the scenario's rows of the system's per-scenario buffers,

while the other buffers (geometry, inertias, weights) are folded into the program as constants.
Checks made with :func:`torchvm.checks.require` become extra boolean outputs. A program larger
than :data:`MAX_OPERATIONS` is refused (:class:`Unavailable`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn
from torch.func import functional_call

from ..checks import recording
from ..codegen.expr import Node, Program, Unsupported
from ..codegen.lower import lower
from ..metrics import Metric
from ..signals import Sines
from ..system import scenario_buffers

__all__ = ["RhsProgram", "trace_rhs", "Unavailable", "MAX_OPERATIONS"]

#: The node budget of a rollout program (right-hand side and its derivatives, scalar operations);
#: a larger one is not compiled (its compile would take minutes) and the rollout runs eagerly.
#: Dense products (``nn.Linear``, ``matmul``) count once, as loops.
MAX_OPERATIONS = 150_000


class Unavailable(Exception):
    """The fast path cannot run this system (the message says why); the eager path can."""


@dataclass
class RhsProgram:
    """A traced augmented right-hand side.

    Attributes:
        program: the scalar program; inputs are named ``("t", 0)``, ``("z", i)``, ``("theta", i)``,
            ``("sig", i)``, ``("rc", i)``.
        zdot: its ``n_z`` outputs; checks: ``(condition, message)`` outputs of ``require``.
        params: ``[(name, shape)]`` of the system's parameters in the order of ``theta``.
        rows: ``[(name, shape of one row)]`` of the per-scenario buffers in the order of ``rc``.
        n_x, n_z, n_terms: system states, augmented states, signal terms ``J``.
    """

    program: Program
    zdot: list
    checks: list[tuple[object, str]]
    params: list[tuple[str, tuple[int, ...]]]
    rows: list[tuple[str, tuple[int, ...]]]
    n_x: int
    n_z: int
    n_w: int
    n_terms: int

    @property
    def n_theta(self) -> int:
        return sum(math.prod(s) for _, s in self.params)

    @property
    def n_sig(self) -> int:
        return self.n_terms * (self.n_w + 2)

    @property
    def n_rc(self) -> int:
        return sum(math.prod(s) for _, s in self.rows)

    def inputs(self, kind: str, n: int) -> list[Node]:
        return [self.program.input((kind, i)) for i in range(n)]


class _Augmented(nn.Module):
    """``ż`` of the rollout of ``system`` under ``metric`` for a batch of signals."""

    def __init__(self, system: nn.Module, metric: Metric):
        super().__init__()
        self.system = system
        self.metric = metric

    def forward(self, t: Tensor, z: Tensor, amplitude: Tensor, frequency: Tensor, phase: Tensor) -> Tensor:
        n_x = z.shape[-1] - self.metric.n_states
        x, c = z[:, :n_x], z[:, n_x:]
        signals = Sines(amplitude, frequency, phase)
        w = signals(t)
        if self.system.uses_input_rate:
            xdot, y = self.system.dynamics(t, x, w, signals.rate(t))
        else:
            xdot, y = self.system.dynamics(t, x, w)
        return torch.cat([xdot, self.metric.derivative(c, w, y)], -1)


def _parameters(system: nn.Module) -> dict[str, Tensor]:
    return dict(system.named_parameters())


def trace_rhs(system: nn.Module, metric: Metric, n_terms: int, n_x: int) -> RhsProgram:
    """Trace the augmented right-hand side of ``system`` (see the module docstring).

    Raises :class:`Unavailable` if the system's code cannot be traced into a scalar program
    (data-dependent Python control flow, an operation without a scalar rule, ...)."""
    from torch.fx.experimental.proxy_tensor import make_fx

    dtype = torch.float64
    params = _parameters(system)
    rows = scenario_buffers(system)
    n_w, n_z = system.n_w, n_x + metric.n_states
    layout = [(n, tuple(p.shape)) for n, p in params.items()]
    row_layout = [(n, tuple(b.shape[1:])) for n, b in rows.items()]
    augmented = _Augmented(system, metric)
    checks: list = []

    def rhs(t, z, theta, sig, rc):
        values, offset = {}, 0
        for name, shape in layout:
            k = math.prod(shape)
            values[f"system.{name}"] = theta[0, offset : offset + k].reshape(shape)
            offset += k
        offset = 0
        for name, shape in row_layout:
            k = math.prod(shape)
            values[f"system.{name}"] = rc[:, offset : offset + k].reshape(1, *shape)
            offset += k
        J = n_terms
        amplitude = sig[:, : J * n_w].reshape(1, J, n_w)
        frequency, phase = sig[:, J * n_w : J * n_w + J], sig[:, J * n_w + J :]
        with recording() as recorded:
            zdot = functional_call(augmented, values, (t, z, amplitude, frequency, phase), tie_weights=True, strict=False)
        checks.extend(recorded)
        return (zdot, *(ok for ok, _ in recorded))

    n_theta, n_rc = sum(math.prod(s) for _, s in layout), sum(math.prod(s) for _, s in row_layout)
    example = (torch.zeros((), dtype=dtype), torch.zeros(1, n_z, dtype=dtype), torch.zeros(1, n_theta, dtype=dtype),
               torch.zeros(1, n_terms * (n_w + 2), dtype=dtype), torch.zeros(1, n_rc, dtype=dtype))
    originals = {id(m): (dict(m._parameters), dict(m._buffers)) for m in system.modules()}
    try:
        gm = make_fx(rhs, tracing_mode="fake", _allow_non_fake_inputs=True)(*example)
    except Unavailable:
        raise
    except Exception as exc:  # noqa: BLE001 - any tracing failure means: no fast path
        raise Unavailable(f"tracing {type(system).__name__} failed: {type(exc).__name__}: {str(exc).splitlines()[0][:300]}") from exc
    finally:
        for m in system.modules():  # functional_call restores these; make sure no fake tensor stays behind
            m._parameters.update(originals[id(m)][0])
            m._buffers.update(originals[id(m)][1])

    program = Program(limit=MAX_OPERATIONS)
    symbolic = lambda kind, n, shape: np.array([program.input((kind, i)) for i in range(n)], dtype=object).reshape(shape)  # noqa: E731
    inputs = [np.array(program.input(("t", 0)), dtype=object), symbolic("z", n_z, (1, n_z)),
              symbolic("theta", n_theta, (1, n_theta)), symbolic("sig", n_terms * (n_w + 2), (1, n_terms * (n_w + 2))),
              symbolic("rc", n_rc, (1, n_rc))]
    try:
        out = lower(gm, inputs, program)
    except Unsupported as exc:
        raise Unavailable(f"{type(system).__name__}: {exc}") from exc
    zdot, oks = out[0], out[1:]
    if np.asarray(zdot).shape != (1, n_z):
        raise Unavailable(f"{type(system).__name__}: the right-hand side has shape {np.asarray(zdot).shape} for one "
                          f"scenario, expected (1, {n_z}) (a buffer with one row per scenario that is not registered "
                          f"with torchvm.system.register_scenario_buffer?)")
    flat_checks = []
    for ok, (_, message) in zip(oks, checks):
        flag = True
        for v in np.asarray(ok).ravel():
            flag = program.apply("and", flag, v)
        flat_checks.append((flag, message))
    return RhsProgram(program, list(np.asarray(zdot).ravel()), flat_checks, layout, row_layout, n_x, n_z, n_w, n_terms)
