"""Soft limits on the local stiffness and damping of learned elements, over the states the rollouts visit.

A linear spring's stiffness is one number, and the paper's soft limits bound it (3 000 N/m, 30 N·s/m:
what the actuators can carry). A learned element's force is nonlinear; what the same limit bounds
for it is its *local* rate: the stiffness ``K(z) = ∂F/∂z`` of a spring, the damping ``D(z, ż) = ∂F/∂ż``
of a damper, through the largest eigenvalue of its symmetric part (for a linear element: its ``k``
or ``c``; for a learned spring ``K`` is the Hessian of its potential, symmetric already). Its largest
value over the states the closed loop visits,

    r_e = max over visited states of λ_max(sym ∂F_e),

is penalised as the linear parameters are, ``limit_weight · max(0, ln r_e − ln limit_e)²``
(:class:`LocalLimits`; ``tuner.local_limits`` names the elements and their limits). The visited
states are sampled from the training rollouts (every ``every``-th point of the time grid, at the
current parameters) and held fixed between refreshes; the penalty's gradient is taken at them (it
does not differentiate through the trajectory). :func:`local_maxima` reports ``r_e`` over whole
rollouts (every point of the grid).

Sign convention as everywhere: ``F`` is the element's force in its coordinate (``−Jᵀ F`` on the
mechanism), so a stiffening spring has a larger ``K``.
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import Tensor, nn

from .components import Damper, Spring
from .rollout import Integrator, set_tunable_vector, trajectory, tunable_vector
from .signals import Sines

__all__ = ["local_matrix", "local_rate", "visited_coordinates", "local_maxima", "LocalLimits"]


def _component(system: nn.Module, name: str):
    try:
        comp = system.controller.components[name]
    except (AttributeError, KeyError):
        raise ValueError(f"tuner.local_limits.{name}: the system has no spring or damper {name!r}") from None
    if not isinstance(comp, (Spring, Damper)):
        raise ValueError(f"tuner.local_limits.{name}: {type(comp).__name__} is not a spring or a damper")
    return comp


def local_matrix(component: Spring | Damper, z: Tensor, zd: Tensor) -> Tensor:
    """``∂F/∂z`` of a spring or ``∂F/∂ż`` of a damper, ``(N, d, d)`` (entry ``[n, i, j] = ∂F_i/∂x_j``)
    at the points ``z``, ``zd`` (N, d); differentiable in the component's parameters."""
    spring = isinstance(component, Spring)
    with torch.enable_grad():
        x = (z if spring else zd).detach().clone().requires_grad_(True)
        F = component.force(x) if spring else component.force(z.detach(), x)
        rows = [torch.autograd.grad(F[:, i].sum(), x, create_graph=True)[0] for i in range(F.shape[-1])]
    return torch.stack(rows, -2)


def local_rate(component: Spring | Damper, z: Tensor, zd: Tensor) -> Tensor:
    """The local stiffness (springs) or damping (dampers) ``λ_max(sym ∂F)`` at each point, ``(N,)``."""
    J = local_matrix(component, z, zd)
    return torch.linalg.eigvalsh(0.5 * (J + J.transpose(-1, -2)))[..., -1]


@torch.no_grad()
def visited_coordinates(system: nn.Module, signals: Sines, integrator: Integrator, names, every: int = 1) -> dict:
    """``{name: (z, ż)}`` (each ``(K B, d)``) of the elements ``names`` at every ``every``-th point of
    the rollouts of ``signals`` (fast path where it applies)."""
    ts, xs = trajectory(system, signals, integrator, every)
    K, B = xs.shape[:2]
    w = torch.stack([signals(t) for t in ts])  # (K, B, n_w): the scenarios last (per-scenario data broadcasts)
    w_dot = torch.stack([signals.rate(t) for t in ts]) if system.uses_input_rate else None
    values = system.element_coordinates(xs, w, w_dot)
    return {name: (values[name].z.reshape(K * B, -1), values[name].zd.reshape(K * B, -1)) for name in names}


def local_maxima(system: nn.Module, signals: Sines, integrator: Integrator, names, every: int = 1,
                 chunk: int = 20_000) -> dict[str, float]:
    """``{name: r_e}``: the largest local stiffness or damping of each element over the rollouts."""
    out = {}
    visited = visited_coordinates(system, signals, integrator, names, every)
    for name, (z, zd) in visited.items():
        comp = _component(system, name)
        out[name] = max(float(local_rate(comp, z[i : i + chunk], zd[i : i + chunk]).detach().max())
                        for i in range(0, z.shape[0], chunk))
    return out


class LocalLimits:
    """The soft limits ``limits`` (``{element: limit}``) on local rates at visited states (see the
    module docstring), with the soft limits' ``weight``."""

    def __init__(self, system: nn.Module, limits: Mapping[str, float], weight: float, every: int = 25):
        self.limits = {name: float(v) for name, v in limits.items()}
        for name, v in self.limits.items():
            _component(system, name)
            if not v > 0:
                raise ValueError(f"tuner.local_limits.{name}: must be > 0, got {v}")
        self.weight, self.every = float(weight), int(every)
        self.points: dict[str, tuple[Tensor, Tensor]] = {}

    def refresh(self, system: nn.Module, signals: Sines, integrator: Integrator) -> None:
        """Sample the visited states again, from rollouts at ``system``'s current parameters."""
        self.points = visited_coordinates(system, signals, integrator, list(self.limits), self.every)

    def rates(self, system: nn.Module) -> dict[str, Tensor]:
        """``{element: r_e}`` over the sampled states (differentiable scalars)."""
        return {name: local_rate(_component(system, name), *self.points[name]).max() for name in self.limits}

    def penalty(self, system: nn.Module) -> Tensor:
        """``weight · Σ_e max(0, ln r_e − ln limit_e)²`` (a differentiable scalar)."""
        total = torch.zeros((), dtype=torch.float64)
        for name, r in self.rates(system).items():
            excess = torch.clamp(torch.log(torch.clamp(r, min=1e-300) / self.limits[name]), min=0.0)
            total = total + self.weight * excess**2
        return total

    def at(self, system: nn.Module, X: Tensor) -> tuple[Tensor, Tensor]:
        """The penalty ``(M,)`` and its gradient ``(M, P)`` in the flattened θ at the points ``X`` (M, P)
        (the system is left at its own parameters)."""
        own = tunable_vector(system)
        thetas = [p.theta for p in system.tunable.values()]
        values, grads = [], []
        try:
            for x in X:
                set_tunable_vector(system, x)
                p = self.penalty(system)
                g = torch.autograd.grad(p, thetas, allow_unused=True) if p.requires_grad else [None] * len(thetas)
                values.append(p.detach())
                grads.append(torch.cat([(torch.zeros_like(t) if gi is None else gi).reshape(-1) for t, gi in zip(thetas, g)]))
        finally:
            set_tunable_vector(system, own)
        return torch.stack(values).to(X), torch.stack(grads).to(X)
