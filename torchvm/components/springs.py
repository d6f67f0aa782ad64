"""Virtual springs: potential energy ``V(z)`` and force ``F = dV/dz`` on a coordinate ``z``.

Shapes: ``z`` is ``(..., d)`` (batch dimensions first); ``force(z)`` is ``(..., d)``;
``energy(z)`` is ``(...)``. Dtype and device follow ``z``.

Sign convention (paper, Sec. "Virtual elements", eq. (spring)): ``z = z1 - z2`` is the
spring extension and ``F = dV/dz`` is the force *carried by* the spring, i.e. the force the
rest of the system must apply at the terminal ``z1`` to hold it (``-F`` at ``z2``). The
generalized force the spring applies to the mechanism along ``z`` is therefore ``-F``, and the
joint actuation realising it is ``u = -J_z(q)^T F`` with ``J_z = dz/dq``. An extended spring
(``z`` along ``+e``) has ``F`` along ``+e`` and pulls ``z1`` back along ``-e``.

All springs here are isotropic or diagonal, have ``V >= 0`` (lower bounded, hence passive)
and ``V(0) = 0``. Values, first and second derivatives (w.r.t. ``z`` and ``theta``) are
finite at ``z = 0`` exactly: norms are never differentiated at 0 (series expansions in
``|z|^2`` are used near 0, with ``torch.where`` and safe denominators elsewhere).
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from .positive import (
    SATURATION_SCALE,
    STIFFNESS_SCALE,
    PositiveParameter,
    ValueLike,
    as_positive_parameter,
    physical_parameters,
    require_scalar,
)

__all__ = [
    "Spring",
    "LinearSpring",
    "TanhSpring",
    "PowerSpring",
    "ContactSpring",
    "tanh_ratio",
    "log_cosh",
    "log_cosh_sqrt",
    "saturating_linear",
]

_LN2 = math.log(2.0)


def _series_threshold(dtype: torch.dtype) -> float:
    """Below ``u < eps**0.2`` the series are used (truncation and cancellation errors ~ eps)."""
    return float(torch.finfo(dtype).eps) ** 0.2


def tanh_ratio(u: Tensor) -> Tensor:
    """``g(u) = tanh(sqrt(u)) / sqrt(u)`` for ``u >= 0`` (elementwise), with ``g(0) = 1``.

    Smooth in ``u`` including ``u = 0`` (Taylor series there), ``0 < g <= 1``.
    """
    small = u < _series_threshold(u.dtype)
    u_big = torch.where(small, torch.ones_like(u), u)
    s = torch.sqrt(u_big)
    direct = torch.tanh(s) / s
    x = torch.where(small, u, torch.zeros_like(u))
    # tanh(s)/s = 1 - s^2/3 + 2 s^4/15 - 17 s^6/315 + 62 s^8/2835 - 1382 s^10/155925 + ...
    series = 1.0 + x * (-1.0 / 3 + x * (2.0 / 15 + x * (-17.0 / 315 + x * (62.0 / 2835 + x * (-1382.0 / 155925)))))
    return torch.where(small, series, direct)


def log_cosh(s: Tensor) -> Tensor:
    """``ln cosh(s)`` for any real ``s`` (elementwise), without overflow or cancellation.

    ``|s| < 1``: ``log1p(2 sinh(s/2)^2)``; otherwise ``|s| - ln 2 + log1p(exp(-2|s|))``.
    """
    a = s.abs()
    small = a < 1.0
    a_s = torch.where(small, a, torch.zeros_like(a))
    a_l = torch.where(small, torch.ones_like(a), a)
    near = torch.log1p(2.0 * torch.sinh(0.5 * a_s) ** 2)
    far = a_l - _LN2 + torch.log1p(torch.exp(-2.0 * a_l))
    return torch.where(small, near, far)


def log_cosh_sqrt(u: Tensor) -> Tensor:
    """``ln cosh(sqrt(u))`` for ``u >= 0`` (elementwise), smooth in ``u`` including ``u = 0``."""
    small = u < _series_threshold(u.dtype)
    u_big = torch.where(small, torch.ones_like(u), u)
    direct = log_cosh(torch.sqrt(u_big))
    x = torch.where(small, u, torch.zeros_like(u))
    # ln cosh(s) = s^2/2 - s^4/12 + s^6/45 - 17 s^8/2520 + 31 s^10/14175 - ...
    series = x * (0.5 + x * (-1.0 / 12 + x * (1.0 / 45 + x * (-17.0 / 2520 + x * (31.0 / 14175)))))
    return torch.where(small, series, direct)


def saturating_linear(x: Tensor, gain: Tensor, bound: Tensor) -> Tensor:
    """``bound * tanh(gain |x| / bound) * x / |x|`` for ``x`` of shape ``(..., d)``; 0 at ``x = 0``.

    ``gain`` and ``bound`` are positive scalars (shape ``()``). Equals ``gain * x`` for small
    ``|x|`` and has norm ``< bound`` everywhere. Smooth at ``x = 0``.
    """
    u = (gain / bound) ** 2 * (x * x).sum(-1)
    return gain * tanh_ratio(u).unsqueeze(-1) * x


class Spring(nn.Module):
    """Base class of virtual springs (see the module docstring for shapes and signs)."""

    def force(self, z: Tensor) -> Tensor:
        """``F = dV/dz``, shape ``(..., d)``; the spring applies ``-F`` to the mechanism."""
        raise NotImplementedError

    def energy(self, z: Tensor) -> Tensor:
        """Potential energy ``V(z) >= 0``, shape ``(...)``."""
        raise NotImplementedError

    def parameters_physical(self) -> dict[str, PositiveParameter]:
        """The element's positive parameters by role, e.g. ``{"stiffness": ...}``."""
        return physical_parameters(self)


