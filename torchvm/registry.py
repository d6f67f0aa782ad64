"""Where ``system.name`` and ``scenarios.kind`` of a run configuration are looked up.

A name resolves, in this order, to

1. a built-in entry of :data:`SYSTEMS` / :data:`SCENARIOS` (or one added with :func:`register`),
2. an installed package's entry point in the group ``torchvm.systems`` / ``torchvm.scenarios``
   (``[project.entry-points."torchvm.systems"] my_robot = "my_pkg.systems:my_robot"``),
3. a dotted path ``"package.module:attribute"``, imported on demand,

so a user's own system joins ``train.py`` without editing torchvm.

Protocols: a **system factory** is called with the ``system`` config's parameters as keyword
arguments, plus ``scenario_count`` and ``seed`` (the run's) if its signature takes them (for
per-scenario data such as random RCMs), and returns a closed-loop system
(:class:`~torchvm.system.ClosedLoopSystem`). A **scenario builder** is called as
``builder(system, count, seed, **params)`` and returns a :class:`~torchvm.signals.Sines` of
``count`` scenarios.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable
from importlib.metadata import entry_points

__all__ = ["SYSTEMS", "SCENARIOS", "register", "resolve", "call_factory"]

SYSTEMS: dict[str, Callable] = {}
SCENARIOS: dict[str, Callable] = {}
_TABLES = {"system": (SYSTEMS, "torchvm.systems"), "scenarios": (SCENARIOS, "torchvm.scenarios")}


def register(kind: str, name: str, factory: Callable) -> None:
    """Add ``factory`` under ``name`` (``kind``: ``"system"`` or ``"scenarios"``)."""
    _TABLES[kind][0][name] = factory


def resolve(kind: str, name: str, field: str) -> Callable:
    """The factory called ``name``; raises ``LookupError`` whose message starts with ``field``."""
    table, group = _TABLES[kind]
    if name in table:
        return table[name]
    for ep in entry_points(group=group):
        if ep.name == name:
            return ep.load()
    if ":" in name:
        module, _, attribute = name.partition(":")
        try:
            obj = importlib.import_module(module)
            for part in attribute.split("."):
                obj = getattr(obj, part)
        except (ImportError, AttributeError) as exc:
            raise LookupError(f"{field}: cannot import {name!r} ({type(exc).__name__}: {exc})") from None
        if not callable(obj):
            raise LookupError(f"{field}: {name!r} is not callable")
        return obj
    installed = sorted(ep.name for ep in entry_points(group=group))
    known = sorted(table) + installed
    raise LookupError(f"{field}: unknown {kind} {name!r} (known: {', '.join(known)}; or a dotted path 'package.module:factory')")


def call_factory(factory: Callable, params: dict, **context) -> object:
    """``factory(**params)`` plus those of ``context`` its signature accepts."""
    try:
        accepted = inspect.signature(factory).parameters
    except (TypeError, ValueError):
        accepted = {}
    extra = {k: v for k, v in context.items() if k in accepted and k not in params}
    return factory(**params, **extra)


def _builtins() -> None:
    from .signals import random_sine_parameters, sine_bank, sines_from_parameters, sum_of_sines
    from .systems import PDCart
    from .systems.cart import pd_cart_closed_loop
    from .systems.laparoscopy import laparoscopy_system, table3_signals
    from .systems.quadruped import quadruped_pushes, quadruped_system

    SYSTEMS.update(pd_cart=pd_cart_closed_loop, pd_cart_closed_form=PDCart, laparoscopy=laparoscopy_system,
                   quadruped=quadruped_system)

    def dtype_of(system):
        return next(system.parameters()).dtype

    import torch

    def bank(system, count, seed, f_min=0.1, f_max=500.0):
        return sine_bank(count, system.n_w, f_min, f_max, torch.Generator().manual_seed(seed), dtype_of(system))

    def sums(system, count, seed, ranges, terms=3, amplitude_max=1.0):
        g = torch.Generator().manual_seed(seed)
        return sum_of_sines(count, system.n_w, system.channels, ranges, terms, amplitude_max, g, dtype_of(system))

    def random(system, count, seed, f_max=500.0):
        g = torch.Generator().manual_seed(seed)
        return sines_from_parameters(random_sine_parameters(count, system.n_w, f_max, g, dtype_of(system)))

    def table3(system, count, seed):
        if count != 7:
            raise ValueError(f"scenarios.count: laparoscopy_table3 has the 7 scenarios of paper Table III, got {count}")
        return table3_signals(system.channels, system.n_w, dtype_of(system))

    SCENARIOS.update(sine_bank=bank, sum_of_sines=sums, random_sines=random, laparoscopy_table3=table3,
                     quadruped_pushes=quadruped_pushes)


_builtins()
