"""Positive physical parameters: the single place where ``value = scale * exp(theta)``.

Every stiffness, damping, inertance and saturation of a virtual element is a
:class:`PositiveParameter`. The optimiser sees the unconstrained ``theta``
(an ``nn.Parameter``); the physics sees ``value = scale * exp(theta) > 0``.
The scale follows the paper (Sec. "Optimal Virtual Model Control for
Laparoscopic Surgery"): stiffness ``exp(theta)``, damping ``exp(theta) / 100``.

A parameter is either a scalar (shape ``()``) or per-axis (shape ``(d,)``, a
diagonal gain acting on a coordinate of size ``d``).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from .weights import WeightParameter

__all__ = [
    "STIFFNESS_SCALE",
    "DAMPING_SCALE",
    "INERTANCE_SCALE",
    "SATURATION_SCALE",
    "positive",
    "PositiveParameter",
    "as_positive_parameter",
    "physical_parameters",
    "require_scalar",
]

#: Default scales: ``value = scale * exp(theta)`` (damping 1/100 as in the paper).
STIFFNESS_SCALE: float = 1.0
DAMPING_SCALE: float = 0.01
INERTANCE_SCALE: float = 1.0
SATURATION_SCALE: float = 1.0

ValueLike = float | int | Sequence[float] | Tensor


def positive(theta: Tensor, scale: float | Tensor) -> Tensor:
    """The positive map ``scale * exp(theta)`` (elementwise, differentiable in ``theta``)."""
    return scale * torch.exp(theta)


def _label(name: str, unit: str) -> str:
    label = f"'{name}'" if name else "(unnamed)"
    return f"{label} [{unit}]" if unit else label


def _as_tensor(value: ValueLike, what: str) -> Tensor:
    """Float tensor from ``value``: a tensor keeps its floating dtype/device, else float64."""
    if isinstance(value, Tensor):
        t = value.detach()
        return t if t.is_floating_point() else t.to(torch.float64)
    if isinstance(value, bool):
        raise TypeError(f"PositiveParameter {what}: expected a number, got bool {value!r}")
    try:
        return torch.as_tensor(value, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as exc:
        raise TypeError(f"PositiveParameter {what}: cannot convert {value!r} to a tensor") from exc


def _checked_value(value: ValueLike, label: str) -> Tensor:
    """``value`` as a tensor of shape ``()`` or ``(d,)``, positive and finite (else ``ValueError``)."""
    v = _as_tensor(value, label)
    if v.ndim > 1:
        raise ValueError(
            f"PositiveParameter {label}: value must be a scalar or per-axis vector (d,), got shape {tuple(v.shape)}"
        )
    if v.numel() == 0:
        raise ValueError(f"PositiveParameter {label}: value is empty")
    bad = ~torch.isfinite(v) | (v <= 0)
    if bool(bad.any()):
        raise ValueError(
            f"PositiveParameter {label}: value must be positive and finite, got {v.tolist()}"
        )
    return v


class PositiveParameter(nn.Module):
    """A positive physical quantity ``value = scale * exp(theta)``.

    Args:
        value: the physical value, > 0 and finite: a python number or sequence
            (stored as float64) or a tensor (its floating dtype and device are kept).
            Shape ``()`` (scalar) or ``(d,)`` (per-axis).
        scale: positive finite scalar, stored as a buffer (same dtype as ``theta``).
        unit: unit label, e.g. ``"N/m"`` (informative only).
        name: parameter name, used in messages and ``repr``.

    Attributes:
        theta: ``nn.Parameter`` of the value's shape, ``log(value / scale)``.
        scale: buffer, shape ``()``.

    Raises:
        ValueError: non-positive, NaN or infinite value (or scale), or more than one dimension.
            Nothing is clamped.
    """

    theta: nn.Parameter
    scale: Tensor

    def __init__(self, value: ValueLike, scale: float | Tensor = 1.0, unit: str = "", name: str = ""):
        super().__init__()
        self.unit = str(unit)
        self.name = str(name)
        label = _label(self.name, self.unit)
        v = _checked_value(value, label)
        s = torch.as_tensor(scale.detach() if isinstance(scale, Tensor) else scale, dtype=v.dtype, device=v.device)
        if s.ndim != 0 or not bool(torch.isfinite(s)) or not bool(s > 0):
            raise ValueError(f"PositiveParameter {label}: scale must be a positive finite scalar, got {s.tolist()}")
        self.theta = nn.Parameter(torch.log(v / s))
        self.register_buffer("scale", s)

    @classmethod
    def from_theta(
        cls, theta: float | Tensor, scale: float | Tensor = 1.0, unit: str = "", name: str = ""
    ) -> PositiveParameter:
        """Build from the unconstrained ``theta`` directly (kept bit-exact, no log/exp round trip).

        Raises ``ValueError`` if ``theta`` is not finite or ``scale * exp(theta)`` overflows.
        """
        t = _as_tensor(theta, _label(name, unit))
        if not bool(torch.isfinite(t).all()):
            raise ValueError(f"PositiveParameter {_label(name, unit)}: theta must be finite, got {t.tolist()}")
        sc = scale.detach() if isinstance(scale, Tensor) else scale
        p = cls(positive(t, torch.as_tensor(sc, dtype=t.dtype, device=t.device)), scale, unit, name)
        with torch.no_grad():
            p.theta.copy_(t)
        return p

    @property
    def value(self) -> Tensor:
        """Physical value ``scale * exp(theta)``, shape ``()`` or ``(d,)``, differentiable in ``theta``."""
        return positive(self.theta, self.scale)

    def theta_of(self, value: ValueLike) -> Tensor:
        """The theta at which this parameter has the physical ``value``: ``log(value / scale)`` in
        theta's dtype and device, shape ``()`` or ``(d,)`` (positive and finite, else ``ValueError``)."""
        v = _checked_value(value, _label(self.name, self.unit)).to(self.theta)
        return torch.log(v / self.scale)

    @property
    def per_axis(self) -> bool:
        """True when the parameter is a per-axis vector ``(d,)``."""
        return self.theta.ndim == 1

    def value_for(self, x: Tensor) -> Tensor:
        """The value cast to ``x``'s dtype/device, checked against a coordinate ``x`` of shape ``(..., d)``.

        Returns a tensor of shape ``()`` or ``(d,)`` that broadcasts against ``x``.

        Raises:
            ValueError: ``x`` has no last axis, or a per-axis parameter has size ``d' != d``.
        """
        if x.ndim == 0:
            raise ValueError(
                f"parameter {_label(self.name, self.unit)}: the coordinate must have shape (..., d), got a scalar"
            )
        if self.per_axis and self.theta.shape[0] != x.shape[-1]:
            raise ValueError(
                f"parameter {_label(self.name, self.unit)} has {self.theta.shape[0]} per-axis values "
                f"but the coordinate has size d={x.shape[-1]}"
            )
        return self.value.to(dtype=x.dtype, device=x.device)

    def __repr__(self) -> str:
        v = self.value.detach().cpu()
        shown = f"{v.item():.6g}" if v.ndim == 0 else "[" + ", ".join(f"{e:.6g}" for e in v.tolist()) + "]"
        unit = f" {self.unit}" if self.unit else ""
        name = f"{self.name}=" if self.name else ""
        return f"PositiveParameter({name}{shown}{unit}, scale={self.scale.item():.6g})"


def as_positive_parameter(
    value: ValueLike | PositiveParameter, scale: float, unit: str, name: str
) -> PositiveParameter:
    """Return ``value`` itself if it is a :class:`PositiveParameter` (shared), else a new one."""
    if isinstance(value, PositiveParameter):
        return value
    return PositiveParameter(value, scale=scale, unit=unit, name=name)


def physical_parameters(module: nn.Module) -> dict[str, PositiveParameter | WeightParameter]:
    """The direct children of ``module`` that are :class:`PositiveParameter` or
    :class:`~torchvm.components.weights.WeightParameter` (a learned element's network), by attribute name."""
    return {n: m for n, m in module.named_children() if isinstance(m, (PositiveParameter, WeightParameter))}


def require_scalar(param: PositiveParameter, owner: str) -> None:
    """Raise ``ValueError`` if ``param`` is per-axis (for isotropic elements)."""
    if param.per_axis:
        raise ValueError(
            f"{owner}: parameter {_label(param.name, param.unit)} must be a scalar (isotropic element), "
            f"got per-axis shape {tuple(param.theta.shape)}"
        )
