"""Network weights as a tunable entry: a tensor ``theta`` used as it is (no positivity map).

A learned component (:mod:`torchvm.components.learned`) keeps all the weights of its network in
one :class:`WeightParameter`: a flat vector ``theta`` (any shape is accepted), tuned by the same
tuners as the positive parameters (``system.tunable`` maps a name to either kind; the tuner
flattens every entry into one θ vector). What differs from a
:class:`~torchvm.components.PositiveParameter`:

- ``value`` is ``theta`` itself (no ``scale · exp``), so there is no physical unit, no soft limit
  and no hard bound on it (``tuner.limits`` and ``tuner.bounds`` name physical scalars only); a
  weight decay ``½ γ ‖θ‖²`` (``tuner.weight_decay``) regularises it instead;
- ``tuned_params.json`` keeps the physical parameters readable and writes the weights to a file
  beside it, with its SHA-256 digest (:mod:`torchvm.io`).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

__all__ = ["WeightParameter", "is_weight", "weight_entries"]


class WeightParameter(nn.Module):
    """Unconstrained weights ``value = theta`` of a network.

    Args:
        value: the initial weights, a tensor (its floating dtype and device are kept; integers become
            float64) or a nested sequence of numbers (float64); finite, non-empty, any shape.
        name: a human label (tables, messages).

    Attributes:
        theta: ``nn.Parameter`` of the value's shape.

    Raises ``ValueError`` for a non-finite or empty value (nothing is clamped).
    """

    theta: nn.Parameter
    #: no unit: weights are dimensionless numbers (kept so tables can treat every entry alike)
    unit = ""

    def __init__(self, value, name: str = ""):
        super().__init__()
        self.name = str(name)
        t = value.detach().clone() if isinstance(value, Tensor) else torch.as_tensor(value, dtype=torch.float64)
        if not t.is_floating_point():
            t = t.to(torch.float64)
        label = f"WeightParameter '{self.name}'" if self.name else "WeightParameter"
        if t.numel() == 0:
            raise ValueError(f"{label}: value is empty")
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"{label}: value must be finite, got {int((~torch.isfinite(t)).sum())} non-finite entries")
        self.theta = nn.Parameter(t)

    @property
    def value(self) -> Tensor:
        """The weights, ``theta`` itself (differentiable)."""
        return self.theta

    def __repr__(self) -> str:
        name = f"{self.name}, " if self.name else ""
        return f"WeightParameter({name}shape={tuple(self.theta.shape)}, rms={float(self.theta.detach().pow(2).mean().sqrt()):.4g})"


def is_weight(p: nn.Module) -> bool:
    """Whether a tunable entry is a :class:`WeightParameter` (else a positive physical parameter)."""
    return isinstance(p, WeightParameter)


def weight_entries(tunable: Mapping[str, nn.Module]) -> list[str]:
    """The names of the :class:`WeightParameter` entries of ``tunable``, in order."""
    return [name for name, p in tunable.items() if is_weight(p)]
