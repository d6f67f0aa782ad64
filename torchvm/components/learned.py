"""Learned virtual elements, passive by construction: a spring with a learned convex potential and
a damper with a learned damping matrix (the paper's future work: networks at chosen points of the
mechanism).

Both keep a linear element as their base, with its positive parameter (``stiffness``, ``damping``,
tuned and soft-limited like any other), and add a network whose weights are one
:class:`~torchvm.components.weights.WeightParameter` (``network``). Shapes and signs are those of
every spring and damper (:mod:`torchvm.components.springs`, :mod:`~torchvm.components.dampers`):
``z``, ``zd`` are ``(..., d)``, the force ``F`` is ``(..., d)`` and acts on the mechanism as
``−Jᵀ F``. The code is tensor arithmetic only (no Python branch on values), so the fast path traces
it; its dense layers become loops over the weights.

**LearnedSpring.** ``V(z) = ½ k ‖z‖² + k₀ ℓ² ψ(z / ℓ)`` with ``ψ(u) = φ(u) − φ(0) − ∇φ(0)ᵀu`` and
``φ`` an input-convex network (Amos et al., 2017)::

    h₁ = s(W₀ u + b₀),   h_{l+1} = s(U_l⁺ h_l + W_l u + b_l),   φ(u) = c⁺ᵀ h_L,

``s(x) = max(x, 0) + log1p(e^{−|x|})`` (softplus, convex and non-decreasing, ``s' = σ``),
``U_l⁺ = U_l ⊙ U_l`` and ``c⁺ = c ⊙ c`` element-wise non-negative (squares: one operation per weight
and its derivative, where a softplus of every weight would be five, evaluated at every step on the
fast path).

*Proof that V ≥ 0, V(0) = 0 and that the spring is conservative.* ``h₁`` is convex in ``u`` (a convex
non-decreasing function of an affine one); if ``h_l`` is convex, ``U⁺h_l + W u + b`` is convex (a
non-negative combination plus an affine term) and so is ``h_{l+1}``; hence ``φ`` is convex. For a
differentiable convex ``φ``, ``φ(u) ≥ φ(0) + ∇φ(0)ᵀu`` (its tangent plane at 0 lies below it), so
``ψ ≥ 0`` and ``ψ(0) = 0``; with ``k > 0``, ``V(z) ≥ ½ k ‖z‖² > 0`` for ``z ≠ 0`` and ``V(0) = 0``.
The force is the exact gradient ``F = ∂V/∂z = k z + k₀ ℓ (∇φ(z/ℓ) − ∇φ(0))``, written out by the
chain rule (:meth:`LearnedSpring.force`), so the spring is conservative (lossless). Convexity also
makes it restoring everywhere: ``V(0) ≥ V(z) − Fᵀz`` gives ``Fᵀz ≥ V(z) > 0`` for ``z ≠ 0``, so its
only equilibrium is ``z = 0``.

*In floating point* ψ is computed as a sum of non-negative terms, so ``V ≥ 0`` holds exactly and
``V(0) = 0`` exactly: with ``R_l(u) = h_l(u) − h_l(0) − ∇h_l(0) u ≥ 0`` (each convex ``h_l`` above its
tangent plane), ``R₁ = D(a₁(0), W₀u)`` and ``R_{l+1} = D(a_{l+1}(0), a_{l+1}(u) − a_{l+1}(0)) +
σ(a_{l+1}(0)) ⊙ U_l⁺ R_l``, ``ψ = c⁺ᵀ R_L``, where ``D(a, δ) = s(a + δ) − s(a) − σ(a) δ ≥ 0`` is the
softplus' Bregman divergence (:func:`softplus_bregman`, evaluated without cancellation).
The changes ``δ_l = a_l(u) − a_l(0)`` and the force's ``∇φ(u) − ∇φ(0)`` are likewise propagated as
differences (:func:`softplus_difference`, :func:`sigmoid_difference`), never as a subtraction of two
nearly equal values, so at a small ``z`` the network's share of ``V`` and of ``F`` is kept to relative
rounding accuracy and the two stay consistent (``Fᵀz ≥ V(z)``, the convexity bound, holds in floating
point) even with saturated units.

**LearnedDamper.** ``F = D(z, ż) ż`` with ``D = c [(1 − δ) A Aᵀ + δ I]`` and ``A = I + N(z/ℓ, ż/v)``,
``N`` a tanh network giving a ``d × d`` matrix. That is ``D = L Lᵀ + εI`` with ``L = √(c(1 − δ)) A``
and ``ε = δ c > 0``, so ``D`` is symmetric positive definite and the dissipated power
``żᵀ F = c [(1 − δ) ‖Aᵀż‖² + δ ‖ż‖²] ≥ δ c ‖ż‖² ≥ 0`` (computed as that sum of squares).

**Starting at the linear element.** The damper's output layer starts at zero: ``N = 0``, ``D = c I``
exactly, the linear damper. The spring's output weights ``c⁺ = c²`` start at ``init_scale / h_L``
(not at zero, where their gradient would vanish), so the network's share of the stiffness starts at
about ``init_scale`` of ``k₀``: the learned spring is the linear one plus a small convex correction.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields

import torch
import torch.nn.functional as nnf
from torch import Tensor

from .dampers import Damper
from .positive import DAMPING_SCALE, STIFFNESS_SCALE, PositiveParameter, ValueLike, as_positive_parameter
from .springs import Spring
from .weights import WeightParameter

__all__ = ["LearnedSpring", "LearnedDamper", "LearnedOptions", "softplus", "softplus_bregman", "softplus_difference",
           "sigmoid_difference"]

#: ``|δ|`` below which :func:`softplus_bregman` uses its Taylor series (truncation ~1e-11 relative)
#: and above which the ``expm1`` form (relative rounding ~ 2 eps / |δ| ≤ 5e-13).
_SERIES = 1e-3
#: ``|δ|`` above which :func:`softplus_bregman` uses the log-sum-exp form (``expm1`` would overflow).
_LARGE = 30.0
#: ``−|a|`` below which :func:`softplus_bregman` works with ``log σ(−|a|)`` (``σ`` below ``2·10⁻²²``).
_TAIL = 50.0


def softplus(x: Tensor) -> Tensor:
    """``log(1 + eˣ) = max(x, 0) + log1p(e^{−|x|})``: exact for every ``x`` (no threshold), derivative ``σ(x)``."""
    return torch.relu(x) + torch.log1p(torch.exp(-x.abs()))


def softplus_bregman(a: Tensor, delta: Tensor) -> Tensor:
    """``D(a, δ) = s(a + δ) − s(a) − σ(a) δ ≥ 0`` (element-wise), the Bregman divergence of softplus,
    ``≥ 0`` and ``= 0`` at ``δ = 0`` exactly in floating point.

    ``D(a, δ) = D(−a, −δ)`` (as ``s(x) = x + s(−x)``), so it is evaluated at ``b = −|a| ≤ 0`` and
    ``e = ∓δ``, where ``p = σ(b) ≤ ½``, ``q = σ(−b)`` and ``log p = −s(−b)`` is exact even where ``p``
    underflows. ``D = log(q e^{−pe} + p e^{qe})`` (≥ 0 by the weighted AM–GM inequality), evaluated as
    ``log1p(q·expm1(−pe) + p·expm1(qe))`` for ``10⁻³ ≤ |e| ≤ 30`` (both terms scale with ``pq|e|``, so
    the sum keeps its relative accuracy), as the log-sum-exp of ``(log q − pe, log p + qe)`` above,
    and by its Taylor series ``pq e² (½ + (q − p) e / 6 + (1 − 6pq) e² / 24)`` below. In the tail
    ``b < −50`` (``p < 2·10⁻²², where it may underflow``) the middle range is
    ``s(log p + log(expm1(e) − e))`` (``D = p (eᵉ − 1 − e)`` to relative ``~p|e|``) and the
    log-sum-exp takes ``log q − pe = −p (1 + e)`` in log space. A last ``max(·, 0)`` only removes what
    rounding could leave below 0."""
    b = -a.abs()
    e = torch.where(a > 0, -delta, delta)
    p, q, log_p = torch.sigmoid(b), torch.sigmoid(-b), -softplus(-b)
    size = e.abs()
    small, large, tail = size < _SERIES, size > _LARGE, b < -_TAIL
    es = torch.where(small, e, torch.zeros_like(e))
    series = p * q * es * es * (0.5 + es * ((q - p) / 6.0 + es * (1.0 - 6.0 * p * q) / 24.0))
    em = torch.where(small | large, torch.ones_like(e), e)
    middle = torch.where(tail, softplus(log_p + torch.log(torch.expm1(em) - em)),
                         torch.log1p(q * torch.expm1(-p * em) + p * torch.expm1(q * em)))
    el = torch.where(large, e, torch.full_like(e, 2 * _LARGE))
    one_plus = 1.0 + el  # |1 + e| ≥ 2 _LARGE − 1 > 0 where it is used
    tiny = torch.exp(log_p + torch.log(one_plus.abs()))  # p |1 + e|
    a1 = torch.where(tail, torch.where(one_plus > 0, -tiny, tiny), -softplus(b) - p * el)
    a2 = log_p + q * el
    far = torch.maximum(a1, a2) + torch.log1p(torch.exp(-(a1 - a2).abs()))
    return torch.clamp_min(torch.where(small, series, torch.where(large, far, middle)), 0.0)


def softplus_difference(a: Tensor, delta: Tensor) -> Tensor:
    """``s(a + δ) − s(a)`` (element-wise) without cancellation: ``log1p(expm1(δ) σ(a))`` for ``|δ| ≤ 1``;
    above, ``δ + s(−a − δ) − s(−a)`` for ``a > 0`` (``s(x) = x + s(−x)``) and the plain difference for
    ``a ≤ 0`` (both terms small and exact)."""
    b = a + delta
    near = torch.log1p(torch.expm1(delta.clamp(-1.0, 1.0)) * torch.sigmoid(a))
    far = torch.where(a > 0, delta + (softplus(-b) - softplus(-a)), softplus(b) - softplus(a))
    return torch.where(delta.abs() <= 1.0, near, far)


def sigmoid_difference(a: Tensor, delta: Tensor) -> Tensor:
    """``σ(a + δ) − σ(a)`` (element-wise) without cancellation: ``expm1(δ) σ(a) σ(−a − δ)`` for
    ``|δ| ≤ 1``; above, ``σ(−a) − σ(−a − δ)`` for ``a > 0`` and the plain difference for ``a ≤ 0`` (the
    terms that are not near 1)."""
    d = delta.clamp(-1.0, 1.0)
    b = a + delta
    near = torch.expm1(d) * torch.sigmoid(a) * torch.sigmoid(-(a + d))
    far = torch.where(a > 0, torch.sigmoid(-a) - torch.sigmoid(-b), torch.sigmoid(b) - torch.sigmoid(a))
    return torch.where(delta.abs() <= 1.0, near, far)


#: The widest hidden layer a learned element takes (a 4096 × 4096 layer holds 16.8 M weights).
MAX_WIDTH = 4096


def _hidden(hidden: Sequence[int], owner: str) -> tuple[int, ...]:
    sizes = tuple(hidden)
    if not sizes or any(isinstance(h, bool) or not isinstance(h, int) or not 1 <= h <= MAX_WIDTH for h in sizes):
        raise ValueError(f"{owner}: hidden must be a non-empty list of layer sizes in [1, {MAX_WIDTH}], got {list(sizes)}")
    return sizes


def _dim(dim, owner: str) -> int:
    if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
        raise ValueError(f"{owner}: dim must be an integer >= 1, got {dim!r}")
    return dim


def _scalar(parameter: PositiveParameter, owner: str, what: str) -> PositiveParameter:
    if parameter.per_axis:
        raise ValueError(f"{owner}: the linear {what} must be a scalar")
    return parameter


def _positive_float(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not (math.isfinite(value) and value > 0):
        raise ValueError(f"{what}: must be a finite number > 0, got {value!r}")
    return float(value)


class _Layout:
    """Named blocks of a flat weight vector: ``[(name, shape)]`` in order."""

    def __init__(self, blocks: list[tuple[str, tuple[int, ...]]]):
        self.blocks = blocks
        self.size = sum(math.prod(s) for _, s in blocks)

    def split(self, theta: Tensor) -> dict[str, Tensor]:
        out, offset = {}, 0
        for name, shape in self.blocks:
            n = math.prod(shape)
            out[name] = theta[offset : offset + n].reshape(shape)
            offset += n
        return out


class LearnedSpring(Spring):
    """A spring with a learned convex potential (module docstring: ``V``, ``F`` and the proofs).

    Args:
        stiffness: the linear part ``k > 0`` [N/m] (scalar; scale 1, ``k = exp θ``).
        dim: the size ``d`` of the coordinate.
        hidden: the input-convex network's layer sizes (e.g. ``(32, 32)``).
        length_scale: ``ℓ > 0``, the extension [m] over which the network's shape varies (its input is ``z/ℓ``).
        reference_stiffness: ``k₀ > 0`` [N/m], the unit of the network's stiffness (a constant;
            default: the initial ``k``).
        init_scale: ``> 0``, the network's initial share of the stiffness (output weights ``init_scale / h_L``).
        seed: seeds the initial weights.
        name: the label of the weights (``network``).

    Attributes: ``stiffness`` (:class:`PositiveParameter`), ``network`` (:class:`WeightParameter`, flat).
    """

    def __init__(self, stiffness: ValueLike | PositiveParameter, dim: int, hidden: Sequence[int] = (32, 32),
                 length_scale: float = 1.0, reference_stiffness: float | None = None, init_scale: float = 1e-2,
                 seed: int = 0, name: str = ""):
        super().__init__()
        self.stiffness = _scalar(as_positive_parameter(stiffness, STIFFNESS_SCALE, "N/m", "stiffness"),
                                 "LearnedSpring", "stiffness")
        self.dim, self.hidden = _dim(dim, "LearnedSpring"), _hidden(hidden, "LearnedSpring")
        self.length_scale = _positive_float(length_scale, "LearnedSpring.length_scale")
        k0 = float(self.stiffness.value.detach()) if reference_stiffness is None else reference_stiffness
        self.reference_stiffness = _positive_float(k0, "LearnedSpring.reference_stiffness")
        init_scale = _positive_float(init_scale, "LearnedSpring.init_scale")
        blocks = [("W0", (self.hidden[0], dim)), ("b0", (self.hidden[0],))]
        for l, (h_in, h_out) in enumerate(zip(self.hidden, self.hidden[1:]), 1):
            blocks += [(f"U{l}", (h_out, h_in)), (f"W{l}", (h_out, dim)), (f"b{l}", (h_out,))]
        blocks.append(("c", (self.hidden[-1],)))
        self.layout = _Layout(blocks)
        g = torch.Generator().manual_seed(int(seed))
        init = {}
        for block, shape in blocks:
            r = torch.randn(shape, generator=g, dtype=torch.float64)
            if block.startswith("W"):
                init[block] = r / math.sqrt(dim)
            elif block.startswith("b"):
                init[block] = 0.5 * r
            elif block.startswith("U"):  # U² ≈ 1/h_in: the hidden sums stay of order one
                init[block] = (1.0 + 0.1 * r) / math.sqrt(shape[1])
            else:
                init[block] = torch.full(shape, math.sqrt(init_scale / shape[0]), dtype=torch.float64)
        theta = torch.cat([init[b].reshape(-1) for b, _ in blocks]).to(self.stiffness.theta)
        self.network = WeightParameter(theta, name or "spring network")

    def _weights(self) -> dict[str, Tensor]:
        return self.layout.split(self.network.theta)

    def _differences(self, w: dict[str, Tensor], u: Tensor) -> tuple[list[Tensor], list[Tensor]]:
        """The pre-activations ``a_l(0)`` (evaluated on zeros of ``u``'s shape) and their changes
        ``δ_l = a_l(u) − a_l(0)`` (..., h_l), the changes propagated as differences (``δ₁ = W₀u``,
        ``δ_{l+1} = U⁺ (s(a_l(0) + δ_l) − s(a_l(0))) + W_l u``, :func:`softplus_difference`), so that a
        small ``u`` is not lost against large pre-activations and ``δ = 0`` exactly at ``u = 0``."""
        zero = torch.zeros_like(u)
        a0 = [nnf.linear(zero, w["W0"], w["b0"])]
        delta = [nnf.linear(u, w["W0"])]
        for l in range(1, len(self.hidden)):
            U = w[f"U{l}"] * w[f"U{l}"]
            a0.append(nnf.linear(softplus(a0[-1]), U) + nnf.linear(zero, w[f"W{l}"], w[f"b{l}"]))
            delta.append(nnf.linear(softplus_difference(a0[-2], delta[-1]), U) + nnf.linear(u, w[f"W{l}"]))
        return a0, delta

    def _gradient_change(self, w: dict[str, Tensor], a0: list[Tensor], delta: list[Tensor]) -> Tensor:
        """``∇φ(u) − ∇φ(0)`` (..., d): the reverse-mode chain rule written by hand on the differences
        (``g = g₀ + Δg`` at every layer, ``Δσ`` by :func:`sigmoid_difference`), so the force keeps the
        network's share at small ``u`` where ``∇φ(u)`` and ``∇φ(0)`` agree to many digits."""
        c2 = w["c"] * w["c"]
        top = len(self.hidden) - 1
        g0, dg = c2 * torch.sigmoid(a0[top]), c2 * sigmoid_difference(a0[top], delta[top])
        change = None
        for l in range(top, 0, -1):
            term = dg @ w[f"W{l}"]
            change = term if change is None else change + term
            U = w[f"U{l}"] * w[f"U{l}"]
            sigma_u = torch.sigmoid(a0[l - 1] + delta[l - 1])
            dg = (dg @ U) * sigma_u + (g0 @ U) * sigmoid_difference(a0[l - 1], delta[l - 1])
            g0 = (g0 @ U) * torch.sigmoid(a0[l - 1])
        term = dg @ w["W0"]
        return term if change is None else change + term

    def _check(self, z: Tensor) -> None:
        if z.ndim == 0 or z.shape[-1] != self.dim:
            raise ValueError(f"LearnedSpring: z must have shape (..., {self.dim}), got {tuple(z.shape)}")

    def force(self, z: Tensor) -> Tensor:
        """``F = k z + k₀ ℓ (∇φ(z/ℓ) − ∇φ(0))``, shape ``(..., d)``."""
        self._check(z)
        w = {n: t.to(z) for n, t in self._weights().items()}
        u = z / self.length_scale
        change = self._gradient_change(w, *self._differences(w, u))
        return self.stiffness.value_for(z) * z + (self.reference_stiffness * self.length_scale) * change

    def network_potential(self, u: Tensor) -> Tensor:
        """``ψ(u) ≥ 0`` (...,) at normalised extensions ``u = z/ℓ`` (..., d), as the sum of non-negative
        terms of the module docstring."""
        w = {n: t.to(u) for n, t in self._weights().items()}
        a0, delta = self._differences(w, u)
        R = softplus_bregman(a0[0], delta[0])
        for l in range(1, len(self.hidden)):
            U = w[f"U{l}"] * w[f"U{l}"]
            R = softplus_bregman(a0[l], delta[l]) + torch.sigmoid(a0[l]) * nnf.linear(R, U)
        return (R * (w["c"] * w["c"])).sum(-1)

    def energy(self, z: Tensor) -> Tensor:
        """``V(z) = ½ k ‖z‖² + k₀ ℓ² ψ(z/ℓ) ≥ 0``, shape ``(...)``."""
        self._check(z)
        linear = 0.5 * self.stiffness.value_for(z) * (z * z).sum(-1)
        return linear + (self.reference_stiffness * self.length_scale**2) * self.network_potential(z / self.length_scale)

    def extra_repr(self) -> str:
        return f"dim={self.dim}, hidden={list(self.hidden)}, length_scale={self.length_scale:g}, weights={self.layout.size}"


class LearnedDamper(Damper):
    """A damper with a learned damping matrix ``D(z, ż) = c [(1 − δ) A Aᵀ + δ I]``, ``A = I + N(z/ℓ, ż/v)``
    (module docstring: the proof that ``żᵀF ≥ δ c ‖ż‖²``).

    Args:
        damping: the linear part ``c > 0`` [N s/m] (scalar; scale 1/100).
        dim: the size ``d`` of the coordinate.
        hidden: the tanh network's layer sizes (input ``2d``: ``z/ℓ`` and ``ż/v``; output ``d²``: ``N`` row by row).
        length_scale: ``ℓ > 0`` [m or rad]; velocity_scale: ``v > 0`` [m/s or rad/s].
        floor: ``δ`` in ``(0, 1)``: the damping never falls below ``δ c`` in any direction.
        seed: seeds the hidden layers' initial weights (the output layer starts at zero: ``D = c I``).
        name: the label of the weights (``network``).
    """

    def __init__(self, damping: ValueLike | PositiveParameter, dim: int, hidden: Sequence[int] = (32, 32),
                 length_scale: float = 1.0, velocity_scale: float = 1.0, floor: float = 0.01, seed: int = 0,
                 name: str = ""):
        super().__init__()
        self.damping = _scalar(as_positive_parameter(damping, DAMPING_SCALE, "N s/m", "damping"),
                               "LearnedDamper", "damping")
        self.dim, self.hidden = _dim(dim, "LearnedDamper"), _hidden(hidden, "LearnedDamper")
        self.length_scale = _positive_float(length_scale, "LearnedDamper.length_scale")
        self.velocity_scale = _positive_float(velocity_scale, "LearnedDamper.velocity_scale")
        if isinstance(floor, bool) or not isinstance(floor, (int, float)) or not 0 < floor < 1:
            raise ValueError(f"LearnedDamper.floor: must be in (0, 1), got {floor!r}")
        self.floor = float(floor)
        sizes = (2 * dim, *self.hidden, dim * dim)
        blocks = []
        for l, (n_in, n_out) in enumerate(zip(sizes, sizes[1:])):
            blocks += [(f"W{l}", (n_out, n_in)), (f"b{l}", (n_out,))]
        self.layout = _Layout(blocks)
        g = torch.Generator().manual_seed(int(seed))
        last = len(sizes) - 2
        parts = []
        for block, shape in blocks:
            if block == f"W{last}" or block == f"b{last}":
                parts.append(torch.zeros(math.prod(shape), dtype=torch.float64))
            elif block.startswith("W"):
                parts.append((torch.randn(shape, generator=g, dtype=torch.float64) / math.sqrt(shape[1])).reshape(-1))
            else:
                parts.append(torch.zeros(shape[0], dtype=torch.float64))
        self.network = WeightParameter(torch.cat(parts).to(self.damping.theta), name or "damper network")

    def factor(self, z: Tensor, zd: Tensor) -> Tensor:
        """``A = I + N(z/ℓ, ż/v)``, shape ``(..., d, d)``."""
        if z.ndim == 0 or zd.ndim == 0 or z.shape[-1] != self.dim or zd.shape[-1] != self.dim:
            raise ValueError(f"LearnedDamper: z and zd must have shape (..., {self.dim}), got {tuple(z.shape)} "
                             f"and {tuple(zd.shape)}")
        w = {n: t.to(zd) for n, t in self.layout.split(self.network.theta).items()}
        batch = torch.broadcast_shapes(z.shape[:-1], zd.shape[:-1])
        h = torch.cat([(z / self.length_scale).expand(*batch, self.dim), (zd / self.velocity_scale).expand(*batch, self.dim)], -1)
        layers = len(self.hidden)
        for l in range(layers):
            h = torch.tanh(nnf.linear(h, w[f"W{l}"], w[f"b{l}"]))
        N = nnf.linear(h, w[f"W{layers}"], w[f"b{layers}"]).reshape(*batch, self.dim, self.dim)
        return N + torch.eye(self.dim, dtype=zd.dtype, device=zd.device)

    def _parts(self, z: Tensor, zd: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """``(A, m = Aᵀż, c)``."""
        A = self.factor(z, zd)
        m = (A * zd.unsqueeze(-1)).sum(-2)
        return A, m, self.damping.value_for(zd)

    def force(self, z: Tensor, zd: Tensor) -> Tensor:
        """``F = c [(1 − δ) A (Aᵀż) + δ ż]``, shape ``(..., d)``."""
        A, m, c = self._parts(z, zd)
        return c * ((1.0 - self.floor) * (A * m.unsqueeze(-2)).sum(-1) + self.floor * zd)

    def power(self, z: Tensor, zd: Tensor) -> Tensor:
        """``żᵀF = c [(1 − δ) ‖Aᵀż‖² + δ ‖ż‖²] ≥ 0`` (a sum of squares), shape ``(...)``."""
        _, m, c = self._parts(z, zd)
        return c * ((1.0 - self.floor) * (m * m).sum(-1) + self.floor * (zd * zd).sum(-1))

    def matrix(self, z: Tensor, zd: Tensor) -> Tensor:
        """The damping matrix ``D (..., d, d)`` (symmetric positive definite)."""
        A, _, c = self._parts(z, zd)
        eye = torch.eye(self.dim, dtype=zd.dtype, device=zd.device)
        return c * ((1.0 - self.floor) * A @ A.transpose(-1, -2) + self.floor * eye)

    def extra_repr(self) -> str:
        return (f"dim={self.dim}, hidden={list(self.hidden)}, length_scale={self.length_scale:g}, "
                f"velocity_scale={self.velocity_scale:g}, floor={self.floor:g}, weights={self.layout.size}")


@dataclass(frozen=True)
class LearnedOptions:
    """How a system factory builds a learned element in place of a linear one (the ``learned``
    option of ``system=pd_cart`` and ``system=laparoscopy``: ``{component: {key: value}}``).

    Attributes:
        hidden: the network's layer sizes.
        length_scale: ``ℓ``, the scale of ``z`` [m or rad] the network sees (``z/ℓ``).
        velocity_scale: ``v``, the scale of ``ż`` (dampers).
        init_scale: the spring network's initial share of the stiffness (springs).
        floor: ``δ``, the damper's least damping as a fraction of its linear part (dampers).
        seed: seeds the initial weights.
    """

    hidden: tuple[int, ...] = (32, 32)
    length_scale: float = 1.0
    velocity_scale: float = 1.0
    init_scale: float = 1e-2
    floor: float = 0.01
    seed: int = 0

    @classmethod
    def parse(cls, where: str, options) -> LearnedOptions:
        """From a mapping of a run configuration; ``ValueError`` naming ``where.key`` for an unknown key
        or a bad value."""
        if options is None:
            options = {}
        if not isinstance(options, Mapping):
            raise ValueError(f"{where}: must be a mapping of options, got {options!r}")
        known = [f.name for f in fields(cls)]
        for key in options:
            if key not in known:
                raise ValueError(f"{where}.{key}: unknown option (options: {', '.join(known)})")
        values = dict(options)
        if "hidden" in values:
            if not isinstance(values["hidden"], (list, tuple)):
                raise ValueError(f"{where}.hidden: must be a list of layer sizes, got {values['hidden']!r}")
            values["hidden"] = tuple(values["hidden"])
        opts = cls(**values)
        try:
            _hidden(opts.hidden, "hidden")
            for name in ("length_scale", "velocity_scale", "init_scale"):
                _positive_float(getattr(opts, name), name)
            if isinstance(opts.floor, bool) or not isinstance(opts.floor, (int, float)) or not 0 < opts.floor < 1:
                raise ValueError(f"floor: must be in (0, 1), got {opts.floor!r}")
            if isinstance(opts.seed, bool) or not isinstance(opts.seed, int) or not 0 <= opts.seed < 2**63:
                raise ValueError(f"seed: must be an integer in [0, 2**63), got {opts.seed!r}")
        except ValueError as exc:
            raise ValueError(f"{where}.{exc}") from None
        return opts

    def spring(self, stiffness: PositiveParameter, dim: int, name: str = "") -> LearnedSpring:
        """The learned spring with this linear ``stiffness`` on a coordinate of size ``dim``."""
        return LearnedSpring(stiffness, dim, self.hidden, self.length_scale, init_scale=self.init_scale, seed=self.seed,
                             name=name)

    def damper(self, damping: PositiveParameter, dim: int, name: str = "") -> LearnedDamper:
        """The learned damper with this linear ``damping`` on a coordinate of size ``dim``."""
        return LearnedDamper(damping, dim, self.hidden, self.length_scale, self.velocity_scale, self.floor, self.seed, name)
