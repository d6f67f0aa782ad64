"""Simulate a closed-loop system over a batch of signals, with its cost states (torchdiffeq).

The ODE state of the batch is the augmented state ``z = [x, c]``: the system state ``x``
``(B, n_x)`` followed by the cost states ``c`` ``(B, n_c)`` of a :class:`~torchvm.metrics.Metric`.
Row ``b`` of the batch is scenario ``b`` of the signal bank.

Integration is fixed-step (``rk4``, ``euler``, ... with step ``dt``) or adaptive (``dopri5``, ...
with ``rtol``/``atol``). Gradients flow by backpropagation through the solver, or by the
torchdiffeq adjoint method (``adjoint=True``).

The system state is checked on every 4th evaluation of the dynamics (once per RK4 step) and at
the end: a non-finite entry, or one whose magnitude exceeds ``bound``, raises
:class:`DivergenceError` naming the scenario and the time.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import torch
import torchdiffeq
from torch import Tensor, nn

from torchvm.errors import DivergenceError
from torchvm.fast import rollout as fast
from torchvm.metrics import Metric
from torchvm.signals import Sines
from torchvm.system import check_system

__all__ = [
    "DivergenceError",
    "Integrator",
    "ClosedLoopODE",
    "final_state",
    "rollout_costs",
    "trajectory",
    "parameter_sweep",
    "scenario_gradients",
    "tunable_thetas",
    "tunable_vector",
    "tunable_split",
    "set_tunable_vector",
]

FIXED_STEP_METHODS = ("euler", "midpoint", "heun2", "heun3", "rk4", "explicit_adams", "implicit_adams", "fixed_adams")
ADAPTIVE_METHODS = ("dopri5", "dopri8", "bosh3", "fehlberg2", "adaptive_heun")


@dataclass(frozen=True)
class Integrator:
    """ODE solver settings.

    Attributes:
        method: a torchdiffeq method (fixed-step: ``rk4``, ``euler``, ...; adaptive: ``dopri5``, ...).
        dt: step [s] of fixed-step methods.
        horizon: simulation interval ``[0, horizon]`` [s].
        rtol, atol: tolerances of adaptive methods.
        adjoint: gradients by torchdiffeq's (continuous) adjoint method instead of backpropagation
            through the solver (eager path only).
        bound: largest admissible magnitude of a system state entry.
        fast: run ``euler``/``midpoint``/``rk4`` rollouts of float64 CPU systems on the compiled
            fast path (:mod:`torchvm.fast`; same results and gradients as the eager path, which
            runs otherwise or with ``fast=False``).
        gradient: the fast path's gradient route, ``"adjoint"`` (discrete adjoint, reverse mode;
            stores the step states; the default), ``"forward"`` (forward sensitivities of the
            parameters; no storage; a second compiled kernel) or ``"auto"``: forward for systems
            with at most :data:`~torchvm.fast.rollout.FORWARD_MAX_PARAMETERS` parameters, adjoint
            above. Both give the same gradients. Per step, forward wins on the 2-parameter PD cart
            (1.5–3×) and the adjoint on the 8-parameter laparoscopy loop (4×); with the forward
            kernel's extra compile counted, the adjoint is faster for runs of a few hundred steps.
    """

    method: str = "rk4"
    dt: float = 4e-3
    horizon: float = 10.0
    rtol: float = 1e-7
    atol: float = 1e-9
    adjoint: bool = False
    bound: float = 1e6
    fast: bool = True
    gradient: str = "adjoint"

    def __post_init__(self) -> None:
        if self.method not in FIXED_STEP_METHODS + ADAPTIVE_METHODS:
            raise ValueError(
                f"integrator.method: unknown method {self.method!r} "
                f"(fixed-step: {', '.join(FIXED_STEP_METHODS)}; adaptive: {', '.join(ADAPTIVE_METHODS)})"
            )
        for field in ("dt", "horizon", "rtol", "atol", "bound"):
            v = getattr(self, field)
            if not v > 0:
                raise ValueError(f"integrator.{field}: must be > 0, got {v}")
        if self.fixed_step and self.dt > self.horizon:
            raise ValueError(f"integrator.dt: must be <= horizon ({self.horizon}), got {self.dt}")
        if self.gradient not in fast.GRADIENTS:
            raise ValueError(f"integrator.gradient: must be one of {', '.join(map(repr, fast.GRADIENTS))}, got {self.gradient!r}")

    @property
    def fixed_step(self) -> bool:
        return self.method in FIXED_STEP_METHODS

    def solver_kwargs(self) -> dict:
        """Keyword arguments for ``torchdiffeq.odeint``."""
        if self.fixed_step:
            return {"method": self.method, "options": {"step_size": self.dt}}
        return {"method": self.method, "rtol": self.rtol, "atol": self.atol}


class ClosedLoopODE(nn.Module):
    """Right-hand side ``f(t, z)`` of the augmented ODE ``z = [x, c]`` for one signal bank.

    Args:
        system: closed-loop system (:class:`~torchvm.system.ClosedLoopSystem`).
        signals: bank of ``B`` raw performance inputs.
        metric: the cost states.
        bound: divergence bound on ``|x|``.
        check_every: the state is checked on every ``check_every``-th evaluation (RK4: once per step).

    Raises ``TypeError`` if ``system`` lacks a member of the protocol, ``ValueError`` if the
    signals or the metric do not fit its sizes.
    """

    def __init__(self, system: nn.Module, signals: Sines, metric: Metric, bound: float = 1e6, check_every: int = 4):
        super().__init__()
        check_system(system)
        if signals.n_w != system.n_w:
            raise ValueError(f"signals have n_w = {signals.n_w} but the system takes n_w = {system.n_w}")
        metric.check_sizes(system.n_w, system.n_y)
        self.system = system
        self.signals = signals
        self.metric = metric
        self.bound = bound
        self.n_x = system.initial_state(signals.batch).shape[-1]
        self.check_every = check_every
        self._calls = 0

    def initial(self) -> Tensor:
        """``z(0)``, shape ``(B, n_x + n_c)``."""
        x0 = self.system.initial_state(self.signals.batch)
        return torch.cat([x0, self.metric.initial(self.signals.batch, x0)], -1)

    def check(self, t: Tensor, x: Tensor) -> None:
        """Raise :class:`DivergenceError` if ``x (B, n_x)`` is non-finite or exceeds the bound."""
        ok = (x.abs() <= self.bound).all(-1)
        if not bool(ok.all()):
            b = int((~ok).nonzero()[0, 0])
            row = x[b].detach()
            detail = "non-finite state" if not bool(torch.isfinite(row).all()) else f"|x| exceeds bound {self.bound:g}"
            raise DivergenceError(b, float(t), f"{detail} (x = {row.tolist()})")

    def forward(self, t: Tensor, z: Tensor) -> Tensor:
        x, c = z[:, : self.n_x], z[:, self.n_x :]
        self._calls += 1
        if (self._calls - 1) % self.check_every == 0:
            self.check(t, x)
        w = self.signals(t)
        if self.system.uses_input_rate:  # e.g. dampers on a moving reference
            xdot, y = self.system.dynamics(t, x, w, self.signals.rate(t))
        else:
            xdot, y = self.system.dynamics(t, x, w)
        return torch.cat([xdot, self.metric.derivative(c, w, y)], -1)

    def adjoint_params(self) -> tuple[Tensor, ...]:
        """Tensors the adjoint method differentiates: system parameters and signal tensors needing grad."""
        own = [p for p in self.parameters() if p.requires_grad]
        return tuple(own + [s for s in self.signals.tensors() if s.requires_grad])


def _odeint(func: ClosedLoopODE, z0: Tensor, t: Tensor, integrator: Integrator) -> Tensor:
    kwargs = integrator.solver_kwargs()
    if integrator.adjoint:
        return torchdiffeq.odeint_adjoint(func, z0, t, adjoint_params=func.adjoint_params(), **kwargs)
    return torchdiffeq.odeint(func, z0, t, **kwargs)


def final_state(system: nn.Module, signals: Sines, metric: Metric, integrator: Integrator) -> Tensor:
    """Augmented state ``z(T) = [x(T), c(T)]``, shape ``(B, n_x + n_c)``; differentiable.

    On the compiled fast path where it applies (``integrator.fast``), else with torchdiffeq."""
    func = ClosedLoopODE(system, signals, metric, integrator.bound)
    z0 = func.initial()
    if integrator.fast:
        z = fast.final_state(system, signals, metric, integrator, z0)
        if z is not None:
            return z
    t = torch.tensor([0.0, integrator.horizon], dtype=z0.dtype, device=z0.device)
    z = _odeint(func, z0, t, integrator)[-1]
    func.check(t[-1], z[:, : func.n_x])
    return z


@torch.no_grad()
def trajectory(system: nn.Module, signals: Sines, integrator: Integrator, every: int = 1) -> tuple[Tensor, Tensor]:
    """Times ``(K,)`` and system states ``(K, B, n_x)`` of a fixed-step rollout at every
    ``every``-th point of the integrator's time grid (no gradients; fast path where it applies)."""
    if not integrator.fixed_step:
        raise ValueError(f"trajectory: needs a fixed-step method, got {integrator.method!r}")
    metric = Metric()
    func = ClosedLoopODE(system, signals, metric, integrator.bound)
    z0 = func.initial()
    grid = fast.time_grid(integrator.horizon, integrator.dt, z0.dtype)
    z = fast.states(system, signals, metric, integrator, z0) if integrator.fast else None
    if z is None:
        z = torchdiffeq.odeint(func, z0, grid, **integrator.solver_kwargs())
        func.check(grid[-1], z[-1][:, : func.n_x])
    return grid[::every], z[::every, :, : func.n_x]


