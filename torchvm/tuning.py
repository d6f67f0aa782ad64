"""Min-max tuning of the controller parameters ``theta`` over scenarios (paper Sec. V.B).

- Sampled: ``min_theta max_{w in W} L(theta, w)`` over a fixed bank ``W`` (Adam; hard max or a
  smooth log-sum-exp).
- Adversarial (paper eq. 10): alternate the controller update on ``W_k`` with a search for the
  worst parameterised signal ``w(omega)`` (Adam ascent on ``omega``, controller frozen), and add it:
  ``W_{k+1} = W_k + {w(omega*)}``. Stops after ``rounds`` rounds, or when the worst case stops
  growing: the worst signal found has not exceeded the worst case on ``W_k`` by more than ``tol``
  (relative) in ``patience`` consecutive searches.

The loss is the worst case plus a soft-limit regulariser on the physical values,
``weight · Σ_p max(0, ln value_p − ln limit_p)²`` (the paper's, in θ). Gradients come from the rollout
(backpropagation through the solver, or the adjoint method, per the :class:`Integrator`).

A run can be checkpointed (atomic writes) and resumed bit-for-bit: the Adam state, ``theta``,
the scenario set, the history and the position in the schedule are saved; the adversary's
random draws come from a generator seeded by ``(seed, round)``.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import os
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import Tensor, nn
from tqdm.auto import tqdm

from torchvm import distributed
from torchvm.errors import CheckpointError
from torchvm.components import PositiveParameter
from torchvm.io import write_atomic
from torchvm.metrics import Metric
from torchvm.rollout import DivergenceError, Integrator, rollout_costs, tunable_thetas
from torchvm.signals import Sines, random_sine_parameters, sines_from_parameters
from torchvm.system import select_scenarios

__all__ = [
    "AdversarySettings",
    "TunerSettings",
    "TuningResult",
    "soft_limit_penalty",
    "worst_case",
    "all_costs",
    "find_worst_signal",
    "tune",
    "save_atomic",
    "write_history_csv",
]

CHECKPOINT_VERSION = 1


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
class TunerSettings:
    """Controller optimisation settings.

    Attributes:
        kind: ``"sampled"`` or ``"adversarial"``.
        lr: Adam step size on ``theta``.
        steps: Adam steps (per round for the adversarial tuner).
        max: ``"hard"`` (max over scenarios) or ``"logsumexp"`` (``T log sum exp(L / T)``).
        temperature: ``T`` of the log-sum-exp.
        limits: soft upper limits on physical values, ``{parameter name: limit}``.
        limit_weight: weight of the soft-limit penalty.
        checkpoint_every: controller steps between checkpoints.
        adversary: settings of the adversarial search (adversarial tuner only).
    """

    kind: str = "sampled"
    lr: float = 0.05
    steps: int = 100
    max: str = "hard"
    temperature: float = 0.01
    limits: Mapping[str, float] = field(default_factory=dict)
    limit_weight: float = 1.0
    checkpoint_every: int = 10
    adversary: AdversarySettings | None = None

    def __post_init__(self) -> None:
        if self.kind not in ("sampled", "adversarial"):
            raise ValueError(f"tuner.kind: must be 'sampled' or 'adversarial', got {self.kind!r}")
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
        if self.kind == "adversarial" and self.adversary is None:
            raise ValueError("tuner.adversary: required by the adversarial tuner")
        if self.kind == "sampled" and self.adversary is not None:
            raise ValueError("tuner.adversary: only used by the adversarial tuner (kind is 'sampled')")

    @property
    def rounds(self) -> int:
        return 0 if self.adversary is None else self.adversary.rounds


@dataclass
class TuningResult:
    """Outcome of :func:`tune`.

    Attributes:
        cost: final worst-case cost over the final scenario set (no penalty).
        signals: the final scenario set.
        history: one row per controller step, adversary search and the final state.
        stop_reason: why the run ended.
    """

    cost: float
    signals: Sines
    history: list[dict]
    stop_reason: str


def soft_limit_penalty(tunable: Mapping[str, PositiveParameter], limits: Mapping[str, float], weight: float) -> Tensor:
    """``weight · Σ_p max(0, θ_p − ln(limit_p / scale_p))²`` over the limited parameters (scalar):
    the paper's regulariser (eq. regularization), quadratic in how far ``ln value`` exceeds
    ``ln limit``."""
    some = next(iter(tunable.values())).theta
    total = some.new_zeros(())
    for name, limit in limits.items():
        p = tunable[name]
        total = total + (torch.relu(p.theta - torch.log(limit / p.scale)) ** 2).sum()
    return weight * total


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
        ``omega (1, 1 + n_w)`` of the best signal seen, and its cost.
    """
    dtype = next(system.parameters()).dtype
    n_w = system.n_w
    with frozen(system):
        omega = random_sine_parameters(settings.candidates, n_w, settings.frequency_max, generator, dtype)
        if settings.candidates > settings.restarts:
            with torch.no_grad():
                costs = all_costs(system, sines_from_parameters(omega), metric, integrator)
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
            costs = rollout_costs(system, sines_from_parameters(omega), metric, integrator)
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


