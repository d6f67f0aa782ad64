"""Where ``system.name`` and ``scenarios.kind`` of a run configuration are looked up.

A name resolves, in this order, to

1. a built-in entry of :data:`SYSTEMS` / :data:`SCENARIOS` (or one added with :func:`register`),
2. an installed package's entry point in the group ``torchvm.systems`` / ``torchvm.scenarios``
   (``[project.entry-points."torchvm.systems"] my_robot = "my_pkg.systems:my_robot"``),
3. a dotted path ``"package.module:attribute"``, imported on demand — **only with the caller's
   explicit opt-in** (``trust_code=True``),

so a user's own system joins ``train.py`` without editing torchvm.

**A run folder is data, not code.** A ``tuned_params.json`` records its configuration, and
rebuilding its system must never import or call something the file names: a colleague's run or
one downloaded with a paper would otherwise run its author's code. So a dotted path resolves
only where the caller says it trusts it: ``trust_code=True`` of :func:`torchvm.deploy.load_system`,
``ControllerRuntime.from_run`` and :func:`torchvm.export.export_run`, ``--trust-code`` of
``python -m torchvm.export``, and in ``train.py`` a dotted path typed on the command line (or
``trust_code=true`` typed there). Built-in names and installed entry points are registered
code and always resolve.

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

#: System factories by name; the built-ins (``pd_cart``, ``pd_cart_closed_form``, ``laparoscopy``)
#: and those added with :func:`register`.
SYSTEMS: dict[str, Callable] = {}
#: Scenario builders by name; the built-ins (``sine_bank``, ``sum_of_sines``, ``random_sines``,
#: ``laparoscopy_table3``) and those added with :func:`register`.
SCENARIOS: dict[str, Callable] = {}
_TABLES = {"system": (SYSTEMS, "torchvm.systems"), "scenarios": (SCENARIOS, "torchvm.scenarios")}


def register(kind: str, name: str, factory: Callable) -> None:
    """Add ``factory`` under ``name`` (``kind``: ``"system"`` or ``"scenarios"``)."""
    _TABLES[kind][0][name] = factory


def resolve(kind: str, name: object, field: str, trust_code: bool = False) -> Callable:
    """The factory called ``name``; raises ``LookupError`` whose message starts with ``field``.

    A dotted path is imported only with ``trust_code=True`` (module docstring); without it, the
    error names the opt-in and nothing is imported."""
    table, group = _TABLES[kind]
    if not isinstance(name, str) or not name:
        raise LookupError(f"{field}: must be a non-empty string (a registered name or 'package.module:function'), "
                          f"got {name!r}")
    if name in table:
        return table[name]
    for ep in entry_points(group=group):
        if ep.name == name:
            return ep.load()
    if ":" in name:
        if not trust_code:
            raise LookupError(
                f"{field}: {name!r} is a dotted path to code outside the registry; it is not imported unless the "
                f"caller trusts it: pass trust_code=True (python -m torchvm.export --trust-code; train.py: name it on "
                f"the command line, or add trust_code=true there), or register it as a {group!r} entry point")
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

    SYSTEMS.update(pd_cart=pd_cart_closed_loop, pd_cart_closed_form=PDCart, laparoscopy=laparoscopy_system)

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

    SCENARIOS.update(sine_bank=bank, sum_of_sines=sums, random_sines=random, laparoscopy_table3=table3)


_builtins()