def rollout_costs(system: nn.Module, signals: Sines, metric: Metric, integrator: Integrator) -> Tensor:
    """Aggregate cost ``L(theta, w_b)`` of every scenario, shape ``(B,)``; differentiable."""
    z = final_state(system, signals, metric, integrator)
    return metric.cost(z[:, -metric.n_states :])


def tunable_thetas(system: nn.Module) -> dict[str, Tensor]:
    """``{name: theta}`` of ``system.tunable`` (the ``nn.Parameter`` tensors themselves)."""
    return {n: p.theta for n, p in system.tunable.items()}


@torch.no_grad()
def parameter_sweep(
    system: nn.Module,
    signals: Sines,
    metric: Metric,
    integrator: Integrator,
    thetas: dict[str, Tensor],
) -> Tensor:
    """Costs of every scenario for ``G`` parameter sets (no gradients; ``system`` is left unchanged).

    On the fast path all ``G × B`` rollouts are one batch; otherwise the sets are simulated one
    after the other.

    Args:
        thetas: ``{name: (G,) or (G, d) raw theta}`` for every entry of ``system.tunable``.

    Returns:
        ``(G, B)`` costs.
    """
    names = list(system.tunable)
    missing = set(names) ^ set(thetas)
    if missing:
        raise ValueError(f"parameter_sweep: thetas must give exactly {names}, mismatch on {sorted(missing)}")
    G, B = next(iter(thetas.values())).shape[0], signals.batch
    func = ClosedLoopODE(system, signals, metric, integrator.bound)
    if integrator.fast:  # every (parameter set, scenario) pair is one row of a single fast rollout
        z0 = func.initial().repeat(G, 1)
        z = fast.final_state(system, signals.repeat(G), metric, integrator, z0,
                             thetas=fast.parameter_rows(system, thetas).repeat_interleave(B, 0), repeats=G)
        if z is not None:
            return metric.cost(z[:, -metric.n_states :]).reshape(G, B)
    current = tunable_thetas(system)
    saved = {n: t.detach().clone() for n, t in current.items()}
    rows = []
    try:
        for g in range(next(iter(thetas.values())).shape[0]):
            for n, t in current.items():
                t.copy_(thetas[n][g])
            rows.append(rollout_costs(system, signals, metric, integrator))
    finally:
        for n, t in current.items():
            t.copy_(saved[n])
    return torch.stack(rows)


