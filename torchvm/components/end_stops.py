"""Virtual end stops: a one-sided spring and damper that keep each coordinate inside a range.

On a coordinate ``z`` (..., d) — typically robot joint positions (:func:`torchvm.controller.end_stops`
builds them for a robot's joint limits) — with a safe range ``[lower_i, upper_i]`` per axis, the penetration
beyond it is ``δ_i = max(z_i − upper_i, 0) + max(lower_i − z_i, 0) ≥ 0``, zero inside.

* :class:`EndStopSpring`: ``V = ½ Σ k_i δ_i²``, ``F_i = k_i (max(z_i − upper_i, 0) −
  max(lower_i − z_i, 0))`` (= ∂V/∂z_i): zero inside the range, pushing back outside; continuous.
* :class:`EndStopDamper`: ``F_i = c_i w_i ż_i`` with ``w_i = min(δ_i / ramp_i, 1)``: zero inside,
  ramping to the full damping ``c_i`` at ``ramp_i`` beyond the boundary (no jump in the force
  where the stop is reached); it dissipates ``Σ c_i w_i ż_i² ≥ 0``.

Both are passive elements like any spring and damper (``V ≥ 0``, power ≥ 0), so a controller
with end stops keeps its energy audit. Sign convention as for every element: the element carries
``F`` and applies ``−F`` (``u = −Jᵀ F``) to the mechanism. Range bounds are fixed buffers, not
tuned; stiffness and damping are :class:`~torchvm.components.positive.PositiveParameter`.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .dampers import Damper
from .positive import DAMPING_SCALE, STIFFNESS_SCALE, PositiveParameter, ValueLike, as_positive_parameter
from .springs import Spring

__all__ = ["EndStopSpring", "EndStopDamper"]


def _range(lower, upper, owner: str) -> tuple[Tensor, Tensor]:
    lo = torch.as_tensor(lower, dtype=torch.float64).reshape(-1)
    hi = torch.as_tensor(upper, dtype=torch.float64).reshape(-1)
    if lo.shape != hi.shape or not bool(torch.isfinite(lo).all() and torch.isfinite(hi).all()):
        raise ValueError(f"{owner}: lower and upper must be finite and of one size, got {lo.tolist()} and {hi.tolist()}")
    if not bool((lo < hi).all()):
        raise ValueError(f"{owner}: the safe range must have lower < upper on every axis, got {lo.tolist()} and {hi.tolist()}")
    return lo, hi


class EndStopSpring(Spring):
    """One-sided springs outside ``[lower, upper]`` (see the module docstring).

    Args:
        lower, upper: the safe range (d,) of the coordinate (finite, lower < upper).
        stiffness: ``k > 0``, scalar or per-axis (d,) [N/m, or N·m/rad on joints] (scale 1).
    """

    def __init__(self, lower, upper, stiffness: ValueLike | PositiveParameter):
        super().__init__()
        lo, hi = _range(lower, upper, "EndStopSpring")
        self.register_buffer("lower", lo)
        self.register_buffer("upper", hi)
        self.stiffness = as_positive_parameter(stiffness, STIFFNESS_SCALE, "N/m", "stiffness")

    def _sides(self, z: Tensor) -> tuple[Tensor, Tensor]:
        if z.shape[-1:] != self.lower.shape:
            raise ValueError(f"EndStopSpring: z must have shape (..., {self.lower.shape[0]}), got {tuple(z.shape)}")
        return torch.relu(z - self.upper.to(z)), torch.relu(self.lower.to(z) - z)

    def force(self, z: Tensor) -> Tensor:
        above, below = self._sides(z)
        return self.stiffness.value_for(z) * (above - below)

    def energy(self, z: Tensor) -> Tensor:
        above, below = self._sides(z)
        return 0.5 * (self.stiffness.value_for(z) * (above * above + below * below)).sum(-1)


class EndStopDamper(Damper):
    """Damping outside ``[lower, upper]``, reaching ``c`` at ``ramp`` beyond the boundary (see the
    module docstring).

    Args:
        lower, upper: the safe range (d,) (finite, lower < upper).
        ramp: the penetration (scalar or (d,), > 0) at which the full damping acts.
        damping: ``c > 0``, scalar or per-axis (d,) [N·s/m, or N·m·s/rad on joints] (scale 1/100).
    """

    def __init__(self, lower, upper, ramp, damping: ValueLike | PositiveParameter):
        super().__init__()
        lo, hi = _range(lower, upper, "EndStopDamper")
        width = torch.as_tensor(ramp, dtype=torch.float64).expand(lo.shape).clone()
        if not bool((torch.isfinite(width) & (width > 0)).all()):
            raise ValueError(f"EndStopDamper: ramp must be finite and > 0, got {width.tolist()}")
        self.register_buffer("lower", lo)
        self.register_buffer("upper", hi)
        self.register_buffer("ramp", width)
        self.damping = as_positive_parameter(damping, DAMPING_SCALE, "N s/m", "damping")

    def weight(self, z: Tensor) -> Tensor:
        """``w = min(δ / ramp, 1)`` (..., d), 0 inside the range."""
        if z.shape[-1:] != self.lower.shape:
            raise ValueError(f"EndStopDamper: z must have shape (..., {self.lower.shape[0]}), got {tuple(z.shape)}")
        depth = torch.relu(z - self.upper.to(z)) + torch.relu(self.lower.to(z) - z)
        return torch.minimum(depth / self.ramp.to(z), torch.ones_like(depth))

    def force(self, z: Tensor, zd: Tensor) -> Tensor:
        if zd.shape[-1:] != self.lower.shape:
            raise ValueError(f"EndStopDamper: zd must have shape (..., {self.lower.shape[0]}), got {tuple(zd.shape)}")
        return self.damping.value_for(zd) * self.weight(z).to(zd) * zd

