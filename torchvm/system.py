"""The closed-loop system protocol: what the rollouts and the tuners need of a system.

:class:`~torchvm.closed_loop.ClosedLoop` satisfies it, and so do the hand-written
:class:`~torchvm.systems.PDCart` and any user system that provides the members below (see
``docs/INTERFACES.md``). :func:`check_system` is called where a system enters the rollout, so a
missing or mistyped member is reported by name before anything is simulated.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor, nn

from .components import PositiveParameter, WeightParameter
from .scenario_buffers import register_scenario_buffer, scenario_buffers

__all__ = ["ClosedLoopSystem", "check_system", "register_scenario_buffer", "scenario_buffers", "select_scenarios",
           "join_scenarios"]


@runtime_checkable
class ClosedLoopSystem(Protocol):
    """A closed loop ``ẋ = f(t, x, w)``, ``y = h(t, x, w)`` over a batch of scenarios.

    Attributes:
        n_w: size of the raw performance input ``w`` (the system applies its own weights W_w).
        n_y: size of the performance output ``y``.
        channels: ``{name: slice of w}``.
        uses_input_rate: ``True`` if :meth:`dynamics` needs ``w_dot = dw/dt`` (e.g. dampers on a
            moving reference); the rollout then passes the exact rate of the signals.
        tunable: ``{name: PositiveParameter or WeightParameter}`` (a mapping or an ``nn.ModuleDict``),
            the parameters the tuner adjusts (these names go into ``tuned_params.json``): positive
            physical scalars or per-axis vectors, and the weight tensors of learned elements.
    """

    n_w: int
    n_y: int
    channels: Mapping[str, slice]
    uses_input_rate: bool

    @property
    def tunable(self) -> Mapping[str, PositiveParameter | WeightParameter]: ...

    def initial_state(self, batch: int) -> Tensor:
        """Initial states ``(batch, n_x)`` in the dtype/device of the system's parameters."""

    def dynamics(self, t: Tensor, x: Tensor, w: Tensor, w_dot: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """``(ẋ (batch, n_x), y (batch, n_y))`` for raw inputs ``w`` (batch, n_w)."""


def select_scenarios(system: nn.Module, rows) -> nn.Module:
    """A copy of ``system`` whose per-scenario buffers keep only ``rows`` (indices, a slice or a
    boolean mask): the same system for a subset of its scenarios (``system`` itself if it has no
    per-scenario data). The copy shares the parameters (and the other buffers) with ``system``."""
    if not scenario_buffers(system):
        return system
    shared = {id(t): t for t in list(system.parameters()) + list(system.buffers())}  # shared, not copied
    new = copy.deepcopy(system, memo=shared)
    for module in new.modules():
        for name in getattr(module, "_scenario_buffers", ()):
            module._buffers[name] = module._buffers[name][rows].clone()
    return new


def join_scenarios(systems: list[nn.Module]) -> nn.Module:
    """One system for the scenarios of several builds of the same system (e.g. RCMs drawn with
    different seeds): a copy of the first whose per-scenario buffers are the concatenation of every
    system's, in order (the first system itself if there is no per-scenario data). The copy shares
    the first system's parameters; the others must have the same buffers apart from those rows."""
    first = systems[0]
    rows = scenario_buffers(first)
    if not rows or len(systems) == 1:
        return first
    shared = {id(t): t for t in list(first.parameters()) + list(first.buffers())}
    new = copy.deepcopy(first, memo=shared)
    parts = [scenario_buffers(s) for s in systems]
    for prefix, module in new.named_modules():
        for name in getattr(module, "_scenario_buffers", ()):
            key = f"{prefix}.{name}" if prefix else name
            module._buffers[name] = torch.cat([part[key] for part in parts])
    return new


def check_system(system: object) -> None:
    """Raise ``TypeError`` naming every member of :class:`ClosedLoopSystem` that ``system`` lacks
    or has with the wrong type."""
    problems = []
    for name, kind in (("n_w", int), ("n_y", int), ("uses_input_rate", bool)):
        if not hasattr(system, name):
            problems.append(f"missing attribute {name!r}")
        elif not isinstance(getattr(system, name), kind) or (kind is int and isinstance(getattr(system, name), bool)):
            problems.append(f"{name!r} must be {kind.__name__}, got {getattr(system, name)!r}")
    for name in ("channels", "tunable"):
        if not hasattr(system, name):
            problems.append(f"missing attribute {name!r}")
        elif not isinstance(getattr(system, name), (Mapping, nn.ModuleDict)):
            problems.append(f"{name!r} must be a mapping, got {type(getattr(system, name)).__name__}")
    if hasattr(system, "tunable") and isinstance(system.tunable, (Mapping, nn.ModuleDict)):
        bad = [n for n, p in system.tunable.items() if not isinstance(p, (PositiveParameter, WeightParameter))]
        if bad:
            problems.append(f"'tunable' entries {bad} are not PositiveParameter or WeightParameter")
    for name in ("initial_state", "dynamics"):
        if not callable(getattr(system, name, None)):
            problems.append(f"missing method {name!r}")
    if problems:
        raise TypeError(f"{type(system).__name__} is not a closed-loop system (docs/INTERFACES.md): " + "; ".join(problems))
