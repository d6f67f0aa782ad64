"""Per-scenario buffers: tensors of a system's modules that hold one row per scenario (a target
point, a ground height), which the rollout and the fast path feed to each scenario separately.

A leaf module (it imports nothing of torchvm), so that components can mark their own buffers;
:mod:`torchvm.system` re-exports both functions.
"""

from __future__ import annotations

from torch import Tensor, nn

__all__ = ["register_scenario_buffer", "scenario_buffers"]


def register_scenario_buffer(module: nn.Module, name: str, value: Tensor) -> None:
    """Register ``value`` (B, ...) as a buffer of ``module`` holding one row per scenario (e.g. a
    per-scenario target point); the rollout then needs exactly B scenarios, and the fast path
    feeds each scenario its own row (:func:`scenario_buffers`)."""
    module.register_buffer(name, value)
    if not hasattr(module, "_scenario_buffers"):
        module._scenario_buffers = set()
    module._scenario_buffers.add(name)


def scenario_buffers(system: nn.Module) -> dict[str, Tensor]:
    """The per-scenario buffers of ``system`` and its submodules by full name, each (B, ...).

    Raises ``ValueError`` if they disagree on the number of scenarios B."""
    out = {}
    for prefix, module in system.named_modules():
        for name in sorted(getattr(module, "_scenario_buffers", ())):
            out[f"{prefix}.{name}" if prefix else name] = getattr(module, name)
    rows = {t.shape[0] for t in out.values()}
    if len(rows) > 1:
        raise ValueError(f"per-scenario buffers disagree on the number of scenarios: "
                         + ", ".join(f"{n} has {t.shape[0]}" for n, t in out.items()))
    return out