class LinearSpring(Spring):
    """Linear spring ``V = 1/2 z^T K z``, ``F = K z`` with ``K = diag(k)``.

    Args:
        stiffness: ``k > 0``, scalar or per-axis ``(d,)`` [N/m]; default scale 1
            (``k = exp(theta)``). A :class:`PositiveParameter` is used as given (shared).
    """

    def __init__(self, stiffness: ValueLike | PositiveParameter):
        super().__init__()
        self.stiffness = as_positive_parameter(stiffness, STIFFNESS_SCALE, "N/m", "stiffness")

    def force(self, z: Tensor) -> Tensor:
        return self.stiffness.value_for(z) * z

    def energy(self, z: Tensor) -> Tensor:
        return 0.5 * (self.stiffness.value_for(z) * z * z).sum(-1)


class TanhSpring(Spring):
    """Saturating ('tanh') spring of the paper.

    ``F = sigma tanh(k|z|/sigma) z/|z|`` (``F = 0`` at ``z = 0``), ``|F| < sigma``;
    ``V = sigma^2/k ln cosh(k|z|/sigma)``. For small ``|z|`` it is the linear spring ``k z``.

    Args:
        stiffness: ``k > 0`` [N/m], scalar only (scale 1).
        saturation: ``sigma > 0`` [N], scalar only (scale 1).

    The element is isotropic: per-axis ``k`` or ``sigma`` raise ``ValueError``.
    Valid while ``(k|z|/sigma)^2`` is representable (``|z| sigma/k`` below ~1e150 in float64).
    """

    def __init__(self, stiffness: ValueLike | PositiveParameter, saturation: ValueLike | PositiveParameter):
        super().__init__()
        self.stiffness = as_positive_parameter(stiffness, STIFFNESS_SCALE, "N/m", "stiffness")
        self.saturation = as_positive_parameter(saturation, SATURATION_SCALE, "N", "saturation")
        require_scalar(self.stiffness, "TanhSpring")
        require_scalar(self.saturation, "TanhSpring")

    def force(self, z: Tensor) -> Tensor:
        return saturating_linear(z, self.stiffness.value_for(z), self.saturation.value_for(z))

    def energy(self, z: Tensor) -> Tensor:
        k = self.stiffness.value_for(z)
        sigma = self.saturation.value_for(z)
        u = (k / sigma) ** 2 * (z * z).sum(-1)
        return sigma**2 / k * log_cosh_sqrt(u)


class PowerSpring(Spring):
    """Power-law spring ``V = k (z^T z)^p / (2p)``, ``F = k (z^T z)^(p-1) z`` with ``p > 1``.

    The force grows quickly for ``|z| > 1`` (used to enforce constraints); at ``z = 0`` force
    and its Jacobian are 0.

    Args:
        stiffness: ``k > 0`` [N/m^(2p-1)], scalar only (scale 1).
        p: exponent, a plain python number, finite and ``> 1`` (not tuned).
    """

    def __init__(self, stiffness: ValueLike | PositiveParameter, p: float):
        super().__init__()
        if isinstance(p, bool) or not isinstance(p, (int, float)):
            raise TypeError(f"PowerSpring: exponent p must be a python float, got {type(p).__name__} {p!r}")
        if not math.isfinite(p) or p <= 1.0:
            raise ValueError(f"PowerSpring: exponent p must be finite and > 1, got p={p!r}")
        self.p = float(p)
        self.stiffness = as_positive_parameter(stiffness, STIFFNESS_SCALE, f"N/m^{2 * self.p - 1:g}", "stiffness")
        require_scalar(self.stiffness, "PowerSpring")

    def _r2_power(self, z: Tensor, exponent: float) -> Tensor:
        """``(z^T z)^exponent`` with value and derivatives 0 (not NaN) at ``z = 0``; shape ``(...)``."""
        r2 = (z * z).sum(-1)
        nonzero = r2 > 0
        r2_safe = torch.where(nonzero, r2, torch.ones_like(r2))
        return torch.where(nonzero, r2_safe**exponent, torch.zeros_like(r2))

    def force(self, z: Tensor) -> Tensor:
        return self.stiffness.value_for(z) * self._r2_power(z, self.p - 1.0).unsqueeze(-1) * z

    def energy(self, z: Tensor) -> Tensor:
        return self.stiffness.value_for(z) * self._r2_power(z, self.p) / (2.0 * self.p)

    def extra_repr(self) -> str:
        return f"p={self.p:g}"


class ContactSpring(Spring):
    """One-sided (contact) spring on a scalar penetration ``z`` (..., 1): ``V = ½ k max(z, 0)²``,
    ``F = k max(z, 0)``. Meant for passive environments (walls, tissue) rather than controllers.

    Args:
        stiffness: ``k > 0`` [N/m], scalar.
    """

    def __init__(self, stiffness: ValueLike | PositiveParameter):
        super().__init__()
        self.stiffness = as_positive_parameter(stiffness, STIFFNESS_SCALE, "N/m", "stiffness")
        require_scalar(self.stiffness, "ContactSpring")

    def force(self, z: Tensor) -> Tensor:
        return self.stiffness.value_for(z) * torch.relu(z)

    def energy(self, z: Tensor) -> Tensor:
        return 0.5 * (self.stiffness.value_for(z) * torch.relu(z) ** 2).sum(-1)
