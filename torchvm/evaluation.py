"""Evaluation beside the tuner: fresh scenario draws of a run's own distribution, a tuned point
judged on held-out draws, and the system a run was tuned on (with the robust loop's pool rows).

:mod:`torchvm.config` parses and builds; what simulates (held-out draws, the robust pool) lives
here. Seeds: held-out scenarios are drawn with ``seed + HELDOUT_SEED + i`` and the robust loop's
candidate pool with ``seed + POOL_SEED + i``, and the validation scenarios (``tuner.validation``)
with ``seed + VALIDATION_SEED + i`` (never the training draws, never each other's).
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from torch import nn

from torchvm import distributed
from torchvm.config import Config, build_metric, build_scenarios, build_system
from torchvm.signals import Sines
from torchvm.system import join_scenarios, scenario_buffers, select_scenarios
from torchvm.tuning import all_costs

__all__ = ["HELDOUT_SEED", "POOL_SEED", "VALIDATION_SEED", "build_fresh", "build_heldout", "build_validation",
           "evaluate_heldout", "training_system"]

#: Offset of the held-out draws' seeds.
HELDOUT_SEED = 1_000_003
#: Offset of the robust loop's pool seeds.
POOL_SEED = 2_000_003
#: Offset of the validation draws' seeds.
VALIDATION_SEED = 3_000_003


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
    return join_scenarios([system, select_scenarios(pool, added)]), cfg.scenarios.count + len(added)
