"""Typed run configuration mirroring the hydra config groups, with validation and builders.

Groups (``configs/``): ``system``, ``scenarios``, ``metric``, ``integrator``, ``tuner`` (and
``experiment``, which only overrides the others). :func:`parse_config` turns the resolved hydra
config (a plain dict) into a frozen :class:`Config`; errors are ``ConfigError`` naming the field,
e.g. ``scenarios.count: must be >= 1, got 0``. The builders check the config against the built
system (channels, parameter names) before anything is simulated.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import torch
from torch import nn

from torchvm import registry
from torchvm.metrics import Metric
from torchvm.rollout import Integrator
from torchvm.signals import Sines
from torchvm.system import check_system, join_scenarios, scenario_buffers
from torchvm.tuning import AdversarySettings, RobustSettings, TunerSettings, check_parameter_names

__all__ = [
    "ConfigError",
    "SystemConfig",
    "ScenarioConfig",
    "MetricConfig",
    "Config",
    "parse_config",
    "build_system",
    "build_scenarios",
    "build_metric",
    "check_against_system",
    "HELDOUT_SEED",
    "POOL_SEED",
    "VALIDATION_SEED",
    "build_fresh",
    "build_heldout",
    "build_validation",
    "training_system",
    "evaluate_heldout",
]

#: Held-out scenarios are drawn with ``seed + HELDOUT_SEED + i`` and the robust loop's candidate pool
#: with ``seed + POOL_SEED + i`` (never the training draws, never each other's).
HELDOUT_SEED = 1_000_003
POOL_SEED = 2_000_003
#: Validation scenarios (``tuner.validation``) are drawn with ``seed + VALIDATION_SEED + i``.
VALIDATION_SEED = 3_000_003

#: Scenario kinds whose parameters are the typed fields of :class:`ScenarioConfig`.
GENERIC_KINDS = {"sine_bank": ("f_min", "f_max"), "sum_of_sines": ("ranges", "terms", "amplitude_max"),
                 "random_sines": ("f_max",)}


class ConfigError(ValueError):
    """An invalid configuration; the message starts with the field at fault."""


#: The ``system`` group option for a user's own factory: ``system=custom system.factory=pkg.mod:fn``.
CUSTOM = "custom"


@dataclass(frozen=True)
class SystemConfig:
    """``name`` selects a system factory (:mod:`torchvm.registry`: a built-in name such as
    ``pd_cart`` or ``laparoscopy``, an installed entry point, or ``"package.module:factory"``);
    ``params`` are its keyword arguments.

    ``name = "custom"`` (the group option ``system=custom``) takes ``params = {"factory":
    "package.module:function", "params": {...}}`` and becomes that factory with those arguments."""

    name: str
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.name == CUSTOM:
            unknown = sorted(set(self.params) - {"factory", "params"})
            if unknown:
                raise ConfigError(f"system.{unknown[0]}: unknown key for system=custom (known: factory, params)")
            factory, params = self.params.get("factory"), self.params.get("params") or {}
            if not isinstance(factory, str) or not factory:
                raise ConfigError("system.factory: missing (system=custom needs system.factory=package.module:function)")
            if not isinstance(params, Mapping):
                raise ConfigError(f"system.params: must be a mapping of the factory's arguments, got {params!r}")
            object.__setattr__(self, "name", factory)
            object.__setattr__(self, "params", dict(params))
        try:
            registry.resolve("system", self.name, "system.name")
        except LookupError as exc:
            raise ConfigError(str(exc)) from None


@dataclass(frozen=True)
class ScenarioConfig:
    """The scenario bank (sampled tuner) or initial set (adversarial tuner).

    Attributes:
        kind: ``sine_bank`` (``eta_i sin(Omega_i t)``, exponential frequencies in ``[f_min, f_max]``),
            ``sum_of_sines`` (per channel, three sinusoids with frequencies in ``ranges``),
            ``random_sines`` (random draws of the adversary's parameterised signal, ``f_max``),
            or another scenario builder of :mod:`torchvm.registry` (e.g. ``laparoscopy_table3``,
            or ``"package.module:builder"``), which gets ``params``.
        count: number of scenarios.
    """

    kind: str = "sine_bank"
    count: int = 24
    f_min: float = 0.1
    f_max: float = 500.0
    ranges: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    terms: int = 3
    amplitude_max: float = 1.0
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        try:
            registry.resolve("scenarios", self.kind, "scenarios.kind")
        except LookupError as exc:
            raise ConfigError(str(exc)) from None
        if self.count < 1:
            raise ConfigError(f"scenarios.count: must be >= 1, got {self.count}")
        if not 0 < self.f_min <= self.f_max:
            raise ConfigError(f"scenarios.f_min: need 0 < f_min <= f_max, got f_min={self.f_min}, f_max={self.f_max}")
        if self.terms < 1:
            raise ConfigError(f"scenarios.terms: must be >= 1, got {self.terms}")
        if not self.amplitude_max > 0:
            raise ConfigError(f"scenarios.amplitude_max: must be > 0, got {self.amplitude_max}")
        if self.kind == "sum_of_sines" and not self.ranges:
            raise ConfigError("scenarios.ranges: sum_of_sines needs at least one channel range")
        for name, rng in self.ranges.items():
            if len(rng) != 2 or not 0 <= rng[0] <= rng[1]:
                raise ConfigError(f"scenarios.ranges.{name}: must be [min, max] with 0 <= min <= max, got {list(rng)}")


@dataclass(frozen=True)
class MetricConfig:
    """Split of ``w`` (channel names) and ``y`` (output indices) into the L2 and L-infinity parts
    (validated by :class:`~torchvm.metrics.Metric` when built against the system)."""

    l2_inputs: str | tuple[str, ...] = "all"
    l2_outputs: str | tuple[int, ...] = "all"
    linf_inputs: str | tuple[str, ...] = ()
    linf_outputs: str | tuple[int, ...] = ()
    eps: float = 1e-6
    tau: float = 0.01


@dataclass(frozen=True)
class Config:
    """A whole run."""

    name: str
    seed: int
    system: SystemConfig
    scenarios: ScenarioConfig
    metric: MetricConfig
    integrator: Integrator
    tuner: TunerSettings
    resume: bool = False
    progress: bool = True
    figures: bool = True
    threads: int = 1
    note: str = ""

    def __post_init__(self) -> None:
        if self.threads < 1:
            raise ConfigError(f"threads: must be >= 1, got {self.threads}")
        uses_linf = self.metric.linf_inputs not in ((), [])
        if uses_linf and self.integrator.fixed_step and self.metric.tau < self.integrator.dt / 2:
            raise ConfigError(
                f"metric.tau: must be >= integrator.dt / 2 = {self.integrator.dt / 2:g} "
                f"for a stable peak tracker, got {self.metric.tau}"
            )


# ----------------------------------------------------------------------------------- parsing


def _convert(where: str, value: Any, kind: Any) -> Any:
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    return kind(where, value)


def _optional_float(where: str, value: Any) -> float | None:
    return None if value is None else _convert(where, value, float)


def _names_or_all(where: str, value: Any) -> str | tuple:
    if value == "all":
        return "all"
    if isinstance(value, str) or not isinstance(value, list | tuple):
        raise ConfigError(f"{where}: must be 'all' or a list, got {value!r}")
    return tuple(value)


def _indices_or_all(where: str, value: Any) -> str | tuple:
    v = _names_or_all(where, value)
    if v != "all":
        for i in v:
            if isinstance(i, bool) or not isinstance(i, int):
                raise ConfigError(f"{where}: output indices must be integers, got {i!r}")
    return v


def _limits(where: str, value: Any) -> dict:
    """``{parameter name: limit}``; nested mappings are joined with dots, so that the command line
    override ``tuner.limits.spring.stiffness=300`` names the parameter ``spring.stiffness``."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: must be a mapping {{parameter: limit}}, got {value!r}")
    out = {}
    for k, v in value.items():
        if isinstance(v, Mapping):
            out.update({f"{k}.{name}": limit for name, limit in _limits(f"{where}.{k}", v).items()})
            continue
        out[k] = _convert(f"{where}.{k}", v, float)
        if not out[k] > 0:
            raise ConfigError(f"{where}.{k}: must be > 0, got {out[k]}")
    return out