def tunable_vector(system: nn.Module | Mapping[str, nn.Module]) -> Tensor:
    """The tunable θ of ``system`` (or of its ``tunable`` mapping) flattened into one vector ``(P,)``
    (float64, detached), in the order of ``system.tunable`` (a per-axis parameter contributes its
    ``d`` entries)."""
    tunable = system.tunable if hasattr(system, "tunable") else system
    return torch.cat([p.theta.detach().reshape(-1).to(torch.float64) for p in tunable.values()])


def tunable_split(system: nn.Module, X: Tensor) -> dict[str, Tensor]:
    """``X (..., P)`` (flattened θ, :func:`tunable_vector` order) as ``{name: (..., *shape)}``."""
    out, start = {}, 0
    for name, p in system.tunable.items():
        n = p.theta.numel()
        out[name] = X[..., start : start + n].reshape(tuple(X.shape[:-1]) + tuple(p.theta.shape))
        start += n
    if start != X.shape[-1]:
        raise ValueError(f"tunable_split: the system has {start} tunable entries, got {X.shape[-1]}")
    return out


def set_tunable_vector(system: nn.Module, x: Tensor) -> None:
    """Copy the flattened θ ``x (P,)`` into ``system.tunable`` (in place)."""
    with torch.no_grad():
        for name, theta in tunable_split(system, x).items():
            system.tunable[name].theta.copy_(theta)


