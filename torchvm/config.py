"""Typed run configuration mirroring the hydra config groups, with validation and builders.

Groups (``configs/``): ``system``, ``scenarios``, ``metric``, ``integrator``, ``tuner`` (and
``experiment``, which only overrides the others). :func:`parse_config` turns the resolved hydra
config (a plain dict) into a frozen :class:`Config`; errors are ``ConfigError`` naming the field,
e.g. ``scenarios.count: must be >= 1, got 0``. The builders check the config against the built
system (channels, parameter names) before anything is simulated.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Collection, Iterator, Mapping
from dataclasses import dataclass, field, fields
from typing import Any

import torch
from torch import nn

from torchvm import registry
from torchvm.metrics import Metric
from torchvm.plant import Plant
from torchvm.rollout import Integrator
from torchvm.signals import Sines
from torchvm.system import check_system, scenario_buffers
from torchvm.tuning import AdversarySettings, RobustSettings, TunerSettings, check_parameter_names

__all__ = [
    "ConfigError",
    "SystemConfig",
    "ScenarioConfig",
    "MetricConfig",
    "Config",
    "parse_config",
    "recorded_system",
    "build_system",
    "build_scenarios",
    "build_metric",
    "check_against_system",
]

#: Scenario kinds whose parameters are the typed fields of :class:`ScenarioConfig`.
GENERIC_KINDS = {"sine_bank": ("f_min", "f_max"), "sum_of_sines": ("ranges", "terms", "amplitude_max"),
                 "random_sines": ("f_max",)}


class ConfigError(ValueError):
    """An invalid configuration; the message starts with the field at fault."""


#: The most scenarios a configuration may ask for (a bank's draws are held in memory at once).
MAX_SCENARIOS = 1_000_000
#: Seeds are integers in ``[0, MAX_SEED]`` (offsets such as the held-out seeds are added to them).
MAX_SEED = 2**62

def _check_count(count: int) -> int:
    if count < 1:
        raise ConfigError(f"scenarios.count: must be >= 1, got {count}")
    if count > MAX_SCENARIOS:
        raise ConfigError(f"scenarios.count: must be <= {MAX_SCENARIOS}, got {count}")
    return count


def _check_seed(seed: int) -> int:
    if not 0 <= seed <= MAX_SEED:
        raise ConfigError(f"seed: must be in [0, {MAX_SEED}], got {seed}")
    return seed


#: The ``system`` group option for a user's own factory: ``system=custom system.factory=pkg.mod:fn``.
CUSTOM = "custom"


@dataclass(frozen=True)
class SystemConfig:
    """``name`` selects a system factory (:mod:`torchvm.registry`: a built-in name such as
    ``pd_cart`` or ``laparoscopy``, an installed entry point, or ``"package.module:factory"``);
    ``params`` are its keyword arguments.

    ``name = "custom"`` (the group option ``system=custom``) takes ``params = {"factory":
    "package.module:function", "params": {...}}`` and becomes that factory with those arguments.

    ``trust_code``: whether a dotted-path ``name`` may be imported (:mod:`torchvm.registry`: a
    configuration read from a run file is data, and names code only with the caller's opt-in)."""

    name: str
    params: Mapping[str, Any] = field(default_factory=dict)
    trust_code: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.params, Mapping):
            raise ConfigError(f"system: must be a mapping of the factory's arguments, got {self.params!r}")
        for key in self.params:
            if not isinstance(key, str):
                raise ConfigError(f"system: parameter names must be strings, got {key!r}")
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
            registry.resolve("system", self.name, "system.name", self.trust_code)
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
        count: number of scenarios (at most :data:`MAX_SCENARIOS`).
        trust_code: whether a dotted-path ``kind`` may be imported (as :class:`SystemConfig`).
    """

    kind: str = "sine_bank"
    count: int = 24
    f_min: float = 0.1
    f_max: float = 500.0
    ranges: Mapping[str, tuple[float, float]] = field(default_factory=dict)
    terms: int = 3
    amplitude_max: float = 1.0
    params: Mapping[str, Any] = field(default_factory=dict)
    trust_code: bool = False

    def __post_init__(self) -> None:
        try:
            registry.resolve("scenarios", self.kind, "scenarios.kind", self.trust_code)
        except LookupError as exc:
            raise ConfigError(str(exc)) from None
        _check_count(self.count)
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
    """A whole run.

    ``trust_code`` mirrors the top-level key of ``configs/config.yaml``; it grants nothing by
    itself (a file cannot vouch for itself): the caller of :func:`parse_config` says what it trusts,
    and ``train.py`` trusts what is typed on its command line."""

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
    trust_code: bool = False

    def __post_init__(self) -> None:
        _check_seed(self.seed)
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


def _trusts(trusted: bool | Collection[str], name: Any) -> bool:
    return trusted is True or (not isinstance(trusted, bool) and isinstance(name, str) and name in trusted)


def _system_section(value: Mapping, trusted: bool | Collection[str]) -> SystemConfig:
    sys_d = dict(value)
    if "name" not in sys_d:
        raise ConfigError("system.name: missing")
    name = _convert("system.name", sys_d.pop("name"), str)
    return SystemConfig(name, sys_d, _trusts(trusted, sys_d.get("factory") if name == CUSTOM else name))


def recorded_system(config: Any, *, trusted: bool | Collection[str] = False) -> tuple[SystemConfig, int | None, int]:
    """What rebuilding a recorded run's system needs from its configuration (the ``config`` of a
    ``tuned_params.json``): ``(system, scenarios.count or None, seed)``, each checked as
    :func:`parse_config` checks it; the other groups are not read (a partial configuration will do).
    ``trusted`` as in :func:`parse_config` (loading a run trusts nothing by default).

    Raises:
        ConfigError: naming the field at fault.
    """
    if not isinstance(config, Mapping):
        raise ConfigError(f"config: expected a mapping (the run's configuration), got {type(config).__name__}")
    if not isinstance(config.get("system"), Mapping):
        raise ConfigError("system.name: missing (the run's system configuration)" if "system" not in config else
                          f"system: expected a mapping, got {type(config['system']).__name__}")
    system = _system_section(config["system"], trusted)
    seed = _check_seed(_convert("seed", config.get("seed", 0), int))
    scenarios = config.get("scenarios")
    if scenarios is None:
        return system, None, seed
    if not isinstance(scenarios, Mapping):
        raise ConfigError(f"scenarios: expected a mapping (the scenarios group), got {type(scenarios).__name__}")
    count = scenarios.get("count")
    if count is not None:
        count = _check_count(_convert("scenarios.count", count, int))
    return system, count, seed


def parse_config(d: Mapping[str, Any], *, trusted: bool | Collection[str] = False) -> Config:
    """Validate a resolved config dict (e.g. ``OmegaConf.to_container(cfg, resolve=True)``).

    ``trusted``: the dotted-path factories (``system.name``/``system.factory``, ``scenarios.kind``)
    the caller vouches for: ``True`` (all), ``False`` (none: registered names only) or a collection
    of names (``train.py``: those typed on its command line). The dict's own ``trust_code`` key
    grants nothing.

    Raises:
        ConfigError: naming the field at fault.
    """
    if not isinstance(d, Mapping):
        raise ConfigError(f"config: expected a mapping of the config groups, got {type(d).__name__}")
    d = dict(d)
    sections = ("system", "scenarios", "metric", "integrator", "tuner")
    top = {"name": str, "seed": int, "resume": bool, "progress": bool, "figures": bool, "threads": int, "note": str,
           "trust_code": bool}
    for key in d:
        if key not in top and key not in sections:
            raise ConfigError(f"{key}: unknown top-level key (known: {', '.join(list(top) + list(sections))})")
    for key in sections:
        if key not in d:
            raise ConfigError(f"{key}: missing config group")
        if not isinstance(d[key], Mapping):
            raise ConfigError(f"{key}: expected a mapping (the {key} group), got {type(d[key]).__name__} {d[key]!r:.80}")

    system = _system_section(d["system"], trusted)

    scenario_d = d["scenarios"]
    if isinstance(scenario_d, Mapping) and "trust_code" in scenario_d:
        raise ConfigError("scenarios.trust_code: unknown key (trust is the caller's to give, not the file's)")
    scenarios = _section(
        "scenarios", {**scenario_d, "trust_code": _trusts(trusted, scenario_d.get("kind"))}, ScenarioConfig,
        {"kind": str, "count": int, "f_min": float, "f_max": float, "ranges": _ranges, "terms": int,
         "amplitude_max": float, "params": _mapping, "trust_code": bool},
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
    factory = registry.resolve("system", cfg.name, "system.name", cfg.trust_code)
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
    builder = registry.resolve("scenarios", cfg.kind, "scenarios.kind", cfg.trust_code)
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
    check_actuator_step(cfg.integrator, system)


#: The largest ``dt / τ`` for which a fixed-step method is stable on a first-order state ``ẋ = −x/τ``.
STABLE_STEP = {"rk4": 2.785, "euler": 2.0, "midpoint": 2.0, "heun3": 2.51}


def check_actuator_step(integrator: Integrator, system: nn.Module) -> None:
    """A closed loop on a plant with actuator states (a lag, a delay) is integrated stably by a
    fixed-step method only with ``dt`` below its stability limit times the shortest time constant:
    :class:`ConfigError` naming ``integrator.dt`` otherwise (rather than a rollout that diverges)."""
    plant = getattr(system, "plant", None)
    if not isinstance(plant, Plant) or not integrator.fixed_step or integrator.method not in STABLE_STEP:
        return
    shortest = plant.shortest_time_constant()
    if shortest is None:
        return
    tau, kind, joint = shortest
    limit = STABLE_STEP[integrator.method] * tau
    if integrator.dt >= limit:
        raise ConfigError(f"integrator.dt: {integrator.dt:g} s is too long for the plant's actuators: {integrator.method} is "
                          f"stable on a first-order state only for dt < {STABLE_STEP[integrator.method]:g} × its time "
                          f"constant, and the shortest is {tau:.3g} s ({joint}'s {kind}); use integrator.dt < {limit:.3g}")
