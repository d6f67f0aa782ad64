"""Virtual dampers: force ``F(z, zd)`` with dissipated power ``F . zd >= 0``.

Shapes: ``z`` and ``zd`` are ``(..., d)``; ``force(z, zd)`` is ``(..., d)``;
``power(z, zd)`` is ``(...)``. Dtype and device follow ``zd``.

Sign convention (as for springs): ``z = z1 - z2``, ``zd`` its rate, and ``F`` is the force
carried by the damper (the force the rest of the system applies at ``z1``). The damper applies
``-F`` to the mechanism along ``z`` (joint actuation ``u = -J_z(q)^T F``), and
``power = F . zd >= 0`` is the rate at which it removes energy (paper, eq. (DampingCondition)).

``power`` is computed as ``sum_i F_i zd_i`` where every ``F_i = a_i zd_i`` with ``a_i >= 0``,
so it is ``>= 0`` in floating point too. Values and gradients are finite at ``zd = 0``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from .positive import (
    DAMPING_SCALE,
    SATURATION_SCALE,
    PositiveParameter,
    ValueLike,
    as_positive_parameter,
    physical_parameters,
    require_scalar,
)
from ..checks import require
from .springs import saturating_linear

__all__ = ["Damper", "LinearDamper", "TanhDamper", "LocalisedDamper"]


def _check_pair(z: Tensor, zd: Tensor, owner: str) -> None:
    if zd.ndim == 0 or z.ndim == 0 or z.shape[-1] != zd.shape[-1]:
        raise ValueError(
            f"{owner}: z and zd must have shape (..., d) with the same d, got {tuple(z.shape)} and {tuple(zd.shape)}"
        )


class Damper(nn.Module):
    """Base class of virtual dampers (see the module docstring for shapes and signs)."""

    def force(self, z: Tensor, zd: Tensor) -> Tensor:
        """Damper force ``F``, shape ``(..., d)``; the damper applies ``-F`` to the mechanism."""
        raise NotImplementedError

    def power(self, z: Tensor, zd: Tensor) -> Tensor:
        """Dissipated power ``F . zd >= 0``, shape ``(...)``."""
        return (self.force(z, zd) * zd).sum(-1)

    def parameters_physical(self) -> dict[str, PositiveParameter]:
        """The element's positive parameters by role, e.g. ``{"damping": ...}``."""
        return physical_parameters(self)


class LinearDamper(Damper):
    """Linear damper ``F = C zd``, ``C = diag(c)``; ``z`` is only shape-checked.

    Args:
        damping: ``c > 0``, scalar or per-axis ``(d,)`` [N s/m]; default scale 1/100
            (``c = exp(theta) / 100``, as in the paper).
    """

    def __init__(self, damping: ValueLike | PositiveParameter):
        super().__init__()
        self.damping = as_positive_parameter(damping, DAMPING_SCALE, "N s/m", "damping")

    def force(self, z: Tensor, zd: Tensor) -> Tensor:
        _check_pair(z, zd, "LinearDamper")
        return self.damping.value_for(zd) * zd


class TanhDamper(Damper):
    """Saturating damper ``F = sigma tanh(c|zd|/sigma) zd/|zd|`` (0 at ``zd = 0``), ``|F| < sigma``.

    Dissipates ``sigma tanh(c|zd|/sigma) |zd| >= 0``; linear damper ``c zd`` for small ``|zd|``.

    Args:
        damping: ``c > 0`` [N s/m], scalar only (scale 1/100).
        saturation: ``sigma > 0`` [N], scalar only (scale 1).

    The element is isotropic: per-axis ``c`` or ``sigma`` raise ``ValueError``.
    """

    def __init__(self, damping: ValueLike | PositiveParameter, saturation: ValueLike | PositiveParameter):
        super().__init__()
        self.damping = as_positive_parameter(damping, DAMPING_SCALE, "N s/m", "damping")
        self.saturation = as_positive_parameter(saturation, SATURATION_SCALE, "N", "saturation")
        require_scalar(self.damping, "TanhDamper")
        require_scalar(self.saturation, "TanhDamper")

    def force(self, z: Tensor, zd: Tensor) -> Tensor:
        _check_pair(z, zd, "TanhDamper")
        return saturating_linear(zd, self.damping.value_for(zd), self.saturation.value_for(zd))


class LocalisedDamper(Damper):
    """Localised damper ``F = c mu(z) zd``, active where the user weight ``mu(z)`` is nonzero.

    Args:
        damping: ``c > 0``, scalar or per-axis ``(d,)`` [N s/m] (scale 1/100).
        mu: callable ``z (..., d) -> (...)`` with values in ``[0, 1]`` (an ``nn.Module`` is
            registered as a submodule). Checked at every call: a result of the wrong shape, or
            with a value outside ``[0, 1]`` (or NaN), raises ``ValueError``; nothing is clamped.
            The check is one reduction (a host sync on GPU).
    """

    def __init__(self, damping: ValueLike | PositiveParameter, mu: Callable[[Tensor], Tensor]):
        super().__init__()
        if not callable(mu):
            raise TypeError(f"LocalisedDamper: mu must be callable z (..., d) -> (...), got {type(mu).__name__}")
        self.damping = as_positive_parameter(damping, DAMPING_SCALE, "N s/m", "damping")
        self.mu = mu

    def weight(self, z: Tensor) -> Tensor:
        """``mu(z)``, shape ``(...)``, validated to lie in ``[0, 1]``."""
        m = self.mu(z)
        if not isinstance(m, Tensor) or m.shape != z.shape[:-1]:
            shape = tuple(m.shape) if isinstance(m, Tensor) else type(m).__name__
            raise ValueError(f"LocalisedDamper: mu(z) must have shape {tuple(z.shape[:-1])}, got {shape}")
        require(
            (m >= 0) & (m <= 1),
            lambda: f"LocalisedDamper: mu(z) must lie in [0, 1], got values in [{m.detach().min().item():.6g}, "
            f"{m.detach().max().item():.6g}] (NaN: {bool(torch.isnan(m).any())})",
            "LocalisedDamper: mu(z) must lie in [0, 1]",
        )
        return m

    def force(self, z: Tensor, zd: Tensor) -> Tensor:
        _check_pair(z, zd, "LocalisedDamper")
        m = self.weight(z).to(dtype=zd.dtype)
        return self.damping.value_for(zd) * m.unsqueeze(-1) * zd