@contextlib.contextmanager
def _tunable_at(system: nn.Module, x: Tensor) -> Iterator[None]:
    saved = tunable_vector(system)
    set_tunable_vector(system, x)
    try:
        yield
    finally:
        set_tunable_vector(system, saved)


def scenario_gradients(system: nn.Module, signals: Sines, metric: Metric, integrator: Integrator,
                       X: Tensor) -> tuple[Tensor, Tensor]:
    """Costs ``J (N, B)`` of every scenario at ``N`` parameter points ``X (N, P)`` (flattened θ,
    :func:`tunable_vector` order) and their gradients ``G (N, B, P)``: ``G[n, b] = ∂J[n, b]/∂θ``.

    On the fast path the ``N × B`` rollouts are one batch with a parameter row each, so one adjoint
    pass gives every row's gradient; otherwise each point is simulated in turn and each scenario's
    gradient is one backward pass. ``system`` is left unchanged. Raises :class:`DivergenceError`
    (its ``scenario`` is the row ``n * B + b``)."""
    X = X.detach().to(torch.float64)
    N, B, names = X.shape[0], signals.batch, list(system.tunable)
    func = ClosedLoopODE(system, signals, metric, integrator.bound)
    if N == 0 or B == 0:  # nothing to simulate: empty results of the right shapes
        return X.new_zeros(N, B), X.new_zeros(N, B, X.shape[1])
    z0 = func.initial()
    if integrator.fast:
        rows = fast.parameter_rows(system, tunable_split(system, X)).repeat_interleave(B, 0).requires_grad_(True)
        z = fast.final_state(system, signals.repeat(N), metric, integrator, z0.repeat(N, 1), thetas=rows, repeats=N)
        if z is not None:
            J = metric.cost(z[:, -metric.n_states :])
            (g,) = torch.autograd.grad(J.sum(), rows)
            cols = fast.parameter_columns(system, names)
            return J.detach().reshape(N, B), g[:, cols].reshape(N, B, -1)
    J, G = [], []
    for n in range(N):
        with _tunable_at(system, X[n]):
            try:
                costs = rollout_costs(system, signals, metric, integrator)
            except DivergenceError as e:
                raise DivergenceError(n * B + e.scenario, e.time, e.detail) from None
            thetas = list(tunable_thetas(system).values())
            rows = []
            for b in range(B):
                grads = torch.autograd.grad(costs[b], thetas, retain_graph=b < B - 1, allow_unused=True)
                rows.append(torch.cat([(torch.zeros_like(t) if g is None else g).reshape(-1) for g, t in zip(grads, thetas)]))
        J.append(costs.detach())
        G.append(torch.stack(rows))
    return torch.stack(J).to(torch.float64), torch.stack(G).to(torch.float64)