def _bounds(where: str, value: Any) -> dict:
    """``{parameter name: (lower, upper)}`` on physical values; nested mappings are joined with dots
    (as :func:`_limits`)."""
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: must be a mapping {{parameter: [lower, upper]}}, got {value!r}")
    out = {}
    for k, v in value.items():
        if isinstance(v, Mapping):
            out.update({f"{k}.{name}": pair for name, pair in _bounds(f"{where}.{k}", v).items()})
            continue
        if not isinstance(v, list | tuple) or len(v) != 2:
            raise ConfigError(f"{where}.{k}: must be [lower, upper], got {v!r}")
        out[k] = (_convert(f"{where}.{k}", v[0], float), _convert(f"{where}.{k}", v[1], float))
    return out


def _ranges(where: str, value: Any) -> dict:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: must be a mapping {{channel: [min, max]}}, got {value!r}")
    out = {}
    for k, v in value.items():
        if not isinstance(v, list | tuple) or len(v) != 2:
            raise ConfigError(f"{where}.{k}: must be [min, max], got {v!r}")
        out[k] = (_convert(f"{where}.{k}", v[0], float), _convert(f"{where}.{k}", v[1], float))
    return out


def _mapping(where: str, value: Any) -> dict:
    if value is None:
        return {}
    if not isinstance(value, Mapping):
        raise ConfigError(f"{where}: must be a mapping, got {value!r}")
    return dict(value)


