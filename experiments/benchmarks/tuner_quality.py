"""Benchmark (not a test): what each tuning method reaches, and how fast — Adam (the paper's method)
against the SQP min–max solver (the default), in one process on the same problems.

    python -m experiments.benchmarks.tuner_quality [--quick] [--problems P ...] [--out FILE] [--figure FILE]

Problems: the PD cart on the sampled bank of 400 sinusoids (Sec. VI.A), laparoscopy_7 (the seven
scenarios of Table III) and laparoscopy_50 (fifty random scenarios with one RCM each), each with
its experiment's configuration: the SQP with the experiment's settings (starts, halving, tolerance),
Adam with the paper's (the experiment's step size and step count). One thread; the kernel is
compiled before either method is timed. Reported per method: the worst case it ends at, its
iterations (SQP) or steps (Adam), its wall time, its certificate, and the wall time at which it
first came within 1 % of the other method's final worst case; the figure plots the worst case
against wall time.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from experiments.benchmarks.report import emit
from experiments.common import machine
from torchvm.config import build_metric, build_scenarios, build_system, parse_config
from torchvm.io import save_figure
from torchvm.rollout import rollout_costs
from torchvm.tuning import tune

ROOT = Path(__file__).resolve().parents[2]
#: ``label: (experiment, overrides for both methods, overrides for Adam)``.
CASES = {
    "PD cart, 400 sinusoids": ("pd_cart_l2_sampled", ("scenarios.count=400", "tuner.heldout=0"),
                               ("tuner.method=adam", "tuner.starts=1", "tuner.steps=150")),
    "laparoscopy_7": ("laparoscopy_7", (), ("tuner.method=adam", "tuner.steps=400")),
    "laparoscopy_50": ("laparoscopy_50", ("tuner.heldout=0",),
                       ("tuner.method=adam", "tuner.steps=1000", "tuner.starts=1", "tuner.halve_every=0")),
}
QUICK = ("integrator.horizon=0.2", "tuner.steps=3")


def quick(experiment: str, overrides) -> tuple[str, ...]:
    """``overrides`` with the quick settings (replacing the same keys; the Table III bank keeps its 7)."""
    extra = (*QUICK, *(() if experiment == "laparoscopy_7" else ("scenarios.count=4",)))
    keys = {e.split("=")[0] for e in extra}
    return (*(o for o in overrides if o.split("=")[0] not in keys), *extra)


def config(experiment: str, overrides) -> object:
    with initialize_config_dir(config_dir=str(ROOT / "configs"), version_base=None):
        return parse_config(OmegaConf.to_container(compose("config", overrides=[f"experiment={experiment}", *overrides]),
                                                   resolve=True))


def run(experiment: str, overrides) -> dict:
    """Tune once; the curve of the best worst case so far against wall time, and the end."""
    cfg = config(experiment, overrides)
    system = build_system(cfg.system, cfg.scenarios.count, cfg.seed)
    signals = build_scenarios(cfg.scenarios, system, cfg.seed)
    metric = build_metric(cfg.metric, system)
    with torch.no_grad():  # compile (or load) the kernel before the clock starts
        rollout_costs(system, signals, metric, cfg.integrator)
    result = tune(system, signals, metric, cfg.integrator, cfg.tuner, seed=cfg.seed, progress=False)
    rows = [r for r in result.history if r["phase"] == "controller"]
    times, worst, best = [], [], math.inf
    for r in rows:
        # Adam returns its last point; the SQP its best start, whose objective only falls
        best = r["worst_cost"] if cfg.tuner.method == "adam" else min(best, r["worst_cost"])
        times.append(r["elapsed_s"])
        worst.append(best)
    cert = result.certificate
    return {"method": "Adam" if cfg.tuner.method == "adam" else "SQP", "worst": result.cost, "times": times,
            "curve": worst, "wall": result.history[-1]["elapsed_s"], "iterations": result.history[-1]["step"],
            "certificate": f"{cert['measure']:.1e} {'≤' if cert['converged'] else '>'} {cert['tolerance']:g}" if cert else "-"}


def reached(res: dict, target: float) -> str:
    """Wall time at which ``res`` first came within 1 % of ``target``."""
    hit = next((t for t, w in zip(res["times"], res["curve"]) if w <= 1.01 * target), None)
    return "never" if hit is None else f"{hit:.1f} s"


def figure(results: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(4.2 * len(results), 3.6), layout="constrained")
    for ax, (label, pair) in zip(axes, results.items()):
        for res, color in zip(pair, ("tab:blue", "tab:orange")):
            ax.loglog(res["times"], res["curve"], color=color, label=f"{res['method']} ({res['worst']:.4g})")
        ax.set(title=label, xlabel="wall time [s]", ylabel="worst-case cost")
        ax.legend(fontsize="small")
    save_figure(fig, path)
    plt.close(fig)


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny settings (a smoke test)")
    ap.add_argument("--out", type=Path, default=None, help="write the table here")
    ap.add_argument("--figure", type=Path, default=None, help="write the worst case against wall time here")
    ap.add_argument("--problems", nargs="+", choices=list(CASES), default=list(CASES), help="a subset of the problems")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_default_dtype(torch.float64)
    results = {}
    for label in args.problems:
        experiment, common, adam = CASES[label]
        wrap = (lambda o: quick(experiment, o)) if args.quick else tuple  # noqa: E731
        sqp = run(experiment, wrap(common))
        paper = run(experiment, wrap((*common, *adam)))
        results[label] = (sqp, paper)
    lines = [f"Tuning methods on the same problems, one process, 1 thread, {machine()}"
             + (" (quick settings)" if args.quick else ""), "",
             "| problem | method | worst case | iterations / steps | wall [s] | certificate | within 1 % of the other's end |",
             "|---|---|---:|---:|---:|---|---:|"]
    for label, (sqp, paper) in results.items():
        for res, other in ((sqp, paper), (paper, sqp)):
            lines.append(f"| {label} | {res['method']} | {res['worst']:.5f} | {res['iterations']} | {res['wall']:.1f} "
                         f"| {res['certificate']} | {reached(res, other['worst'])} |")
    text = "\n".join(lines) + "\n"
    if args.figure:
        figure(results, args.figure)
    return emit(text, args.out)


if __name__ == "__main__":
    main()
