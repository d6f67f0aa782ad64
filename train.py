"""Tune a closed-loop system from a hydra configuration.

    python train.py                                   # short default experiment (pd_cart_quick)
    python train.py experiment=pd_cart_l2_adversarial
    python train.py -m experiment=pd_cart_l2_sampled scenarios.count=24,40,80,400
    python train.py hydra.run.dir=RUN resume=true     # continue a killed run in RUN

Each run writes into its hydra output directory: ``tuned_params.json``, ``history.csv``,
``scenarios.pt`` (final scenario set), ``checkpoint.pt`` and figures (``cost_history.png``,
``parameters.png``). Every job's configuration is composed and validated before hydra starts (and
before any run folder is made): a broken config — an unknown group option or key, or a bad value —
fails with a message naming the field and exit status 2; a diverging rollout stops the run naming
the scenario and time, after the last good state was checkpointed (exit status 3); ``resume=true``
with a ``checkpoint.pt`` that cannot be resumed from (truncated, of other settings) stops naming the
file and why (exit status 4).

Your own system: ``python train.py system=custom system.factory=my_pkg.my_module:factory
system.params.k=30`` (the factory gets ``system.params`` as keyword arguments; see docs/tutorials/own_robot.md).
Systems are built in float64, the framework's dtype.

Code named by a dotted path runs only where the person at the command line named it: a factory
typed on the command line (``system.factory=…``, ``system.name=…``, ``scenarios.kind=…``) is
imported; one that reaches the composed configuration from a file (an experiment yaml, a
``--config-dir`` of another run) needs ``trust_code=true`` typed on the command line, and is
otherwise refused with a config error naming that opt-in (:mod:`torchvm.registry`).
"""

from __future__ import annotations

import itertools
import logging
import os
import shutil
import sys
import tempfile
from pathlib import Path

import hydra
import torch
from hydra import compose, initialize_config_dir
from hydra.core.hydra_config import HydraConfig
from hydra.core.override_parser.overrides_parser import OverridesParser
from hydra.errors import HydraException
from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from torchvm import distributed
from torchvm.config import (
    Config,
    ConfigError,
    build_metric,
    build_scenarios,
    build_system,
    check_against_system,
    parse_config,
)
from torchvm.evaluation import POOL_SEED, build_fresh, build_validation, evaluate_heldout
from torchvm.io import save_figure, save_tuned_params
from torchvm.errors import CheckpointError, DivergenceError
from torchvm.tuning import TuningResult, tune, write_history_csv

log = logging.getLogger("train")

#: Keys that do not change the result (not part of the checkpoint fingerprint).
RUNTIME_KEYS = ("resume", "progress", "figures", "threads", "note", "trust_code")
#: Keys whose values may name code (a dotted path ``package.module:function``).
CODE_KEYS = ("system.name", "system.factory", "scenarios.kind")
CONFIGS = Path(__file__).resolve().parent / "configs"
#: Most jobs of a multirun sweep whose configs are validated before hydra starts.
PREFLIGHT_JOBS = 64

def _label(system, name: str) -> str:
    p = system.tunable[name]
    return f"{p.name or name} [{p.unit}]" if p.unit else (p.name or name)


