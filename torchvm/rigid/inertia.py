"""Physically consistent inertial parameters: the log-Cholesky map of Rucker & Wensing (2022).

A body's dynamic parameters ``π = [m, h, I]`` (:mod:`torchvm.rigid.regressor` order; ``h = m c``,
``I`` about the body origin) are physically consistent — the body is a positive mass
distribution — exactly when its *pseudo-inertia*::

    J = [[Σ, h], [hᵀ, m]],   Σ = ½ tr(I) 1 − I   (the second moment of the mass about the origin)

is positive definite (then ``m > 0`` and the rotational inertia about the centre of mass satisfies
the triangle inequalities strictly). Its log-Cholesky parameters ``θ = (α, d₁, d₂, d₃, s₁₂, s₂₃,
s₁₃, t₁, t₂, t₃)`` (10,) give ``J = U Uᵀ`` with the upper-triangular::

    U = e^α [[e^d₁, s₁₂, s₁₃, t₁],
             [0,    e^d₂, s₂₃, t₂],
             [0,    0,    e^d₃, t₃],
             [0,    0,    0,    1 ]]

so every ``θ`` in R¹⁰ is a consistent body and every consistent body has one ``θ`` (the map is a
diffeomorphism): a fit in ``θ`` is unconstrained and stays physical, with ``m = e^{2α}`` and
``c = t``. The parameter order is Pinocchio's (``pinocchio.LogCholeskyParameters``), against
which the tests check it.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .regressor import sym3

__all__ = ["pseudo_inertia", "from_pseudo_inertia", "from_log_cholesky", "to_log_cholesky", "consistency"]


def pseudo_inertia(pi: Tensor) -> Tensor:
    """``J`` (..., 4, 4) of dynamic parameters ``π`` (..., 10)."""
    m, h, I = pi[..., 0], pi[..., 1:4], sym3(pi[..., 4:])
    eye = torch.eye(3, dtype=pi.dtype, device=pi.device)
    Sigma = 0.5 * torch.diagonal(I, dim1=-2, dim2=-1).sum(-1)[..., None, None] * eye - I
    top = torch.cat((Sigma, h.unsqueeze(-1)), -1)
    bottom = torch.cat((h, m.unsqueeze(-1)), -1).unsqueeze(-2)
    return torch.cat((top, bottom), -2)


def from_pseudo_inertia(J: Tensor) -> Tensor:
    """``π`` (..., 10) of a pseudo-inertia ``J`` (..., 4, 4)."""
    Sigma, h, m = J[..., :3, :3], J[..., :3, 3], J[..., 3, 3]
    eye = torch.eye(3, dtype=J.dtype, device=J.device)
    I = torch.diagonal(Sigma, dim1=-2, dim2=-1).sum(-1)[..., None, None] * eye - Sigma
    return torch.cat((m.unsqueeze(-1), h, I[..., 0, 0:1], I[..., 0, 1:2], I[..., 1, 1:2], I[..., 0, 2:3],
                      I[..., 1, 2:3], I[..., 2, 2:3]), -1)


def _upper(theta: Tensor) -> Tensor:
    alpha, d1, d2, d3, s12, s23, s13, t1, t2, t3 = theta.unbind(-1)
    zero, one = torch.zeros_like(alpha), torch.ones_like(alpha)
    rows = (torch.stack((d1.exp(), s12, s13, t1), -1), torch.stack((zero, d2.exp(), s23, t2), -1),
            torch.stack((zero, zero, d3.exp(), t3), -1), torch.stack((zero, zero, zero, one), -1))
    return alpha.exp()[..., None, None] * torch.stack(rows, -2)


def from_log_cholesky(theta: Tensor) -> Tensor:
    """Dynamic parameters ``π`` (..., 10) of log-Cholesky parameters ``θ`` (..., 10); differentiable."""
    U = _upper(theta)
    return from_pseudo_inertia(U @ U.transpose(-1, -2))


def to_log_cholesky(pi: Tensor) -> Tensor:
    """The log-Cholesky parameters ``θ`` (..., 10) of consistent dynamic parameters ``π`` (..., 10);
    raises ``ValueError`` where ``π`` is not physically consistent (its pseudo-inertia is not
    positive definite)."""
    J = pseudo_inertia(pi)
    flip = torch.flip(torch.eye(4, dtype=pi.dtype, device=pi.device), (0,))
    L, info = torch.linalg.cholesky_ex(flip @ J @ flip)  # J = U Uᵀ with U = flip L flip (upper)
    if bool((info != 0).any()):
        raise ValueError("to_log_cholesky: the parameters are not physically consistent (pseudo-inertia not "
                         "positive definite)")
    U = flip @ L @ flip
    scale = U[..., 3, 3]
    V = U / scale[..., None, None]
    return torch.stack((scale.log(), V[..., 0, 0].log(), V[..., 1, 1].log(), V[..., 2, 2].log(), V[..., 0, 1],
                        V[..., 1, 2], V[..., 0, 2], V[..., 0, 3], V[..., 1, 3], V[..., 2, 3]), -1)


def consistency(pi: Tensor) -> dict[str, Tensor]:
    """How physical dynamic parameters ``π`` (..., 10) are: ``mass``, the smallest eigenvalue of the
    pseudo-inertia ``J`` (``min_eig``, > 0 iff consistent) and the triangle-inequality margins
    ``I_a + I_b − I_c`` of the principal inertias about the centre of mass (``triangle``, (..., 3)),
    each ≥ 0 for a consistent body."""
    from .regressor import inertias_of

    J = pseudo_inertia(pi)
    flat = pi.reshape(-1, 10)
    inert = inertias_of(flat)
    principal = torch.linalg.eigvalsh(inert.inertia)  # (N, 3), ascending
    a, b, c = principal.unbind(-1)
    triangle = torch.stack((a + b - c, a + c - b, b + c - a), -1).reshape(*pi.shape[:-1], 3)
    return {"mass": pi[..., 0], "min_eig": torch.linalg.eigvalsh(J)[..., 0], "triangle": triangle}