def _param_columns(system: nn.Module) -> dict[str, float | str]:
    """Physical parameter values for a history row (a per-axis value as a list string)."""
    out: dict[str, float | str] = {}
    for name, p in system.tunable.items():
        v = p.value.detach()
        out[name] = float(v) if v.ndim == 0 else str(v.tolist())
    return out


def _load_checkpoint(path: Path, system: nn.Module, opt: torch.optim.Optimizer, fingerprint) -> _State:
    try:
        ck = torch.load(path, weights_only=False)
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
        fields = {k: ck[k] for k in ("round", "phase_step", "step", "history", "done", "stop_reason", "elapsed", "stale")}
        return _State(signals=Sines.from_dict(ck["signals"]), **fields)
    except (KeyError, TypeError, RuntimeError) as exc:
        raise CheckpointError(f"{path}: incomplete checkpoint ({type(exc).__name__}: {exc})") from exc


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
    _local: nn.Module | None = None

    def elapsed(self) -> float:
        return time.perf_counter() - self.t_start

    def save(self) -> None:
        """Checkpoint the current state (atomic write; rank 0 only with a process group)."""
        if self.checkpoint_path is None or not distributed.is_writer():
            return
        st = self.state
        st.elapsed = self.elapsed()
        save_atomic(
            {
                "version": CHECKPOINT_VERSION,
                "tunable": {n: t.detach().clone() for n, t in tunable_thetas(self.system).items()},
                "optimizer": self.opt.state_dict(),
                "signals": st.signals.to_dict(),
                **{k: getattr(st, k) for k in ("round", "phase_step", "step", "history", "done", "stop_reason",
                                              "elapsed", "stale")},
                "fingerprint": self.fingerprint,
            },
            self.checkpoint_path,
        )

    def row(self, phase: str, **values) -> None:
        """Append a history row."""
        st = self.state
        st.history.append({"step": st.step, "round": st.round, "phase": phase, "scenarios": st.signals.batch,
                           **values, **_param_columns(self.system), "elapsed_s": self.elapsed()})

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

    def controller_phase(self, bar) -> None:
        """Adam steps on theta minimising the worst case over the current set (plus the penalty)."""
        st, s = self.state, self.settings
        while st.phase_step < s.steps:
            try:
                costs = self.costs()
            except DivergenceError as e:
                raise self.diverged(e, f"controller step {st.step}, round {st.round}") from None
            worst = costs.detach().max()
            penalty = soft_limit_penalty(self.system.tunable, s.limits, s.limit_weight)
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
            st.signals = Sines.cat([st.signals, sines_from_parameters(omega)])
            st.round += 1
            st.phase_step = 0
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
) -> TuningResult:
    """Tune ``system.tunable`` in place (sampled or adversarial, per ``settings.kind``).

    A round is a controller phase (``settings.steps`` Adam steps on the current set) followed,
    for the adversarial tuner, by an adversary phase; the last round has no adversary phase.

    Args:
        scenarios: the bank (sampled) or the initial set ``W_0`` (adversarial).
        seed: seeds the adversary's draws (one generator per round).
        checkpoint: file for checkpoints (``None``: no checkpoints).
        resume: continue from ``checkpoint`` if it exists.
        fingerprint: settings stored in the checkpoint; a resume with different ones is refused.
        progress: show a tqdm progress bar.

    Raises:
        DivergenceError: a rollout diverged; the last good state is checkpointed first.
    """
    unknown = sorted(set(settings.limits) - set(system.tunable))
    if unknown:
        raise ValueError(f"tuner.limits.{unknown[0]}: unknown parameter (tunable: {', '.join(system.tunable)})")
    ck_path = Path(checkpoint) if checkpoint is not None else None
    opt = torch.optim.Adam(list(tunable_thetas(system).values()), lr=settings.lr)
    if resume and ck_path is not None and ck_path.exists():
        state = _load_checkpoint(ck_path, system, opt, fingerprint)
    else:
        state = _State(signals=scenarios)
    run = _Run(system, metric, integrator, settings, opt, state, ck_path, fingerprint, seed,
               time.perf_counter() - state.elapsed)
    total = settings.steps * (settings.rounds + 1)
    with tqdm(total=total, initial=min(state.step, total), disable=not progress, desc="tuning",
              dynamic_ncols=True) as bar:
        while not state.done:
            run.controller_phase(bar)
            if state.round >= settings.rounds:
                state.done = True
                state.stop_reason = "steps done" if settings.kind == "sampled" else f"{settings.rounds} rounds done"
            else:
                run.adversary_phase()
    final = run.costs(grad=False)
    if not state.history or state.history[-1]["phase"] != "final":
        run.row("final", worst_cost=float(final.max()), worst_scenario=int(final.argmax()))
        run.save()
    return TuningResult(float(final.max()), state.signals, state.history, state.stop_reason)