def write_figures(result: TuningResult, out: Path, system, optimum: tuple[float, float] | None = None) -> None:
    """``cost_history.png`` (worst case per controller step, one line per SQP start) and
    ``parameters.png`` (parameter paths, with the known optimum ``optimum`` of a two-parameter
    problem marked)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in result.history if r["phase"] == "controller"]
    starts = sorted({r.get("start", 0) for r in rows})
    paths = {n: [r for r in rows if r.get("start", 0) == n] for n in starts}
    best = result.certificate["start"] if result.certificate else 0
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for n, path in paths.items():
        ax.semilogy([r["step"] for r in path], [r["worst_cost"] for r in path], lw=2 if n == best else 0.8,
                    color="tab:blue" if n == best else "0.6", label="tuned start" if n == best and len(paths) > 1 else None)
    for r in result.history:
        if r["phase"] == "adversary":
            ax.axvline(r["step"], color="0.8", lw=0.8, zorder=0)
    ax.set(xlabel="controller step (SQP iteration)" if result.certificate else "controller step",
           ylabel="worst-case cost", title="Tuning history")
    if len(paths) > 1:
        ax.legend()
    fig.tight_layout()
    save_figure(fig, out / "cost_history.png")
    plt.close(fig)

    names = [n for n, p in system.tunable.items() if p.theta.ndim == 0]  # scalar parameters
    fig, ax = plt.subplots(figsize=(4.5, 4))
    if len(names) == 2:
        a, b = names
        for n, path in paths.items():
            ax.loglog([r[a] for r in path], [r[b] for r in path], "-", color="k" if n == best else "0.7", lw=1 if n == best else 0.6)
            ax.plot(path[0][a], path[0][b], "o", color="tab:blue", ms=4, label="start" if n == starts[0] else None)
        ax.plot(float(system.tunable[a].value.detach()), float(system.tunable[b].value.detach()), "*", color="tab:red", ms=12, label="tuned")
        if optimum is not None:
            ax.plot(*optimum, "x", color="tab:green", ms=10, mew=2, label="H∞ optimum")
        ax.set(xlabel=_label(system, a), ylabel=_label(system, b), title="Parameter trajectory")
        ax.legend()
    else:
        path = paths[best]
        for n in names:
            ax.semilogy([r["step"] for r in path], [r[n] for r in path], label=_label(system, n))
        ax.set(xlabel="controller step", ylabel="value", title="Parameters")
        ax.legend(fontsize="small")
    fig.tight_layout()
    save_figure(fig, out / "parameters.png")
    plt.close(fig)


def build(config: Config):
    """The system, scenarios and metric of ``config``, cross-checked; raises ``ConfigError``."""
    system = build_system(config.system, config.scenarios.count, config.seed)
    scenarios = build_scenarios(config.scenarios, system, config.seed)
    metric = build_metric(config.metric, system)
    check_against_system(config, system)
    return system, scenarios, metric


def heldout_report(config: Config, system, result: TuningResult) -> dict:
    """The tuned point on ``tuner.heldout`` fresh scenarios (:func:`torchvm.config.evaluate_heldout`),
    beside the training worst case and mean."""
    final = result.history[-1]
    info = {**evaluate_heldout(config, system, config.tuner.heldout), "training_worst_cost": final["worst_cost"],
            "training_mean_cost": final.get("mean_cost")}
    log.info("held out: worst %.6g, mean %.6g over %d fresh scenarios (training: worst %.6g, mean %.6g)",
             info["worst_cost"], info["mean_cost"], info["count"], info["training_worst_cost"], info["training_mean_cost"])
    return info


def hinf_comparison(config: Config, system) -> dict | None:
    """For the PD cart systems: the true H∞ norm (python-control) at the tuned ``(k, b)`` beside the
    true optimum, ``{"k", "b", "hinf", "optimum", "optimum_k", "optimum_b", "gap"}``; else ``None``."""
    if config.system.name not in ("pd_cart", "pd_cart_closed_form"):
        return None
    from torchvm.baselines import pd_cart_hinf, pd_cart_hinf_optimum

    mass = float(config.system.params.get("mass", 1.0))
    k, b = (float(system.tunable[n].value.detach()) for n in ("spring.stiffness", "damper.damping"))
    # two starts: the paper's optimum and the tuned point (so the optimum reported is never above it)
    best, k_opt, b_opt = pd_cart_hinf_optimum(mass, starts=((237.68, 50.0), (k, b)))
    hinf = pd_cart_hinf(k, b, mass)
    return {"k": k, "b": b, "hinf": hinf, "optimum": best, "optimum_k": k_opt, "optimum_b": b_opt, "gap": hinf / best - 1}


def run(config: Config, config_dict: dict, out: Path) -> dict:
    """Build everything from ``config`` (validating against the system), tune, write the outputs.

    Returns:
        The ``tuned_params.json`` document.
    """
    torch.set_num_threads(config.threads)
    if config.note:
        log.info("%s: %s", config.name, config.note)
    system, scenarios, metric = build(config)
    fingerprint = {k: v for k, v in config_dict.items() if k not in RUNTIME_KEYS}
    out = Path(distributed.broadcast_object(str(out)))  # every rank reads rank 0's checkpoint; only rank 0 writes
    robust = config.tuner.robust
    pool = build_fresh(config, robust.pool, POOL_SEED) if robust else None
    validation = build_validation(config, config.tuner.validation) if config.tuner.validation else None
    result = tune(
        system,
        scenarios,
        metric,
        config.integrator,
        config.tuner,
        seed=config.seed,
        checkpoint=out / "checkpoint.pt",
        resume=config.resume,
        fingerprint=fingerprint,
        progress=config.progress and distributed.is_writer(),
        pool=pool,
        validation=validation,
    )
    heldout = heldout_report(config, system, result) if config.tuner.heldout else None
    if not distributed.is_writer():
        return {}
    log.info("stopped: %s", result.stop_reason)
    if result.certificate:
        cert = result.certificate
        log.info("certificate: stationarity %.3g %s tolerance %g; active scenarios %s with multipliers %s",
                 cert["measure"], "<=" if cert["converged"] else ">", cert["tolerance"], cert["active"],
                 ", ".join(f"{v:.3g}" for v in cert["multipliers"]))
    hinf = hinf_comparison(config, system)
    if hinf:
        log.info("true H-inf norm at k = %.5g N/m, b = %.5g N s/m: %.5f (python-control); the optimum %.5f at "
                 "k = %.5g, b = %.5g: %+.2f %%", hinf["k"], hinf["b"], hinf["hinf"], hinf["optimum"],
                 hinf["optimum_k"], hinf["optimum_b"], 100 * hinf["gap"])
    if heldout is not None:
        result.history.append({"step": result.history[-1]["step"], "phase": "heldout", "scenarios": heldout["count"],
                               "worst_cost": heldout["worst_cost"], "mean_cost": heldout["mean_cost"]})
    write_history_csv(result.history, out / "history.csv")
    torch.save(result.signals.to_dict(), out / "scenarios.pt")
    final = result.history[-2 if heldout else -1]
    doc = save_tuned_params(
        out / "tuned_params.json",
        system,
        result.cost,
        result.signals.batch,
        config_dict,
        extra={"name": config.name, "method": config.tuner.method, "stop_reason": result.stop_reason,
               "steps": final["step"], "wall_s": final["elapsed_s"], "mean_cost": final.get("mean_cost"),
               "certificate": result.certificate,
               "robust": {"pool": pool[1].batch, "seed": config.seed + POOL_SEED, "added": result.pool_added} if robust else None,
               "starts": result.starts, "heldout": heldout, "hinf": hinf, "system_info": getattr(system, "build_info", {}),
               "validation": result.validation},
    )
    if config.figures:
        write_figures(result, out, system, (hinf["optimum_k"], hinf["optimum_b"]) if hinf else None)
    return doc


def trusted_code(overrides: list[str]) -> bool | set[str]:
    """What a job's command-line ``overrides`` vouch for: every dotted path with ``trust_code=true``,
    else the values typed for :data:`CODE_KEYS` (see the module docstring)."""
    names: set[str] = set()
    for o in OverridesParser.create().parse_overrides(overrides):
        key = o.get_key_element().lstrip("+~")
        value = o.value() if not o.is_sweep_override() else None
        if key == "trust_code" and value is True:
            return True
        if key in CODE_KEYS and isinstance(value, str):
            names.add(value)
    return names


def _jobs(overrides: list[str]) -> list[list[str]]:
    """The override lists of the jobs a (multi)run starts: sweeps (``a=1,2``) expanded."""
    parsed = OverridesParser.create().parse_overrides(overrides)
    choices = [[f"{o.get_key_element()}={v}" for v in o.sweep_string_iterator()] if o.is_sweep_override() else [o.input_line]
               for o in parsed if not o.get_key_element().lstrip("+~").startswith("hydra.")]
    return [list(job) for job in itertools.islice(itertools.product(*choices), PREFLIGHT_JOBS)]


def preflight(argv: list[str]) -> None:
    """Compose and validate the configuration of every job the way hydra will, before hydra starts
    (so a broken config leaves no run folder); print ``config error: …`` and exit 2 on the first
    error. Command lines with hydra flags other than ``-m``/``--multirun`` are left to hydra."""
    overrides = [a for a in argv if a not in ("-m", "--multirun")]
    if any(a.startswith("-") for a in overrides):
        return
    try:
        jobs = _jobs(overrides)
        with initialize_config_dir(config_dir=str(CONFIGS), version_base=None):
            for job in jobs:
                config_dict = OmegaConf.to_container(compose("config", overrides=job), resolve=True, throw_on_missing=True)
                build(parse_config(config_dict, trusted=trusted_code(job)))
    except (ConfigError, HydraException, OmegaConfBaseException) as exc:
        print(f"config error: {exc}", file=sys.stderr)
        sys.exit(2)


def _remove_if_empty(out: Path) -> None:
    """Remove a run folder that holds nothing but hydra's own files (a start that failed)."""
    if out.is_dir() and all(p.name in (".hydra", "train.log") for p in out.iterdir()):
        shutil.rmtree(out)