def _section(prefix: str, data: Any, cls: type, kinds: Mapping[str, Any]) -> Any:
    """Build dataclass ``cls`` from mapping ``data``, checking keys and types (missing keys: defaults)."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"{prefix}: expected a mapping, got {data!r}")
    known = {f.name for f in fields(cls)}
    for key in data:
        if key not in known:
            raise ConfigError(f"{prefix}.{key}: unknown key (known: {', '.join(sorted(known))})")
    kwargs = {k: _convert(f"{prefix}.{k}", v, kinds[k]) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _adversary(where: str, value: Any) -> AdversarySettings | None:
    if value is None:
        return None
    kinds = {"rounds": int, "iterations": int, "lr": float, "candidates": int, "restarts": int,
             "frequency_min": float, "frequency_max": float, "tol": float, "patience": int, "phases": bool}
    return _section(where, value, AdversarySettings, kinds)


def _robust(where: str, value: Any) -> RobustSettings | None:
    if value is None:
        return None
    return _section(where, value, RobustSettings, {"pool": int, "rounds": int, "add": int, "tol": float})


def parse_config(d: Mapping[str, Any]) -> Config:
    """Validate a resolved config dict (e.g. ``OmegaConf.to_container(cfg, resolve=True)``).

    Raises:
        ConfigError: naming the field at fault.
    """
    d = dict(d)
    sections = ("system", "scenarios", "metric", "integrator", "tuner")
    top = {"name": str, "seed": int, "resume": bool, "progress": bool, "figures": bool, "threads": int, "note": str}
    for key in d:
        if key not in top and key not in sections:
            raise ConfigError(f"{key}: unknown top-level key (known: {', '.join(list(top) + list(sections))})")
    for key in sections:
        if not isinstance(d.get(key), Mapping):
            raise ConfigError(f"{key}: missing config group")

    sys_d = dict(d["system"])
    if "name" not in sys_d:
        raise ConfigError("system.name: missing")
    system = SystemConfig(_convert("system.name", sys_d.pop("name"), str), sys_d)

    scenarios = _section(
        "scenarios", d["scenarios"], ScenarioConfig,
        {"kind": str, "count": int, "f_min": float, "f_max": float, "ranges": _ranges, "terms": int,
         "amplitude_max": float, "params": _mapping},
    )
    metric = _section(
        "metric", d["metric"], MetricConfig,
        {"l2_inputs": _names_or_all, "l2_outputs": _indices_or_all, "linf_inputs": _names_or_all,
         "linf_outputs": _indices_or_all, "eps": float, "tau": float},
    )
    integrator = _section(
        "integrator", d["integrator"], Integrator,
        {"method": str, "dt": float, "horizon": float, "rtol": float, "atol": float, "adjoint": bool, "bound": float,
         "fast": bool, "gradient": str},
    )
    tuner = _section(
        "tuner", d["tuner"], TunerSettings,
        {"kind": str, "method": str, "lr": float, "steps": int, "max": str, "temperature": float, "limits": _limits,
         "limit_weight": float, "bounds": _bounds, "checkpoint_every": int, "adversary": _adversary,
         "tolerance": float, "starts": int, "halve_every": int, "start_decades": float, "radius": float, "active_radius": _optional_float,
         "heldout": int, "robust": _robust, "weight_decay": float, "hessian": str, "memory": int, "dense_max": int,
         "validation": int, "validate_every": int, "validation_patience": int, "local_limits": _limits, "local_every": int},
    )
    kwargs = {k: _convert(k, d[k], kind) for k, kind in top.items() if k in d}
    if "name" not in kwargs:
        raise ConfigError("name: missing (the experiment name)")
    kwargs.setdefault("seed", 0)
    try:
        return Config(system=system, scenarios=scenarios, metric=metric, integrator=integrator, tuner=tuner, **kwargs)
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


# ---------------------------------------------------------------------------------- builders


@contextlib.contextmanager
def _default_dtype(dtype: torch.dtype) -> Iterator[None]:
    saved = torch.get_default_dtype()
    torch.set_default_dtype(dtype)
    try:
        yield
    finally:
        torch.set_default_dtype(saved)


def build_system(cfg: SystemConfig, scenario_count: int | None = None, seed: int = 0) -> nn.Module:
    """Instantiate the system, under float64 as the default dtype (the factory gets
    ``scenario_count`` and ``seed`` if it takes them);
    bad arguments raise ``ConfigError`` naming ``system.<arg>``; the result is checked against
    the closed-loop system protocol."""
    factory = registry.resolve("system", cfg.name, "system.name")
    try:
        with _default_dtype(torch.float64):  # the framework's dtype, whatever the caller's default
            system = registry.call_factory(factory, dict(cfg.params), scenario_count=scenario_count, seed=seed)
    except TypeError as exc:
        raise ConfigError(f"system: bad parameters for {cfg.name!r}: {exc}") from None
    except ValueError as exc:
        msg = str(exc)
        raise ConfigError(msg if msg.startswith("system.") else f"system.{msg}") from None
    try:
        check_system(system)
    except TypeError as exc:
        raise ConfigError(f"system.name: {cfg.name!r} built {exc}") from None
    return system


def build_scenarios(cfg: ScenarioConfig, system: nn.Module, seed: int) -> Sines:
    """The scenario bank, drawn deterministically from ``seed``; channel names checked against ``system``."""
    for name in cfg.ranges:
        if name not in system.channels:
            raise ConfigError(f"scenarios.ranges.{name}: unknown channel (channels: {', '.join(system.channels)})")
    builder = registry.resolve("scenarios", cfg.kind, "scenarios.kind")
    params = {k: getattr(cfg, k) for k in GENERIC_KINDS[cfg.kind]} if cfg.kind in GENERIC_KINDS else dict(cfg.params)
    try:
        signals = builder(system, cfg.count, seed, **params)
    except TypeError as exc:
        raise ConfigError(f"scenarios.params: bad parameters for {cfg.kind!r}: {exc}") from None
    except ValueError as exc:
        msg = str(exc)
        raise ConfigError(msg if msg.startswith("scenarios.") else f"scenarios.{msg}") from None
    if signals.batch != cfg.count or signals.n_w != system.n_w:
        raise ConfigError(f"scenarios.kind: {cfg.kind!r} built {signals.batch} scenarios of size {signals.n_w}, "
                          f"expected {cfg.count} of size {system.n_w}")
    return signals


def build_metric(cfg: MetricConfig, system: nn.Module) -> Metric:
    """The :class:`Metric` with channel names resolved against ``system.channels``."""
    try:
        return Metric.from_names(
            system.channels, system.n_w, system.n_y,
            cfg.l2_inputs, cfg.l2_outputs, cfg.linf_inputs, cfg.linf_outputs, cfg.eps, cfg.tau,
        )
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def check_against_system(cfg: Config, system: nn.Module) -> None:
    """Cross-checks needing the system: names in ``tuner.limits`` and ``tuner.bounds`` must be tunable
    physical parameters (not weight tensors); a
    system with per-scenario data needs exactly ``scenarios.count`` scenarios (so not the
    adversarial tuner, which adds scenarios)."""
    try:
        check_parameter_names(system.tunable, cfg.tuner)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    rows = scenario_buffers(system)
    if rows:
        if cfg.tuner.kind == "adversarial":
            raise ConfigError(f"tuner.kind: the adversarial tuner adds scenarios, but {cfg.system.name!r} holds "
                              f"per-scenario data ({', '.join(rows)})")
        count = next(iter(rows.values())).shape[0]
        if count != cfg.scenarios.count:
            raise ConfigError(f"scenarios.count: the system holds data for {count} scenarios, got {cfg.scenarios.count}")


def build_fresh(cfg: Config, count: int, offset: int = HELDOUT_SEED) -> tuple[nn.Module, Sines]:
    """At least ``count`` fresh scenarios of the run's own distribution: whole banks of
    ``scenarios.count`` drawn as the training bank is, with the seeds ``cfg.seed + offset + i``
    (:data:`HELDOUT_SEED` for held-out draws, :data:`POOL_SEED` for the robust loop's pool; never the
    training draws), and the system built for them (a system with per-scenario data, e.g. one RCM per
    scenario, is built for each bank and joined). A builder that ignores its seed (a fixed bank)
    gives the training scenarios again."""
    banks = -(-count // cfg.scenarios.count)
    systems, signals = [], []
    for i in range(banks):
        seed = cfg.seed + offset + i
        system = build_system(cfg.system, cfg.scenarios.count, seed)
        systems.append(system)
        signals.append(build_scenarios(cfg.scenarios, system, seed))
    joined = join_scenarios(systems)
    infos = [getattr(s, "build_info", None) or {} for s in systems]
    if banks > 1 and infos[0]:  # counts add up, per-scenario lists are joined
        joined.build_info = {k: sum(i[k] for i in infos) if isinstance(v, int) else
                             [x for i in infos for x in i[k]] if isinstance(v, list) else v for k, v in infos[0].items()}
    return joined, Sines.cat(signals)


def build_heldout(cfg: Config, count: int) -> tuple[nn.Module, Sines]:
    """:func:`build_fresh` with the held-out seeds."""
    return build_fresh(cfg, count, HELDOUT_SEED)


def build_validation(cfg: Config, count: int) -> tuple[nn.Module, Sines]:
    """:func:`build_fresh` with the validation seeds (apart from the training, held-out and pool ones)."""
    return build_fresh(cfg, count, VALIDATION_SEED)


def evaluate_heldout(cfg: Config, system: nn.Module, count: int) -> dict:
    """``system``'s tuned parameters judged on at least ``count`` fresh scenarios
    (:func:`build_heldout`): ``{"count", "seed", "worst_cost", "mean_cost"}`` (plus
    ``rcm_draws_rejected`` where the system draws RCMs); with a process group each rank simulates
    its shard."""
    import torch

    from torchvm import distributed
    from torchvm.system import select_scenarios
    from torchvm.tuning import all_costs

    fresh, signals = build_heldout(cfg, count)
    with torch.no_grad():
        for name, p in fresh.tunable.items():
            p.theta.copy_(system.tunable[name].theta)
        local = select_scenarios(fresh, distributed.shard(signals.batch)) if distributed.world()[1] > 1 else None
        costs = all_costs(fresh, signals, build_metric(cfg.metric, fresh), cfg.integrator, local)
    info = {"count": signals.batch, "seed": cfg.seed + HELDOUT_SEED, "worst_cost": float(costs.max()),
            "mean_cost": float(costs.mean())}
    rejected = (getattr(fresh, "build_info", None) or {}).get("rcm_draws_rejected")
    if rejected is not None:
        info["rcm_draws_rejected"] = rejected
    return info


def training_system(cfg: Config, doc: Mapping) -> tuple[nn.Module, int]:
    """The system a run was tuned on, rebuilt from its configuration and its ``tuned_params.json``
    document: with the robust loop's added pool scenarios (``doc["robust"]["added"]``) joined to the
    training ones. Returns ``(system, scenario count)``."""
    system = build_system(cfg.system, cfg.scenarios.count, cfg.seed)
    added = ((doc.get("robust") or {}).get("added")) or []
    if not added or not scenario_buffers(system):
        return system, cfg.scenarios.count + len(added)
    pool, _ = build_fresh(cfg, cfg.tuner.robust.pool, POOL_SEED)
    from torchvm.system import select_scenarios

    return join_scenarios([system, select_scenarios(pool, added)]), cfg.scenarios.count + len(added)
