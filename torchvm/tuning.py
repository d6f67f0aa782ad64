"""Min-max tuning of the controller parameters ``theta`` over scenarios (paper Sec. V.B).

- Sampled: ``min_theta max_{w in W} L(theta, w)`` over a fixed bank ``W`` (hard max or a smooth
  log-sum-exp).
- Adversarial (paper eq. 10): alternate the controller update on ``W_k`` with a search for the
  worst parameterised signal ``w(omega)`` (Adam ascent on ``omega``, controller frozen), and add it:
  ``W_{k+1} = W_k + {w(omega*)}``. Stops after ``rounds`` rounds, or when the worst case stops
  growing: the worst signal found has not exceeded the worst case on ``W_k`` by more than ``tol``
  (relative) in ``patience`` consecutive searches.

The loss is the worst case plus a soft-limit regulariser on the physical values,
``weight · Σ_p max(0, ln value_p − ln limit_p)²`` (the paper's, in θ), optionally with hard bounds.
Two methods minimise it (``TunerSettings.method``):

- ``"sqp"`` (default): the trust-region SQP of :mod:`torchvm.minimax` on the epigraph form, fed with
  every scenario's gradient from one batched rollout (:func:`~torchvm.rollout.scenario_gradients`);
  it stops when its Clarke-stationarity certificate is below ``tolerance`` (or the iteration budget
  or the trust region runs out, and says which). ``starts > 1`` adds log-uniform random starts
  within the limits, simulated as rows of the same rollouts; the best is kept, every start's end is
  reported. The adversarial tuner re-solves warm (same BFGS matrix and radius) after each signal.
- ``"adam"``: the paper's method, Adam steps on the (hard or smooth) max with a fixed step size.

A run can be checkpointed (atomic writes) and resumed bit-for-bit: the Adam state, ``theta``,
the scenario set, the history and the position in the schedule are saved; the adversary's
random draws come from a generator seeded by ``(seed, round)``.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import math
import os
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from torchvm import distributed
from torchvm.errors import CheckpointError
from torchvm.components import PositiveParameter, WeightParameter, is_weight
from torchvm.io import write_atomic
from torchvm.local_limits import LocalLimits
from torchvm.metrics import Metric
from torchvm.minimax import MinimaxSQP, SoftLimits, SolverSettings, Start, minimax_solver
from torchvm.rollout import (
    DivergenceError,
    Integrator,
    rollout_costs,
    scenario_gradients,
    set_tunable_vector,
    tunable_split,
    tunable_thetas,
    tunable_vector,
)
from torchvm.signals import Sines, random_sine_parameters, sines_from_parameters
from torchvm.system import join_scenarios, select_scenarios

__all__ = [
    "AdversarySettings",
    "RobustSettings",
    "TunerSettings",
    "TuningResult",
    "soft_limit_penalty",
    "regulariser",
    "check_parameter_names",
    "worst_case",
    "all_costs",
    "find_worst_signal",
    "tune",
    "save_atomic",
    "write_history_csv",
]

CHECKPOINT_VERSION = 3


@dataclass(frozen=True)
class AdversarySettings:
    """Search for the worst parameterised signal ``w(omega)`` (``Omega = omega_1``, ``eta = omega_2..``).

    Attributes:
        rounds: maximum number of signals added.
        iterations: Adam ascent iterations per search (paper: 500).
        lr: Adam step size on ``omega`` (paper: 2.0).
        candidates: random draws screened in one batched rollout before the ascent.
        restarts: best candidates refined in parallel (``<= candidates``); the best one is added.
        frequency_min, frequency_max: draws use ``Omega = exp(U[0, ln frequency_max])``; the ascent
            keeps ``Omega`` in ``[frequency_min, frequency_max]`` (projection after each step;
            ``frequency_min > 0`` keeps the signal non-zero on the horizon).
        tol: a search "grows" the worst case if its signal costs more than ``(1 + tol)`` times the
            worst case on the set.
        patience: stop after this many consecutive searches that did not grow the worst case.
        phases: search ``w = eta sin(Omega t) + zeta cos(Omega t)`` (every channel its own phase)
            instead of the paper's ``eta sin(Omega t)``: the worst input of a loop with several
            channels at one frequency is a complex direction, which one real ``eta`` cannot take.
    """

    rounds: int = 19
    iterations: int = 500
    lr: float = 2.0
    candidates: int = 1
    restarts: int = 1
    frequency_min: float = 0.01
    frequency_max: float = 500.0
    tol: float = 0.0
    patience: int = 1
    phases: bool = False

    def __post_init__(self) -> None:
        for name in ("rounds",):
            if getattr(self, name) < 0:
                raise ValueError(f"tuner.adversary.{name}: must be >= 0, got {getattr(self, name)}")
        for name in ("iterations", "candidates", "restarts", "patience"):
            if getattr(self, name) < 1:
                raise ValueError(f"tuner.adversary.{name}: must be >= 1, got {getattr(self, name)}")
        if self.restarts > self.candidates:
            raise ValueError(
                f"tuner.adversary.restarts: must be <= candidates ({self.candidates}), got {self.restarts}"
            )
        for name in ("lr", "frequency_min", "frequency_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"tuner.adversary.{name}: must be > 0, got {getattr(self, name)}")
        if self.frequency_min > self.frequency_max:
            raise ValueError(
                f"tuner.adversary.frequency_min: must be <= frequency_max ({self.frequency_max}), got {self.frequency_min}"
            )
        if self.tol < 0:
            raise ValueError(f"tuner.adversary.tol: must be >= 0, got {self.tol}")


@dataclass(frozen=True)
class RobustSettings:
    """The robust-tuning loop of a sampled run (as MATLAB's systune does with its "hard" samples):
    after a solve, the tuned point is judged on a pool of fresh candidate scenarios (forward only,
    batched), the worst ``add`` of those above the training worst case join the training set, and
    the solver continues warm; at most ``rounds`` times, or until no candidate is above it.

    Attributes:
        pool: candidate scenarios (drawn as the training bank is, with other seeds than the
            training and held-out draws).
        rounds: most re-solves.
        add: candidates added per round.
        tol: a candidate violates when its cost exceeds ``(1 + tol)`` times the training worst case.
    """

    pool: int = 400
    rounds: int = 3
    add: int = 5
    tol: float = 0.0

    def __post_init__(self) -> None:
        for name in ("pool", "rounds", "add"):
            if getattr(self, name) < 1:
                raise ValueError(f"tuner.robust.{name}: must be >= 1, got {getattr(self, name)}")
        if self.tol < 0:
            raise ValueError(f"tuner.robust.tol: must be >= 0, got {self.tol}")


METHODS = ("sqp", "adam")


@dataclass(frozen=True)
class TunerSettings:
    """Controller optimisation settings.

    Attributes:
        kind: ``"sampled"`` or ``"adversarial"``.
        method: ``"sqp"`` (the min–max solver of :mod:`torchvm.minimax`) or ``"adam"`` (the paper's).
        steps: most iterations (per round for the adversarial tuner): SQP iterations or Adam steps.
        max: ``"hard"`` (max over scenarios) or ``"logsumexp"`` (``T log sum exp(L / T)``).
        temperature: ``T`` of the log-sum-exp.
        limits: soft upper limits on physical values, ``{parameter name: limit}``.
        limit_weight: weight of the soft-limit penalty.
        bounds: hard bounds on physical values, ``{parameter name: (lower, upper)}`` (SQP only).
        checkpoint_every: controller steps between checkpoints.
        adversary: settings of the adversarial search (adversarial tuner only).
        lr: Adam step size on ``theta`` (Adam only).
        tolerance: the SQP stops when its stationarity measure (θ units) is at most this.
        starts: SQP starts: the configured point and ``starts − 1`` log-uniform draws within the limits
            (see :func:`start_points`); adversarial runs keep the best after the first round.
        halve_every: with several starts, every this many iterations the worse half of the running
            starts (by objective) is stopped, and once the best start is certified the others stop
            (successive halving on a budget; 0: every start runs to its end).
        start_decades: how far below a parameter's soft limit (or around its configured value, where
            it has none) the random starts are drawn, in decades of the physical value.
        radius: the SQP's initial trust radius (∞-norm, θ units).
        active_radius: a scenario is active in the certificate when it reaches the max within this
            θ distance, to first order (``None``: the tolerance's value).
        heldout: fresh scenarios drawn (other seeds) to judge the tuned point on (``train.py``; 0: none).
        robust: the robust-tuning loop (:class:`RobustSettings`; sampled SQP runs only; ``None``: off).
        weight_decay: ``γ ≥ 0`` of the regulariser ``½ γ ‖θ_w − θ_w,0‖²`` on the network weights of
            learned elements (:class:`~torchvm.components.WeightParameter` entries), towards their
            configured start θ_w,0 (where the learned elements are their linear parts); added to the
            soft limits (both methods).
        hessian: the SQP's curvature: ``"dense"``, ``"limited"`` (limited-memory BFGS, the QP in its
            dual: for many parameters) or ``"auto"`` (limited above ``dense_max`` parameters); see
            :mod:`torchvm.minimax`.
        memory: the limited-memory matrix's pairs.
        dense_max: the most parameters ``"auto"`` solves with the dense matrix.
        validation: fresh scenarios (seeds apart from the training and held-out ones:
            :func:`torchvm.evaluation.build_validation`) on which the tuner judges its point, forward only,
            every ``validate_every`` iterations (and at the start and the end); it keeps the best
            validated point and stops once ``validation_patience`` validations in a row did not improve
            on the best (0: none).
        validate_every, validation_patience: see ``validation``.
        local_limits: soft limits ``{element: limit}`` on learned (or linear) elements' local stiffness
            or damping over the visited states (:mod:`torchvm.local_limits`), with ``limit_weight``;
            the states are sampled every ``local_every``-th grid point of the training rollouts, again
            every ``validate_every`` iterations (the SQP then re-evaluates its point, warm).
        local_every: see ``local_limits``.
    """

    kind: str = "sampled"
    method: str = "sqp"
    steps: int = 100
    max: str = "hard"
    temperature: float = 0.01
    limits: Mapping[str, float] = field(default_factory=dict)
    limit_weight: float = 1.0
    bounds: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    checkpoint_every: int = 10
    adversary: AdversarySettings | None = None
    lr: float = 0.05
    tolerance: float = 1e-6
    starts: int = 1
    halve_every: int = 0
    start_decades: float = 2.0
    radius: float = 0.5
    active_radius: float | None = None
    heldout: int = 0
    robust: RobustSettings | None = None
    weight_decay: float = 0.0
    hessian: str = "auto"
    memory: int = 20
    dense_max: int = 200
    validation: int = 0
    validate_every: int = 5
    validation_patience: int = 3
    local_limits: Mapping[str, float] = field(default_factory=dict)
    local_every: int = 50

    def __post_init__(self) -> None:
        if self.kind not in ("sampled", "adversarial"):
            raise ValueError(f"tuner.kind: must be 'sampled' or 'adversarial', got {self.kind!r}")
        if self.method not in METHODS:
            raise ValueError(f"tuner.method: must be 'sqp' or 'adam', got {self.method!r}")
        if self.max not in ("hard", "logsumexp"):
            raise ValueError(f"tuner.max: must be 'hard' or 'logsumexp', got {self.max!r}")
        if not self.lr > 0:
            raise ValueError(f"tuner.lr: must be > 0, got {self.lr}")
        if self.steps < 0:
            raise ValueError(f"tuner.steps: must be >= 0, got {self.steps}")
        if not self.temperature > 0:
            raise ValueError(f"tuner.temperature: must be > 0, got {self.temperature}")
        if self.limit_weight < 0:
            raise ValueError(f"tuner.limit_weight: must be >= 0, got {self.limit_weight}")
        if self.checkpoint_every < 1:
            raise ValueError(f"tuner.checkpoint_every: must be >= 1, got {self.checkpoint_every}")
        for name, limit in self.limits.items():
            if not (isinstance(limit, int | float) and math.isfinite(limit) and limit > 0):
                raise ValueError(f"tuner.limits.{name}: must be a finite number > 0, got {limit!r}")
        for name, pair in self.bounds.items():
            if not (len(pair) == 2 and all(isinstance(v, int | float) for v in pair) and 0 <= pair[0] < pair[1]):
                raise ValueError(f"tuner.bounds.{name}: must be [lower, upper] with 0 <= lower < upper, got {list(pair)}")
        if self.bounds and self.method != "sqp":
            raise ValueError("tuner.bounds: hard bounds need method 'sqp'")
        if self.starts < 1:
            raise ValueError(f"tuner.starts: must be >= 1, got {self.starts}")
        if self.starts > 1 and self.method != "sqp":
            raise ValueError("tuner.starts: several starts need method 'sqp'")
        if self.halve_every < 0:
            raise ValueError(f"tuner.halve_every: must be >= 0, got {self.halve_every}")
        if not self.start_decades > 0:
            raise ValueError(f"tuner.start_decades: must be > 0, got {self.start_decades}")
        for name in ("heldout", "validation"):
            if getattr(self, name) < 0:
                raise ValueError(f"tuner.{name}: must be >= 0, got {getattr(self, name)}")
        for name in ("validate_every", "validation_patience", "local_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"tuner.{name}: must be >= 1, got {getattr(self, name)}")
        if self.validation and self.kind != "sampled":
            raise ValueError("tuner.validation: needs a sampled run (kind 'sampled')")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"tuner.weight_decay: must be a finite number >= 0, got {self.weight_decay}")
        if self.kind == "adversarial" and self.adversary is None:
            raise ValueError("tuner.adversary: required by the adversarial tuner")
        if self.kind == "sampled" and self.adversary is not None:
            raise ValueError("tuner.adversary: only used by the adversarial tuner (kind is 'sampled')")
        if self.robust is not None and (self.kind != "sampled" or self.method != "sqp"):
            raise ValueError("tuner.robust: the robust loop needs a sampled run with method 'sqp'")
        self.solver()  # validates the solver's own settings

    @property
    def rounds(self) -> int:
        if self.adversary is not None:
            return self.adversary.rounds
        return 0 if self.robust is None else self.robust.rounds

    def solver(self) -> SolverSettings:
        """The :class:`~torchvm.minimax.SolverSettings` of these settings."""
        return SolverSettings(iterations=self.steps, tolerance=self.tolerance, active_radius=self.active_radius,
                              radius=self.radius, radius_max=max(4.0, self.radius), hessian=self.hessian,
                              memory=self.memory, dense_max=self.dense_max)


@dataclass
class TuningResult:
    """Outcome of :func:`tune`.

    Attributes:
        cost: final worst-case cost over the final scenario set (no penalty).
        signals: the final scenario set.
        history: one row per controller step (per start, for the SQP), adversary search and the final state.
        stop_reason: why the run ended.
        certificate: the SQP's stationarity at the tuned point: ``measure``, ``tolerance``,
            ``converged``, ``active`` scenarios and their ``multipliers`` (``None`` for Adam).
        starts: the end of every SQP start (``start``, ``objective``, ``worst_cost``, ``status``,
            ``iterations``, ``stationarity``); the tuned point is the best.
        pool_added: the robust loop's pool scenarios added to the training set, in order (their
            signals are the last rows of ``signals``).
        validation: with ``settings.validation``: ``{"count", "best": {"step", "worst_cost",
            "mean_cost", "training_worst_cost"}, "last": {...}, "stopped": bool}``: the kept point (the
            best validated) and the last one validated (``None`` without validation).
    """

    cost: float
    signals: Sines
    history: list[dict]
    stop_reason: str
    certificate: dict | None = None
    starts: list[dict] = field(default_factory=list)
    pool_added: list[int] = field(default_factory=list)
    validation: dict | None = None


def check_parameter_names(tunable: Mapping[str, PositiveParameter | WeightParameter], settings: TunerSettings) -> None:
    """``ValueError`` naming ``tuner.limits.<name>`` / ``tuner.bounds.<name>`` for a name that is not a
    tunable parameter, or that is a weight tensor (limits and bounds are on physical values)."""
    for key in ("limits", "bounds"):
        names = getattr(settings, key)
        unknown = sorted(set(names) - set(tunable))
        if unknown:
            raise ValueError(f"tuner.{key}.{unknown[0]}: unknown parameter (tunable: {', '.join(tunable)})")
        weights = [n for n in names if is_weight(tunable[n])]
        if weights:
            raise ValueError(f"tuner.{key}.{weights[0]}: a learned element's weight tensor; {key} apply to physical "
                             "parameters (regularise weights with tuner.weight_decay)")


def _entry_vector(tunable: Mapping[str, PositiveParameter | WeightParameter], values: Mapping[str, float],
                  fill: float) -> Tensor:
    """``(P,)`` in :func:`~torchvm.rollout.tunable_vector` order: ``ln(value / scale)`` on every entry of
    the parameters named in ``values`` (physical values; 0 gives ``-inf``), ``fill`` elsewhere (and on
    every weight tensor's entries)."""
    parts = []
    for name, p in tunable.items():
        n = p.theta.numel()
        if name in values and not is_weight(p):
            v = float(values[name])
            theta = math.log(v / float(p.scale)) if v > 0 else -math.inf
            parts.append(torch.full((n,), theta, dtype=torch.float64))
        else:
            parts.append(torch.full((n,), fill, dtype=torch.float64))
    return torch.cat(parts)


def soft_limits(tunable: Mapping[str, PositiveParameter], limits: Mapping[str, float], weight: float) -> SoftLimits:
    """The paper's soft limits as a :class:`~torchvm.minimax.SoftLimits` on the flattened θ."""
    return SoftLimits(_entry_vector(tunable, limits, math.inf), weight)


def regulariser(tunable: Mapping[str, PositiveParameter | WeightParameter], settings: TunerSettings,
                centre: Tensor | None = None) -> SoftLimits:
    """The SQP's penalty: the soft limits plus the weight decay ``½ γ ‖θ_w − centre_w‖²`` on the weight
    tensors' entries (``settings.weight_decay``; none if it is 0 or there are no weights). ``centre``
    (P,): the θ the decay pulls towards (default: the current θ)."""
    limits = soft_limits(tunable, settings.limits, settings.limit_weight)
    mask = weight_mask(tunable)
    if settings.weight_decay == 0 or not bool(mask.any()):
        return limits
    centre = tunable_vector(tunable) if centre is None else centre.to(torch.float64)
    return SoftLimits(limits.upper, limits.weight, settings.weight_decay * mask.to(torch.float64), centre)


def weight_mask(tunable: Mapping[str, PositiveParameter | WeightParameter]) -> Tensor:
    """``(P,)`` bool in :func:`~torchvm.rollout.tunable_vector` order: the entries of weight tensors."""
    return torch.cat([torch.full((p.theta.numel(),), is_weight(p)) for p in tunable.values()])


def penalty_of(penalty: SoftLimits, tunable: Mapping[str, PositiveParameter | WeightParameter]) -> Tensor:
    """``penalty`` at the current θ of ``tunable`` (scalar, differentiable in θ)."""
    theta = torch.cat([p.theta.reshape(-1) for p in tunable.values()])
    return penalty(theta)[0].to(theta.dtype)


def soft_limit_penalty(tunable: Mapping[str, PositiveParameter], limits: Mapping[str, float], weight: float) -> Tensor:
    """``weight · Σ_p max(0, θ_p − ln(limit_p / scale_p))²`` over the limited parameters (scalar,
    differentiable in θ): the paper's regulariser (eq. regularization), quadratic in how far
    ``ln value`` exceeds ``ln limit``."""
    return penalty_of(soft_limits(tunable, limits, weight), tunable)


def hard_bounds(tunable: Mapping[str, PositiveParameter], bounds: Mapping[str, tuple[float, float]]) -> tuple[Tensor, Tensor]:
    """``(lo, hi)`` (P,) in θ of hard bounds ``{name: (lower, upper)}`` on physical values (±inf: none)."""
    return (_entry_vector(tunable, {n: b[0] for n, b in bounds.items()}, -math.inf),
            _entry_vector(tunable, {n: b[1] for n, b in bounds.items()}, math.inf))


def start_points(tunable: Mapping[str, PositiveParameter], settings: TunerSettings, generator: torch.Generator) -> Tensor:
    """``(starts, P)``: the configured θ, then ``starts − 1`` log-uniform draws per entry: between its
    hard bounds if it has both; else in the ``start_decades`` decades below its soft limit (or its upper
    bound); else in the ``start_decades`` decades centred on its configured value (clipped into bounds).
    Weight tensors keep their configured values in every start."""
    x0 = tunable_vector(tunable)
    if settings.starts == 1:
        return x0[None]
    weights = weight_mask(tunable)
    lo, hi = hard_bounds(tunable, settings.bounds)
    upper = torch.minimum(_entry_vector(tunable, settings.limits, math.inf), hi)
    span = settings.start_decades * math.log(10.0)
    a = torch.where(torch.isfinite(upper), upper - span, x0 - span / 2)
    b = torch.where(torch.isfinite(upper), upper, x0 + span / 2)
    both = torch.isfinite(lo) & torch.isfinite(hi)
    a, b = torch.where(both, lo, torch.maximum(a, lo)), torch.where(both, hi, b)
    u = torch.rand(settings.starts - 1, len(x0), generator=generator, dtype=torch.float64)
    return torch.cat([x0[None], torch.where(weights, x0, a + (b - a) * u)])


def worst_case(costs: Tensor, kind: str = "hard", temperature: float = 0.01) -> Tensor:
    """Max over scenarios ``(B,) -> ()``: hard, or smooth ``T logsumexp(costs / T)`` (``>= max``)."""
    if kind == "hard":
        return costs.max()
    return temperature * torch.logsumexp(costs / temperature, 0)


def all_costs(system: nn.Module, signals: Sines, metric: Metric, integrator: Integrator,
              local_system: nn.Module | None = None) -> Tensor:
    """Costs ``(B,)`` of every scenario; with a process group each rank simulates its shard
    (on ``local_system``: ``system`` restricted to the shard's scenarios) and the costs are gathered
    (this rank's entries differentiable). A divergence in any shard is raised on every rank."""
    rank, size = distributed.world()
    if size == 1:
        return rollout_costs(system, signals, metric, integrator)
    rows = distributed.shard(signals.batch)
    local, status = signals.amplitude.new_zeros(0), None
    if rows.stop > rows.start:
        try:
            local = rollout_costs(local_system if local_system is not None else system, signals[rows], metric, integrator)
        except DivergenceError as e:
            status = (e.time, e.scenario + rows.start, e.detail)
    statuses = [None] * size
    torch.distributed.all_gather_object(statuses, status)
    failed = sorted(st for st in statuses if st is not None)
    if failed:
        t, scenario, detail = failed[0]
        raise DivergenceError(scenario, t, detail)
    return torch.cat(distributed.gather(local, signals.batch))


@contextlib.contextmanager
def frozen(module: nn.Module) -> Iterator[None]:
    """Temporarily stop gradients to the parameters of ``module``."""
    params = [p for p in module.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p in params:
            p.requires_grad_(True)


def find_worst_signal(
    system: nn.Module,
    metric: Metric,
    integrator: Integrator,
    settings: AdversarySettings,
    generator: torch.Generator,
) -> tuple[Tensor, float]:
    """Adam ascent on ``omega`` for the worst ``w(omega)`` with the controller frozen.

    Returns:
        ``omega (1, 1 + n_w)`` (``(1, 1 + 2 n_w)`` with ``settings.phases``) of the best signal seen,
        and its cost.
    """
    dtype = next(system.parameters()).dtype
    n_w = system.n_w
    with frozen(system):
        omega = random_sine_parameters(settings.candidates, n_w * (2 if settings.phases else 1), settings.frequency_max,
                                       generator, dtype)
        if settings.candidates > settings.restarts:
            with torch.no_grad():
                costs = all_costs(system, sines_from_parameters(omega, settings.phases), metric, integrator)
            omega = omega[costs.argsort(descending=True)[: settings.restarts]]
        rows = distributed.shard(omega.shape[0])  # with a process group, each rank refines its share
        everyone = omega
        omega = omega[rows]
        if omega.shape[0] == 0:
            omega = everyone[:1]  # a rank without a share keeps the collectives in step
        omega = omega.clone().requires_grad_(True)
        opt = torch.optim.Adam([omega], lr=settings.lr)
        best_cost = torch.full((omega.shape[0],), -math.inf, dtype=dtype)
        best_omega = omega.detach().clone()
        for _ in range(settings.iterations):
            costs = rollout_costs(system, sines_from_parameters(omega, settings.phases), metric, integrator)
            better = costs.detach() > best_cost
            best_cost = torch.where(better, costs.detach(), best_cost)
            best_omega[better] = omega.detach()[better]
            opt.zero_grad()
            (-costs.sum()).backward()
            opt.step()
            with torch.no_grad():
                omega[:, 0].clamp_(settings.frequency_min, settings.frequency_max)
    if distributed.world()[1] > 1:
        count = everyone.shape[0]
        if rows.stop == rows.start:
            best_cost, best_omega = best_cost[:0], best_omega[:0]
        best_cost = torch.cat(distributed.gather(best_cost, count))
        best_omega = torch.cat(distributed.gather(best_omega, count))
    i = int(best_cost.argmax())
    return best_omega[i : i + 1], float(best_cost[i])


def save_atomic(obj: object, path: str | os.PathLike) -> None:
    """``torch.save(obj)`` to ``path`` atomically (see :func:`torchvm.io.write_atomic`)."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    write_atomic(path, buf.getvalue())


def write_history_csv(rows: list[dict], path: str | os.PathLike) -> None:
    """History rows as CSV (columns: union of keys in order of appearance), written atomically."""
    columns: list[str] = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=columns)
    w.writeheader()
    w.writerows(rows)
    write_atomic(path, buf.getvalue().encode())


@dataclass
class _State:
    """Mutable position of a tuning run (what a checkpoint restores)."""

    signals: Sines
    round: int = 0
    phase_step: int = 0
    step: int = 0
    history: list[dict] = field(default_factory=list)
    done: bool = False
    stop_reason: str = ""
    elapsed: float = 0.0
    stale: int = 0  # consecutive adversary searches that did not grow the worst case
    solver: list[dict] | None = None  # the SQP's starts (``Start.to_dict``) once it has begun
    pool_added: list[int] = field(default_factory=list)  # the robust loop's pool scenarios in the training set
    validated: dict | None = None  # the best validated point: {"x", "step", "worst_cost", "mean_cost", "training_worst_cost"}
    last_validated: dict | None = None
    unimproved: int = 0  # validations in a row without a new best
    #: the hard max of the costs and its scenario at the SQP's points (keyed by :func:`_point_key`; kept
    #: for the starts' current points): with the log-sum-exp max the solver's own values are the smooth ones
    hard: dict[str, tuple[float, int]] = field(default_factory=dict)


_STATE_FIELDS = ("round", "phase_step", "step", "history", "done", "stop_reason", "elapsed", "stale", "solver",
                 "pool_added", "hard", "validated", "last_validated", "unimproved")


def _point_key(x: Tensor) -> str:
    """A point's key in ``_State.hard``: the SHA-256 of its float64 bytes."""
    return hashlib.sha256(x.detach().to(torch.float64).contiguous().numpy().tobytes()).hexdigest()


def _values(tunable: Mapping[str, PositiveParameter | WeightParameter], thetas: Mapping[str, Tensor]) -> dict[str, float | str]:
    """Physical parameter values for a history row (a per-axis value as a list string; a weight
    tensor as its 2-norm, ``<name>_norm``)."""
    out: dict[str, float | str] = {}
    for name, p in tunable.items():
        if is_weight(p):
            out[f"{name}_norm"] = float(thetas[name].detach().norm())
            continue
        v = (p.scale * torch.exp(thetas[name].to(p.scale))).detach()
        out[name] = float(v) if v.ndim == 0 else str(v.tolist())
    return out


def _load_checkpoint(path: Path, system: nn.Module, opt: torch.optim.Optimizer, fingerprint) -> _State:
    try:
        ck = torch.load(path, weights_only=True)  # data only: a checkpoint never runs code
    except Exception as exc:  # noqa: BLE001 - any unreadable file
        raise CheckpointError(f"{path}: cannot read checkpoint ({type(exc).__name__}: {exc})") from exc
    if not isinstance(ck, dict) or ck.get("version") != CHECKPOINT_VERSION:
        version = ck.get("version") if isinstance(ck, dict) else type(ck).__name__
        raise CheckpointError(f"{path}: checkpoint version {version!r}, expected {CHECKPOINT_VERSION}")
    if fingerprint is not None and ck.get("fingerprint") != fingerprint:
        old = ck.get("fingerprint") or {}
        keys = sorted(k for k in set(old) | set(fingerprint) if old.get(k) != fingerprint.get(k))
        raise CheckpointError(f"{path}: checkpoint was written with different settings (differ: {', '.join(keys)})")
    try:
        saved = ck["tunable"]
        if sorted(saved) != sorted(system.tunable):
            raise CheckpointError(f"{path}: checkpoint has parameters {sorted(saved)}, the system {sorted(system.tunable)}")
        with torch.no_grad():
            for name, theta in tunable_thetas(system).items():
                theta.copy_(saved[name])
        opt.load_state_dict(ck["optimizer"])
        optional = ("validated", "last_validated", "unimproved")  # absent from checkpoints written before them
        return _State(signals=Sines.from_dict(ck["signals"]), **{k: ck[k] for k in _STATE_FIELDS if k in ck or k not in optional})
    except (KeyError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: incomplete checkpoint ({type(exc).__name__}: {exc})") from exc


def _joined(values) -> str:
    return ";".join(str(v) if isinstance(v, int) else f"{v:.6g}" for v in values)


@dataclass
class _Run:
    """One tuning run: its objects, its state, and the two phases of a round."""

    system: nn.Module
    metric: Metric
    integrator: Integrator
    settings: TunerSettings
    opt: torch.optim.Optimizer
    state: _State
    checkpoint_path: Path | None
    fingerprint: dict | None
    seed: int
    t_start: float
    pool: tuple[nn.Module, Sines] | None = None
    base: tuple[nn.Module, Sines] | None = None  # the caller's system and scenarios (before any pool rows)
    _local: nn.Module | None = None
    _solver: MinimaxSQP | None = None
    centre: Tensor | None = None  # θ at the configured start: where the weight decay pulls
    validation: tuple[nn.Module, Sines] | None = None  # the validation system and scenarios
    local: "LocalLimits | None" = None  # the soft limits on elements' local rates

    def elapsed(self) -> float:
        return time.perf_counter() - self.t_start

    def save(self) -> None:
        """Checkpoint the current state (atomic write; rank 0 only with a process group)."""
        st = self.state
        if self._solver is not None and self._solver.starts:
            st.solver = [start.to_dict() for start in self._solver.starts]
            current = {_point_key(start.x) for start in self._solver.starts}
            st.hard = {k: v for k, v in st.hard.items() if k in current}
        if self.checkpoint_path is None or not distributed.is_writer():
            return
        st.elapsed = self.elapsed()
        save_atomic(
            {
                "version": CHECKPOINT_VERSION,
                "tunable": {n: t.detach().clone() for n, t in tunable_thetas(self.system).items()},
                "optimizer": self.opt.state_dict(),
                "signals": st.signals.to_dict(),
                **{k: getattr(st, k) for k in _STATE_FIELDS},
                "fingerprint": self.fingerprint,
            },
            self.checkpoint_path,
        )

    def row(self, phase: str, thetas: Mapping[str, Tensor] | None = None, **values) -> None:
        """Append a history row (parameter values of ``thetas``, default the system's own)."""
        st = self.state
        thetas = tunable_thetas(self.system) if thetas is None else thetas
        st.history.append({"step": st.step, "round": st.round, "phase": phase, "scenarios": st.signals.batch,
                           **values, **_values(self.system.tunable, thetas), "elapsed_s": self.elapsed()})

    def costs(self, grad: bool = True) -> Tensor:
        with torch.set_grad_enabled(grad):
            return all_costs(self.system, self.state.signals, self.metric, self.integrator, self.local_system())

    def local_system(self) -> nn.Module | None:
        """The system restricted to this rank's scenarios (``None`` without a process group)."""
        if distributed.world()[1] == 1:
            return None
        if self._local is None:
            self._local = select_scenarios(self.system, distributed.shard(self.state.signals.batch))
        return self._local

    def diverged(self, e: DivergenceError, where: str) -> DivergenceError:
        """Checkpoint the last good state and describe where the rollout diverged."""
        self.save()
        saved = f"; last good state saved to {self.checkpoint_path}" if self.checkpoint_path else ""
        return e.with_context(f"{where}{saved}")

    # -------------------------------------------------------------- local limits and validation
    def refresh_local(self, x: Tensor | None = None) -> None:
        """Sample the visited states for the local limits from the training rollouts at ``x``
        (default: the system's own parameters)."""
        if self.local is None:
            return
        own = tunable_vector(self.system)
        if x is not None:
            set_tunable_vector(self.system, x)
        try:
            self.local.refresh(self.system, self.state.signals, self.integrator)
        except DivergenceError as e:
            raise self.diverged(e, f"local limits' states, step {self.state.step}") from None
        finally:
            set_tunable_vector(self.system, own)

    def validate(self, x: Tensor, training_worst: float) -> None:
        """Judge ``x`` on the validation scenarios (forward only); keep it if it is the best so far."""
        st = self.state
        system, signals = self.validation
        set_tunable_vector(system, x)
        try:
            with torch.no_grad():
                costs = all_costs(system, signals, self.metric, self.integrator)
        except DivergenceError as e:
            raise self.diverged(e, f"validation, step {st.step}") from None
        point = {"step": st.step, "worst_cost": float(costs.max()), "mean_cost": float(costs.mean()),
                 "training_worst_cost": training_worst}
        st.last_validated = point
        if st.validated is None or point["worst_cost"] < st.validated["worst_cost"]:
            st.validated, st.unimproved = {**point, "x": x.detach().clone()}, 0
        else:
            st.unimproved += 1
        self.row("validation", validation_worst=point["worst_cost"], validation_mean=point["mean_cost"],
                 worst_cost=training_worst, best_validated_step=st.validated["step"])

    def validation_stopped(self) -> bool:
        return self.validation is not None and self.state.unimproved >= self.settings.validation_patience

    # ------------------------------------------------------------------------- Adam (the paper's)
    def adam_phase(self, bar) -> None:
        """Adam steps on theta minimising the worst case over the current set (plus the penalty)."""
        st, s = self.state, self.settings
        while st.phase_step < s.steps:
            try:
                costs = self.costs()
            except DivergenceError as e:
                raise self.diverged(e, f"controller step {st.step}, round {st.round}") from None
            worst = costs.detach().max()
            penalty = penalty_of(regulariser(self.system.tunable, s, self.centre), self.system.tunable)
            if self.local is not None:
                self.refresh_local()
                penalty = penalty + self.local.penalty(self.system)
            if self.validation is not None and st.phase_step % s.validate_every == 0:
                self.validate(tunable_vector(self.system), float(worst))
                if self.validation_stopped():
                    break
            smooth = worst_case(costs, s.max, s.temperature)
            loss = smooth + penalty
            self.row("controller", worst_cost=float(worst), worst_scenario=int(costs.detach().argmax()),
                     penalty=float(penalty.detach()), loss=float(loss.detach()))
            self.opt.zero_grad()
            # the penalty's gradient enters once: on rank 0 when the gradients are summed over ranks
            (smooth + penalty if distributed.is_writer() else smooth).backward()
            distributed.sum_gradients(list(tunable_thetas(self.system).values()))
            self.opt.step()
            st.step += 1
            st.phase_step += 1
            bar.update(1)
            bar.set_postfix(worst=f"{float(worst):.4f}", scenarios=st.signals.batch)
            if st.phase_step % s.checkpoint_every == 0:
                self.save()

    # -------------------------------------------------------------------------------- the SQP
    def gradients(self, X: Tensor) -> tuple[Tensor, Tensor]:
        """Every scenario's cost ``(M, B)`` and gradient ``(M, B, P)`` at ``M`` points (each rank
        simulates its shard of the scenarios; the results are gathered, so every rank solves the
        same QPs); the log-sum-exp max makes them one smooth piece ``(M, 1)``."""
        st = self.state
        B, size = st.signals.batch, distributed.world()[1]
        if size == 1:
            J, G = scenario_gradients(self.system, st.signals, self.metric, self.integrator, X)
        else:
            rows = distributed.shard(B)
            n_local, status = rows.stop - rows.start, None
            J = X.new_zeros(X.shape[0], 0)
            G = X.new_zeros(X.shape[0], 0, X.shape[1])
            if n_local:
                try:
                    J, G = scenario_gradients(self.local_system(), st.signals[rows], self.metric, self.integrator, X)
                except DivergenceError as e:
                    status = (e.time, e.scenario // n_local, e.scenario % n_local + rows.start, e.detail)
            statuses = [None] * size
            torch.distributed.all_gather_object(statuses, status)
            failed = sorted(v for v in statuses if v is not None)
            if failed:
                t, start, scenario, detail = failed[0]
                raise DivergenceError(start * B + scenario, t, detail)
            J = torch.cat(distributed.gather(J.T.contiguous(), B)).T
            G = torch.cat(distributed.gather(G.transpose(0, 1).contiguous(), B)).transpose(0, 1)
        for x, j in zip(X, J):
            self.state.hard[_point_key(x)] = (float(j.max()), int(j.argmax()))
        if self.local is not None:  # the same penalty added to every scenario's cost: max_i (J_i + P) = max_i J_i + P
            P, dP = self.local.at(self.system, X)
            J, G = J + P[:, None], G + dP[:, None, :]
        if self.settings.max == "logsumexp":
            T = self.settings.temperature
            weights = torch.softmax(J / T, 1)
            J, G = T * torch.logsumexp(J / T, 1, keepdim=True), (weights[..., None] * G).sum(1, keepdim=True)
        return J, G

    def evaluate(self, X: Tensor, strict: int | None = None) -> tuple[Tensor, Tensor]:
        """:meth:`gradients`, where a point whose rollout diverges gets ``J = inf`` (the SQP rejects
        it) unless it is point ``strict``, whose divergence is raised."""
        B = self.state.signals.batch
        try:
            return self.gradients(X)
        except DivergenceError as e:
            bad = e.scenario // B
            if bad == strict:
                raise DivergenceError(e.scenario % B, e.time, e.detail) from None
            keep = [m for m in range(X.shape[0]) if m != bad]
            J = X.new_full((X.shape[0], 1 if self.settings.max == "logsumexp" else B), math.inf)
            G = X.new_zeros((*J.shape, X.shape[1]))
            if keep:
                J[keep], G[keep] = self.evaluate(X[keep], None if strict is None else keep.index(strict) if strict in keep else None)
            return J, G

    def solver(self) -> MinimaxSQP:
        if self._solver is None:
            s = self.settings
            self._solver = minimax_solver(regulariser(self.system.tunable, s, self.centre),
                                          *hard_bounds(self.system.tunable, s.bounds), s.solver())
            if self.state.solver is not None:
                self._solver.starts = [Start.from_dict(d) for d in self.state.solver]
        return self._solver

    def sqp_row(self, n: int, start: Start, record: Mapping | None = None) -> None:
        worst, scenario = self.state.hard.get(_point_key(start.x), (float(start.J.max()), int(start.J.argmax())))
        cert = start.certificate
        self.row("controller", tunable_split(self.system, start.x), start=n, worst_cost=worst, worst_scenario=scenario,
                 penalty=start.phi - float(start.J.max()), loss=start.phi, stationarity=cert.measure,
                 active=_joined(cert.active), multipliers=_joined(cert.multipliers), radius=start.radius,
                 ratio=(record or {}).get("ratio", ""), accepted=(record or {}).get("accepted", ""), status=start.status)

    def sqp_phase(self, bar) -> None:
        """SQP iterations on the current set until every start has its certificate or the budget
        (``steps`` iterations this round) is used up; the system ends at the best start."""
        st, s = self.state, self.settings
        sqp = self.solver()
        if not sqp.starts:
            X0 = start_points(self.system.tunable, s, torch.Generator().manual_seed(self.seed))
            self.refresh_local(X0[0])
            try:
                sqp.initialise(X0, lambda X: self.evaluate(X, strict=0))
            except DivergenceError as e:
                raise self.diverged(e, "at the start point") from None
            for n, start in enumerate(sqp.starts):
                self.sqp_row(n, start)
            if self.validation is not None:
                self.validate(sqp.starts[sqp.best()].x, self.state.hard.get(_point_key(sqp.starts[sqp.best()].x), (math.nan,))[0])
            self.save()
        while st.phase_step < s.steps and any(start.status == "running" for start in sqp.starts) and not self.validation_stopped():
            if self.local is not None and st.phase_step and st.phase_step % s.validate_every == 0:
                # the visited states at the current point (the penalty moves with them): re-evaluate warm
                self.refresh_local(sqp.starts[sqp.best()].x)
                pruned = [n for n, start in enumerate(sqp.starts) if start.status == "pruned"]
                sqp.rescenario(lambda X: self.evaluate(X, strict=0))
                for n in pruned:
                    sqp.starts[n].status = "pruned"
            try:
                records = sqp.iterate(lambda X: self.evaluate(X))
            except DivergenceError as e:  # only from a rank mismatch; the SQP rejects diverging trials
                raise self.diverged(e, f"controller step {st.step}, round {st.round}") from None
            st.step += 1
            st.phase_step += 1
            if s.halve_every:
                if st.phase_step % s.halve_every == 0:
                    sqp.halve()
                sqp.settle()
            for record in records:
                self.sqp_row(record["start"], sqp.starts[record["start"]], record)
            best = sqp.starts[sqp.best()]
            bar.update(1)
            bar.set_postfix(worst=f"{float(best.J.max()):.4g}", stationarity=f"{best.certificate.measure:.2g}",
                            scenarios=st.signals.batch)
            if self.validation is not None and st.phase_step % s.validate_every == 0:
                x = best.x
                self.validate(x, self.state.hard.get(_point_key(x), (float(best.J.max()),))[0])
            if st.phase_step % s.checkpoint_every == 0:
                self.save()
        for start in sqp.starts:
            if start.status == "running":
                start.status = "validation" if self.validation_stopped() else "budget"
        if self.validation is not None and (st.last_validated or {}).get("step") != st.step:
            best = sqp.starts[sqp.best()]
            self.validate(best.x, self.state.hard.get(_point_key(best.x), (float(best.J.max()),))[0])
        set_tunable_vector(self.system, sqp.starts[sqp.best()].x)

    def controller_phase(self, bar) -> None:
        (self.sqp_phase if self.settings.method == "sqp" else self.adam_phase)(bar)

    def summary(self) -> tuple[str, dict | None, list[dict]]:
        """The SQP's stop reason, certificate and starts (``("", None, [])`` for Adam)."""
        if self._solver is None:
            return "", None, []
        sqp, tol = self._solver, self.settings.tolerance
        n = sqp.best()
        best = sqp.starts[n]
        m = best.certificate.measure
        reasons = {"converged": f"converged: stationarity {m:.3g} <= tolerance {tol:g}",
                   "budget": f"iteration budget used up ({self.settings.steps} per round): stationarity {m:.3g} > tolerance {tol:g}",
                   "collapsed": f"trust region collapsed (radius {best.radius:.3g}): stationarity {m:.3g} > tolerance {tol:g}",
                   "failed": f"QP subproblem failed ({best.last.get('error', '')})",
                   "diverged": "the start point diverged", "pruned": "pruned",
                   "validation": f"validation stopped improving ({self.settings.validation_patience} validations without a "
                                 f"new best): stationarity {m:.3g}"}
        where = f" (start {n} of {len(sqp.starts)})" if len(sqp.starts) > 1 else ""
        cert = {"measure": m, "tolerance": tol, "converged": best.status == "converged" or m <= tol,
                "active": best.certificate.active, "multipliers": best.certificate.multipliers, "start": n,
                "iterations": best.iterations}
        starts = [{"start": k, "objective": start.phi, "worst_cost": self.state.hard.get(_point_key(start.x), (float(start.J.max()),))[0],
                   "status": start.status, "iterations": start.iterations, "stationarity": start.certificate.measure}
                  for k, start in enumerate(sqp.starts)]
        return reasons.get(best.status, best.status) + where, cert, starts

    def use_pool_rows(self) -> None:
        """The training system and scenarios: the caller's, with the pool rows added so far."""
        system, signals = self.base
        added = self.state.pool_added
        if added:
            pool_system, pool_signals = self.pool
            system = join_scenarios([system, select_scenarios(pool_system, added)])
            signals = Sines.cat([signals, pool_signals[added]])
        self.system, self.state.signals, self._local = system, signals, None

    def robust_phase(self) -> None:
        """Judge the tuned point on the pool; add its worst violators and continue warm, or stop."""
        st, rob = self.state, self.settings.robust
        pool_system, pool_signals = self.pool
        set_tunable_vector(pool_system, tunable_vector(self.system))
        local = select_scenarios(pool_system, distributed.shard(pool_signals.batch)) if distributed.world()[1] > 1 else None
        try:
            current = float(self.costs(grad=False).max())
            with torch.no_grad():
                costs = all_costs(pool_system, pool_signals, self.metric, self.integrator, local)
        except DivergenceError as e:
            raise self.diverged(e, f"robust loop, round {st.round}") from None
        order = [int(i) for i in costs.argsort(descending=True) if int(i) not in st.pool_added]
        violators = [i for i in order if float(costs[i]) > current * (1.0 + rob.tol)][: rob.add]
        self.row("pool", worst_cost=current, pool_worst=float(costs.max()), pool_mean=float(costs.mean()),
                 pool_violators=int((costs > current * (1.0 + rob.tol)).sum()), added=_joined(violators))
        if not violators:
            st.done = True
            st.stop_reason = f"no pool scenario above the training worst case {current:.6g} (round {st.round})"
        else:
            st.pool_added = st.pool_added + violators
            self.use_pool_rows()
            st.round += 1
            st.phase_step = 0
            self._warm_restart(f"robust loop, round {st.round}")
        self.save()

    def _warm_restart(self, where: str) -> None:
        """Re-evaluate the SQP at its point on the grown scenario set, from the best start only."""
        if self._solver is None:
            return
        sqp = self._solver
        sqp.starts = [sqp.starts[sqp.best()]]
        try:
            sqp.rescenario(lambda X: self.evaluate(X, strict=0))
        except DivergenceError as e:
            raise self.diverged(e, where) from None
        self.sqp_row(0, sqp.starts[0])

    def grow_phase(self) -> None:
        (self.adversary_phase if self.settings.kind == "adversarial" else self.robust_phase)()

    def adversary_phase(self) -> None:
        """Search the worst signal for the frozen controller; add it, or stop when the worst case stopped growing."""
        st, adv = self.state, self.settings.adversary
        generator = torch.Generator().manual_seed(self.seed * 1_000_003 + st.round + 1)
        try:
            current = float(self.costs(grad=False).max())
            omega, found = find_worst_signal(self.system, self.metric, self.integrator, adv, generator)
        except DivergenceError as e:
            raise self.diverged(e, f"adversary search, round {st.round}") from None
        self.row("adversary", worst_cost=current, adversary_cost=found, adversary_frequency=float(omega[0, 0]))
        grew = found > current * (1.0 + adv.tol)
        st.stale = 0 if grew else st.stale + 1
        if st.stale >= adv.patience:
            st.done = True
            st.stop_reason = (f"worst case stopped growing in round {st.round} "
                              f"({st.stale} search(es) without growth; last {found:.6g} <= {current:.6g})")
        else:
            st.signals = Sines.cat([st.signals, sines_from_parameters(omega, adv.phases)])
            st.round += 1
            st.phase_step = 0
            self._warm_restart(f"controller, round {st.round}")
        self.save()


def tune(
    system: nn.Module,
    scenarios: Sines,
    metric: Metric,
    integrator: Integrator,
    settings: TunerSettings,
    *,
    seed: int = 0,
    checkpoint: str | os.PathLike | None = None,
    resume: bool = False,
    fingerprint: dict | None = None,
    progress: bool = True,
    pool: tuple[nn.Module, Sines] | None = None,
    validation: tuple[nn.Module, Sines] | None = None,
) -> TuningResult:
    """Tune ``system.tunable`` in place (sampled or adversarial, per ``settings.kind``; SQP or Adam,
    per ``settings.method``).

    A round is a controller phase (up to ``settings.steps`` SQP iterations or Adam steps on the
    current set) followed, for the adversarial tuner, by an adversary phase; the last round has no
    adversary phase.

    Args:
        scenarios: the bank (sampled) or the initial set ``W_0`` (adversarial).
        seed: seeds the SQP's random starts and the adversary's draws (one generator per round).
        checkpoint: file for checkpoints (``None``: no checkpoints).
        resume: continue from ``checkpoint`` if it exists.
        fingerprint: settings stored in the checkpoint; a resume with different ones is refused.
        progress: show a tqdm progress bar.
        pool: the robust loop's candidates ``(system built for them, their signals)``
            (``settings.robust``; :func:`torchvm.evaluation.build_fresh`).
        validation: the validation scenarios ``(system built for them, their signals)``
            (``settings.validation``; :func:`torchvm.evaluation.build_validation`).

    Raises:
        DivergenceError: a rollout diverged (for the SQP: at the configured start, or on the grown
            scenario set; a diverging trial point is only a rejected step); the last good state is
            checkpointed first.
    """
    check_parameter_names(system.tunable, settings)
    centre = tunable_vector(system)  # the configured start (before a resume moves the system)
    if settings.robust is not None and pool is None:
        raise ValueError("tuner.robust: the robust loop needs its candidate pool (tune(..., pool=(system, signals)))")
    if settings.validation and validation is None:
        raise ValueError("tuner.validation: the tuner needs its validation scenarios (tune(..., validation=(system, signals)))")
    local = LocalLimits(system, settings.local_limits, settings.limit_weight, settings.local_every) if settings.local_limits else None
    ck_path = Path(checkpoint) if checkpoint is not None else None
    opt = torch.optim.Adam(list(tunable_thetas(system).values()), lr=settings.lr)
    if resume and ck_path is not None and ck_path.exists():
        state = _load_checkpoint(ck_path, system, opt, fingerprint)
    else:
        state = _State(signals=scenarios)
    run = _Run(system, metric, integrator, settings, opt, state, ck_path, fingerprint, seed,
               time.perf_counter() - state.elapsed, pool, (system, scenarios), centre=centre,
               validation=validation if settings.validation else None, local=local)
    if state.pool_added:
        run.use_pool_rows()
    total = settings.steps * (settings.rounds + 1)
    with tqdm(total=total, initial=min(state.step, total), disable=not progress, desc="tuning",
              dynamic_ncols=True) as bar:
        while not state.done:
            run.controller_phase(bar)
            if state.round >= settings.rounds:
                state.done = True
                state.stop_reason = ("steps done" if settings.rounds == 0 else
                                     f"{settings.rounds} rounds done" if settings.kind == "adversarial" else
                                     f"{settings.rounds} robust rounds done")
            else:
                run.grow_phase()
    if settings.method == "sqp":
        set_tunable_vector(system, run.solver().starts[run.solver().best()].x)
    reason, cert, starts = run.summary()
    if reason:
        state.stop_reason = reason if settings.rounds == 0 else f"{state.stop_reason}; last round {reason}"
    validated = None
    if run.validation is not None:
        best = state.validated
        set_tunable_vector(system, best["x"])
        validated = {"count": run.validation[1].batch, "best": {k: v for k, v in best.items() if k != "x"},
                     "last": state.last_validated, "stopped": run.validation_stopped()}
        state.stop_reason += (f"; kept the best validated point (step {best['step']}: validation worst "
                              f"{best['worst_cost']:.6g}; the last one validated, step {state.last_validated['step']}: "
                              f"{state.last_validated['worst_cost']:.6g})")
    final = run.costs(grad=False)
    if not state.history or state.history[-1]["phase"] != "final":
        run.row("final", worst_cost=float(final.max()), worst_scenario=int(final.argmax()),
                mean_cost=float(final.mean()))
        run.save()
    return TuningResult(float(final.max()), state.signals, state.history, state.stop_reason, cert, starts,
                        list(state.pool_added), validated)