@hydra.main(version_base=None, config_path="configs", config_name="config")
def main(cfg: DictConfig) -> float:
    distributed.init_from_environment()
    out = Path(HydraConfig.get().runtime.output_dir)
    try:
        config_dict = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
        config = parse_config(config_dict, trusted=trusted_code(list(HydraConfig.get().overrides.task)))
        doc = run(config, config_dict, out)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        _remove_if_empty(out)
        sys.exit(2)
    except DivergenceError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(3)
    except CheckpointError as exc:
        print(f"checkpoint error: {exc}", file=sys.stderr)
        sys.exit(4)
    if not doc:  # a rank other than 0 of a distributed run
        return float("nan")
    params = ", ".join(f"{n} = {p['value']:.6g} {p['unit']}" for n, p in doc["parameters"].items())
    log.info("cost %.6g over %d scenarios; %s; written to %s", doc["cost"], doc["scenarios"], params, out)
    return doc["cost"]


def _other_rank_arguments(argv: list[str]) -> list[str]:
    """Under ``torchrun``, ranks other than 0 keep hydra's files out of the run folder (rank 0's)."""
    if int(os.environ.get("RANK", "0")) == 0:
        return argv
    scratch = tempfile.mkdtemp(prefix=f"torchvm-rank{os.environ['RANK']}-")
    return [a for a in argv if not a.startswith(("hydra.run.dir=", "hydra.sweep.dir="))] + [
        f"hydra.run.dir={scratch}", "hydra.output_subdir=null", "hydra/job_logging=disabled"]


if __name__ == "__main__":
    preflight(sys.argv[1:])
    sys.argv = [sys.argv[0], *_other_rank_arguments(sys.argv[1:])]
    main()
