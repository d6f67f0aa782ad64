"""Compliant ground contact: a point against a horizontal plane, as a passive element.

:class:`GroundContact` sits on a point coordinate ``z`` (..., 3) (the world position of a foot
point, :class:`~torchvm.coordinates.RobotPoint`) and is both a spring and a damper: the normal
force is Hunt and Crossley's ``N = max(0, k δⁿ + λ δⁿ δ̇)`` with the penetration
``δ = max(0, h − z_z)`` below the ground height ``h``, and the tangential force is regularised
Coulomb friction ``f_t = −μ N v_t / √(|v_t|² + ε²)`` on the sliding velocity ``v_t = ż_xy``.

Energy bookkeeping (what keeps the closed loop's energy audit exact with contacts): the elastic
part ``k δⁿ`` stores ``V = k δⁿ⁺¹/(n + 1)`` (:meth:`energy`); the rest of the normal force,
``D = N − k δⁿ = max(−k δⁿ, λ δⁿ δ̇)``, and the friction dissipate
``P = D δ̇ + μ N |v_t|² / √(|v_t|² + ε²) ≥ 0`` (:meth:`power`): ``D`` has the sign of ``δ̇`` in both
of its cases, so each product is ≥ 0 in floating point too. The power the contact delivers to the
mechanism is ``−dV/dt − P``.

Sign convention (as every element): ``force`` is the force ``F`` the element carries, the
mechanism receives ``−Jᵀ F``; here ``F = −f_c`` with ``f_c = (f_t, N)`` the ground's force on the
point. Everything is tensor arithmetic without branches (``relu``, ``maximum``, ``where`` on safe
arguments), so the element runs on the fast path.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

from ..scenario_buffers import register_scenario_buffer
from .dampers import Damper
from .positive import DAMPING_SCALE, STIFFNESS_SCALE, PositiveParameter, ValueLike, as_positive_parameter, require_scalar
from .springs import Spring

__all__ = ["GroundContact"]


class GroundContact(Spring, Damper):
    """A point against the ground plane ``z = height`` (normal +z).

    Args:
        stiffness: ``k`` [N/mⁿ] of the normal force ``k δⁿ``.
        damping: Hunt–Crossley ``λ`` [N·s/mⁿ⁺¹] (``λ δⁿ δ̇``).
        friction: Coulomb coefficient ``μ``.
        exponent: ``n ≥ 1`` (1.5: Hertz), a python float (not tuned).
        slip_velocity: ``ε > 0`` [m/s], the sliding speed below which friction is viscous.
        height: the ground height [m], a float or one per scenario (B,) (uneven ground under
            each foot is one contact per foot with its own heights).

    The parameters are :class:`PositiveParameter` (scalars); the ground is an environment, so a
    closed loop does not tune them.
    """

    def __init__(
        self,
        stiffness: ValueLike | PositiveParameter,
        damping: ValueLike | PositiveParameter,
        friction: ValueLike | PositiveParameter,
        exponent: float = 1.5,
        slip_velocity: float = 0.01,
        height: float | Tensor = 0.0,
    ):
        super().__init__()
        for name, value in (("exponent", exponent), ("slip_velocity", slip_velocity)):
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"GroundContact: {name} must be a finite number, got {value!r}")
        if exponent < 1.0:
            raise ValueError(f"GroundContact: exponent must be >= 1 (the force's slope is infinite at contact below), got {exponent}")
        if slip_velocity <= 0.0:
            raise ValueError(f"GroundContact: slip_velocity must be > 0, got {slip_velocity}")
        self.exponent = float(exponent)
        self.slip_velocity = float(slip_velocity)
        self.stiffness = as_positive_parameter(stiffness, STIFFNESS_SCALE, f"N/m^{self.exponent:g}", "contact stiffness")
        self.damping = as_positive_parameter(damping, DAMPING_SCALE, f"N·s/m^{self.exponent + 1:g}", "contact damping")
        self.friction = as_positive_parameter(friction, 1.0, "", "friction coefficient")
        for p in (self.stiffness, self.damping, self.friction):
            require_scalar(p, "GroundContact")
        h = torch.as_tensor(height, dtype=torch.float64).clone()
        if h.ndim > 1 or not bool(torch.isfinite(h).all()):
            raise ValueError(f"GroundContact: height must be a finite number or one per scenario (B,), got {h.tolist()}")
        if h.ndim == 1:
            register_scenario_buffer(self, "height", h)
        else:
            self.register_buffer("height", h)

    def _normal(self, z: Tensor, zd: Tensor | None):
        """``(δⁿ, k δⁿ, D, δ̇)`` (...,) each; ``D`` and ``δ̇`` are ``None`` without ``zd``."""
        if z.shape[-1:] != (3,):
            raise ValueError(f"GroundContact: the coordinate must be a point (..., 3), got {tuple(z.shape)}")
        h = self.height.to(z)
        delta = torch.relu(h - z[..., 2])
        dn = delta if self.exponent == 1.0 else delta.pow(self.exponent)
        elastic = self.stiffness.value_for(z) * dn
        if zd is None:
            return dn, elastic, None, None
        rate = -zd[..., 2]
        viscous = torch.maximum(-elastic, self.damping.value_for(zd) * dn * rate)
        return dn, elastic, viscous, rate

    def _tangential(self, zd: Tensor, normal: Tensor) -> tuple[Tensor, Tensor]:
        """``(f_t (..., 2), |v_t|²/√(|v_t|² + ε²) (...,))``."""
        vt = zd[..., :2]
        s2 = (vt * vt).sum(-1)
        inv = torch.rsqrt(s2 + self.slip_velocity**2)
        return -(self.friction.value_for(zd) * normal * inv).unsqueeze(-1) * vt, s2 * inv

    def force(self, z: Tensor, zd: Tensor) -> Tensor:
        """``F = −f_c`` (..., 3): minus the ground's force on the point."""
        _, elastic, viscous, _ = self._normal(z, zd)
        normal = elastic + viscous  # = max(0, k δⁿ + λ δⁿ δ̇)
        ft, _ = self._tangential(zd, normal)
        return -torch.cat((ft, normal.unsqueeze(-1)), -1)

    def energy(self, z: Tensor) -> Tensor:
        """``k δⁿ⁺¹ / (n + 1)`` (...,)."""
        dn, elastic, _, _ = self._normal(z, None)
        delta = torch.relu(self.height.to(z) - z[..., 2])
        return elastic * delta / (self.exponent + 1.0)

    def power(self, z: Tensor, zd: Tensor) -> Tensor:
        """Dissipated power ``D δ̇ + μ N |v_t|²/√(|v_t|² + ε²) ≥ 0`` (...,)."""
        _, elastic, viscous, rate = self._normal(z, zd)
        normal = elastic + viscous
        _, slide = self._tangential(zd, normal)
        return viscous * rate + self.friction.value_for(zd) * normal * slide

    def normal_force(self, z: Tensor, zd: Tensor) -> Tensor:
        """The ground's normal force ``N ≥ 0`` on the point (...,)."""
        _, elastic, viscous, _ = self._normal(z, zd)
        return elastic + viscous

    def extra_repr(self) -> str:
        return f"exponent={self.exponent:g}, slip_velocity={self.slip_velocity:g}"
