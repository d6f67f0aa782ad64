"""Virtual inerters: force ``F = m zdd`` and kinetic co-energy ``1/2 m |zd|^2``.

Shapes: ``zd``, ``zdd`` are ``(..., d)``; ``force(zdd)`` is ``(..., d)``; ``energy(zd)`` is
``(...)``. Dtype and device follow the input.

Sign convention (as for springs and dampers): ``F`` is the force carried by the inerter, i.e.
the force needed at its terminal to produce the relative acceleration ``zdd``; the inerter
applies ``-F`` to the mechanism along ``z``.

Only between a point of a virtual structure and ground: with one terminal grounded the
inerter is a point mass unaffected by gravity, and its acceleration is known analytically
from the virtual structure's dynamics. Inerters are never attached to the robot (its
accelerations are not measured); the controller enforces this at construction, and adds
``m`` to the virtual structure's inertia matrix ``M_c`` (paper, Sec. "Virtual structures").
"""

from __future__ import annotations

from torch import Tensor, nn

from .positive import INERTANCE_SCALE, PositiveParameter, ValueLike, as_positive_parameter, physical_parameters

__all__ = ["Inerter", "LinearInerter"]


class Inerter(nn.Module):
    """Base class of virtual inerters (see the module docstring for shapes and signs)."""

    def force(self, zdd: Tensor) -> Tensor:
        """Inerter force ``F``, shape ``(..., d)``; the inerter applies ``-F`` to the mechanism."""
        raise NotImplementedError

    def energy(self, zd: Tensor) -> Tensor:
        """Kinetic co-energy, shape ``(...)``."""
        raise NotImplementedError

    def parameters_physical(self) -> dict[str, PositiveParameter]:
        """The element's positive parameters by role, e.g. ``{"inertance": ...}``."""
        return physical_parameters(self)


class LinearInerter(Inerter):
    """Linear inerter ``F = M zdd``, co-energy ``1/2 zd^T M zd`` with ``M = diag(m)``.

    Args:
        inertance: ``m > 0``, scalar or per-axis ``(d,)`` [kg]; default scale 1.
    """

    def __init__(self, inertance: ValueLike | PositiveParameter):
        super().__init__()
        self.inertance = as_positive_parameter(inertance, INERTANCE_SCALE, "kg", "inertance")

    def force(self, zdd: Tensor) -> Tensor:
        return self.inertance.value_for(zdd) * zdd

    def energy(self, zd: Tensor) -> Tensor:
        return 0.5 * (self.inertance.value_for(zd) * zd * zd).sum(-1)
