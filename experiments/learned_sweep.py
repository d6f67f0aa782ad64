"""The learned laparoscopy_50 design selected by validation, under the linear design's limits: a sweep.

    python -m experiments.learned_sweep            # every run (each a few minutes of CPU), reuses finished ones
    python -m experiments.learned_sweep --quick    # tiny settings, for the tests
    python -m experiments.learned_sweep --only base --only decay_1e-4

Every run starts at the committed linear laparoscopy_50 SQP design
(``experiments/results/laparoscopy/runs/laparoscopy_50``) with some of its elements learned (the
options of ``experiments/learned_components.py``) and is tuned by the limited-memory SQP on the same
50 training scenarios, with

- **validation** (``tuner.validation``): 50 fresh scenarios of the same distribution (validation
  seeds, apart from the training and the held-out ones), judged forward-only every 5 iterations;
  the best validated iterate is kept, and the run stops after 3 validations in a row without a new
  best (at most 60 iterations);
- **the same limits for learned and linear elements**: the linear ones as in the linear run
  (``tuner.limits``: 3 000 N/m, 30 N·s/m) and, for each learned element, the same soft limit on its
  local stiffness (EE-ref spring, ``∂F/∂z``, 3 000 N/m) or damping (J1/J4 dampers, ``∂F/∂ż``, 30,
  as their linear parts) over the states the training rollouts visit (``tuner.local_limits``,
  :mod:`torchvm.local_limits`).

Swept one factor at a time around the base (all three elements learned, two hidden layers of 32,
weight decay 1e-6, as the committed learned run): the weight decay (1e-4, 1e-2), which elements are
learned (the EE-ref spring alone; the spring and the J1 damper: today's ablation says the J4 damper
overfits) and the hidden width (16). Each design is judged on the 200 held-out scenarios of the
committed table (``experiments/learned_components.py``), with the largest local stiffness and damping
over the training and the held-out rollouts (every 5th point of the time grid) and the energy audit
of the held-out rollouts, beside the two linear min–max designs on the same scenarios.

Writes under ``OUT`` (default ``experiments/results/learned_sweep``): ``runs/<name>/`` (the
``tuned_params.json`` with its weights file, ``history.csv``), ``results.json`` and ``table.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from experiments.common import machine, open_results, save_results, write_table
from experiments.learned_components import (HELDOUT, LAPAROSCOPY_LEARNED, LINEAR_LAPAROSCOPY, audit_energy, heldout_config,
                                            heldout_costs, linear_values)
from torchvm.config import build_metric, build_scenarios, build_system, parse_config
from torchvm.evaluation import build_validation
from torchvm.io import load_tuned_params, save_tuned_params
from torchvm.local_limits import local_maxima
from torchvm.rollout import rollout_costs
from torchvm.tuning import tune, write_history_csv

ROOT = Path(__file__).resolve().parents[1]
#: The limits of the linear run, applied to the learned elements' local rates.
LOCAL_LIMITS = {"ee_ref_spring": 3000.0, "j1_damper": 30.0, "j4_damper": 30.0}
#: name -> (learned elements, hidden layers, weight decay)
RUNS = {
    "base": (("ee_ref_spring", "j1_damper", "j4_damper"), (32, 32), 1e-6),
    "decay_1e-4": (("ee_ref_spring", "j1_damper", "j4_damper"), (32, 32), 1e-4),
    "decay_1e-2": (("ee_ref_spring", "j1_damper", "j4_damper"), (32, 32), 1e-2),
    "spring_only": (("ee_ref_spring",), (32, 32), 1e-6),
    "spring_j1": (("ee_ref_spring", "j1_damper"), (32, 32), 1e-6),
    "hidden_16": (("ee_ref_spring", "j1_damper", "j4_damper"), (16, 16), 1e-6),
}
VALIDATION = 50
EVERY = 5  # the time-grid stride of the reported local maxima


def run_config(name: str, quick: bool) -> dict:
    """The run configuration of sweep entry ``name``."""
    elements, hidden, decay = RUNS[name]
    linear_doc = json.loads((LINEAR_LAPAROSCOPY / "laparoscopy_50" / "tuned_params.json").read_text())
    config = json.loads(json.dumps(linear_doc["config"]))
    hidden = [4, 4] if quick else list(hidden)
    config.update(name=f"sweep_{name}", resume=True, progress=False, figures=False)
    config["system"] = {**config["system"], "initial": linear_values(linear_doc),
                        "learned": {e: {"hidden": hidden, **LAPAROSCOPY_LEARNED[e]} for e in elements}}
    config["tuner"].update(method="sqp", starts=1, halve_every=0, heldout=0, robust=None, weight_decay=decay,
                           steps=2 if quick else 60, validation=2 if quick else VALIDATION, validate_every=1 if quick else 5,
                           validation_patience=3, local_limits={e: LOCAL_LIMITS[e] for e in elements},
                           local_every=1 if quick else 50)
    if quick:  # the eager path, a few milliseconds of horizon (a laparoscopy kernel compiles for tens of seconds)
        config["integrator"].update(horizon=0.004, fast=False)
        config["scenarios"]["count"] = 2
    return config


def tuned(config: dict, out: Path) -> tuple[dict, object]:
    """Tune ``config`` into ``out`` (reused when finished, resumed from its checkpoint otherwise);
    ``(tuned_params document, the tuned system)``."""
    cfg = parse_config(config)
    system = build_system(cfg.system, cfg.scenarios.count, cfg.seed)
    if not (out / "tuned_params.json").exists():
        signals = build_scenarios(cfg.scenarios, system, cfg.seed)
        metric = build_metric(cfg.metric, system)
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.process_time()
        result = tune(system, signals, metric, cfg.integrator, cfg.tuner, seed=cfg.seed, checkpoint=out / "checkpoint.pt",
                      resume=True, progress=False, validation=build_validation(cfg, cfg.tuner.validation))
        final = result.history[-1]
        write_history_csv(result.history, out / "history.csv")
        save_tuned_params(out / "tuned_params.json", system, result.cost, signals.batch, config,
                          extra={"name": cfg.name, "method": cfg.tuner.method, "stop_reason": result.stop_reason,
                                 "steps": final["step"], "wall_s": final["elapsed_s"], "cpu_s": time.process_time() - t0,
                                 "mean_cost": final.get("mean_cost"), "certificate": result.certificate,
                                 "validation": result.validation})
        (out / "checkpoint.pt").unlink(missing_ok=True)
    load_tuned_params(out / "tuned_params.json", system)
    return json.loads((out / "tuned_params.json").read_text()), system


def judge(config: dict, system, learned: dict | None, quick: bool) -> dict:
    """Training and held-out costs, local maxima and the held-out energy audit of ``system``."""
    cfg = parse_config(config)
    signals = build_scenarios(cfg.scenarios, system, cfg.seed)
    metric = build_metric(cfg.metric, system)
    elements = list(LOCAL_LIMITS)
    every = 1 if quick else EVERY
    with torch.no_grad():
        train = rollout_costs(system, signals, metric, cfg.integrator)
    held, fresh, held_signals, held_cfg = heldout_costs(heldout_config(config, learned, quick), system, 2 if quick else HELDOUT)
    return {"train_worst": float(train.max()), "train_mean": float(train.mean()),
            "heldout_worst": float(held.max()), "heldout_mean": float(held.mean()),
            "local_train": local_maxima(system, signals, cfg.integrator, elements, every),
            "local_heldout": local_maxima(fresh, held_signals, held_cfg.integrator, elements, every),
            "audit_heldout": audit_energy(fresh, held_signals, held_cfg.integrator)}


def linear_rows(quick: bool) -> dict:
    """The two committed linear min–max designs judged the same way (their own training scenarios)."""
    out = {}
    for name in ("laparoscopy_50", "laparoscopy_7"):
        doc = json.loads((LINEAR_LAPAROSCOPY / name / "tuned_params.json").read_text())
        config = json.loads(json.dumps(doc["config"]))
        if quick:
            config["integrator"].update(horizon=0.004, fast=False)
            config["scenarios"]["count"] = 2 if config["system"].get("rcm_std", 0) > 0 else config["scenarios"]["count"]
        cfg = parse_config(config)
        system = build_system(cfg.system, cfg.scenarios.count, cfg.seed)
        load_tuned_params(LINEAR_LAPAROSCOPY / name / "tuned_params.json", system)
        out[name] = judge(config, system, None, quick)
    return out


def table(results: dict, quick: bool) -> str:
    lin = results.get("linear", {})
    best_linear = min((r["heldout_worst"] for r in lin.values()), default=float("nan"))
    goal = 0.9 * best_linear
    lines = ["## The learned laparoscopy_50 design under the linear design's limits, selected by validation"
             + (" (quick mode: tiny settings, not results)" if quick else ""), "",
             f"Machine: {machine()}, 1 torch thread. Held-out: the {HELDOUT} fresh scenarios of the committed table. "
             f"Local rates: the largest λ_max(sym ∂F/∂z) of the EE-ref spring [N/m] and ∂F/∂ż of the J1 / J4 dampers "
             f"[N m s/rad] over the rollouts (every {EVERY}th point of the time grid); limits {LOCAL_LIMITS['ee_ref_spring']:g} "
             f"and {LOCAL_LIMITS['j1_damper']:g}. The goal: held-out worst ≤ 0.9 × the best linear design's "
             f"= {goal:.5f}.", "",
             "| design | learned | hidden | weight decay | iterations (kept) | train worst | validation worst | held-out worst "
             "| held-out mean | vs best linear | EE-ref stiffness max (train / held-out) | J1 / J4 damping max (held-out) | audit |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]

    def rates(r):
        a, b = r["local_train"], r["local_heldout"]
        return (f"{a['ee_ref_spring']:.0f} / {b['ee_ref_spring']:.0f}", f"{b['j1_damper']:.2f} / {b['j4_damper']:.2f}")

    for name, r in lin.items():
        s, d = rates(r)
        lines.append(f"| linear ({name} SQP run) | – | – | – | – | {r['train_worst']:.5f} | – | {r['heldout_worst']:.5f} | "
                     f"{r['heldout_mean']:.5f} | {100 * (r['heldout_worst'] / best_linear - 1):+.1f} % | {s} | {d} | "
                     f"{'holds' if r['audit_heldout']['holds'] else 'FAILS'} |")
    for name, r in results.get("runs", {}).items():
        s, d = rates(r)
        v = r["validation"] or {}
        best = v.get("best", {})
        lines.append(f"| {name} | {', '.join(e.split('_')[0] if e != 'ee_ref_spring' else 'EE-ref' for e in r['elements'])} | "
                     f"{'×'.join(map(str, r['hidden']))} | {r['weight_decay']:g} | {r['steps']} ({best.get('step', '–')}) | "
                     f"{r['train_worst']:.5f} | {best.get('worst_cost', float('nan')):.5f} | {r['heldout_worst']:.5f} | "
                     f"{r['heldout_mean']:.5f} | {100 * (r['heldout_worst'] / best_linear - 1):+.1f} % | {s} | {d} | "
                     f"{'holds' if r['audit_heldout']['holds'] else 'FAILS'} |")
    runs = results.get("runs", {})
    if runs:
        name, r = min(runs.items(), key=lambda kv: kv[1]["heldout_worst"])
        verdict = "met" if r["heldout_worst"] <= goal else f"NOT met ({r['heldout_worst']:.5f} > {goal:.5f})"
        lines += ["", f"Best held-out worst case: {name}, {r['heldout_worst']:.5f} "
                  f"({100 * (r['heldout_worst'] / best_linear - 1):+.1f} % against the best linear design); the goal is {verdict}.",
                  "", "Stop reasons:", ""]
        lines += [f"- {n}: {x['stop_reason']} (CPU {x['cpu_s']:.0f} s)" for n, x in runs.items()]
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny settings (tests)")
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "learned_sweep")
    ap.add_argument("--only", choices=list(RUNS), action="append", help="run only these entries (repeatable)")
    ap.add_argument("--report-only", action="store_true", help="run nothing: the table of OUT/results.json")
    args = ap.parse_args(argv)
    out = args.out
    path, results = open_results(out, args.quick)
    names = [] if args.report_only else (args.only or (["base", "spring_j1"] if args.quick else list(RUNS)))
    if names and "linear" not in results:
        results["linear"] = linear_rows(args.quick)
        save_results(path, results)
    for name in names:
        elements, hidden, decay = RUNS[name]
        config = run_config(name, args.quick)
        doc, system = tuned(config, out / "runs" / name)
        row = {"elements": list(elements), "hidden": config["system"]["learned"][elements[0]]["hidden"], "weight_decay": decay,
               "steps": doc.get("steps"), "stop_reason": doc.get("stop_reason"), "cpu_s": doc.get("cpu_s"),
               "wall_s": doc.get("wall_s"), "validation": doc.get("validation"),
               **judge(config, system, config["system"]["learned"], args.quick)}
        results.setdefault("runs", {})[name] = row
        save_results(path, results)
    write_table(out, table(results, args.quick))
    return results


if __name__ == "__main__":
    main()
