"""PD cart experiments of the paper (Sec. VI.A): Table I and the cost landscapes (Figs. 9-11).

    python -m experiments.pd_cart_table            # full runs, reuses finished runs
    python -m experiments.pd_cart_table --quick    # tiny settings and five runs (QUICK_RUNS), for the tests

Every run tunes the framework-built cart (``system=pd_cart``, on the fast path): the sampled banks of
24, 40, 80 and 400 sinusoids with five seeds each (the seed draws the directions of the sinusoids),
the 24 and 40 banks once more with the paper's Adam step (1.0), and the adversarial L2 and L-inf
runs with the paper's 500 ascent iterations per search. ``train.py`` runs each experiment (hydra
``experiment=...``) into ``OUT/runs/<name>`` (skipped when its ``tuned_params.json`` exists; an
unfinished run is resumed), then this writes

- ``OUT/table.md``: cost, k, b of the seed-0 runs beside the paper's Table I, the true H-infinity
  norm (python-control) at each tuned point and the true optimum; the spread over seeds;
- ``OUT/landscape_<name>.png``: the estimated worst-case cost over a log-spaced (k, b) grid with
  the run's final scenario set and the optimiser's path, beside the true H-infinity landscape.
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

from torchvm.baselines import pd_cart_hinf, pd_cart_hinf_landscape, pd_cart_hinf_optimum
from torchvm.config import build_metric, parse_config
from torchvm.systems.cart import pd_cart_closed_loop
from torchvm.rollout import parameter_sweep
from torchvm.io import save_figure
from torchvm.signals import Sines

#: Paper Table I: (cost, k, b).
PAPER_TRUE_GAIN = (5.5362, 237.68, 50.0)
#: The cart's parameter names (``torchvm.systems.cart``).
K, B = "spring.stiffness", "damper.damping"


@dataclass(frozen=True)
class Run:
    name: str
    label: str
    experiment: str
    overrides: tuple[str, ...] = ()
    paper: tuple[float, float, float] | None = None

    @property
    def adversarial(self) -> bool:
        return "adversarial" in self.experiment

    @property
    def l2(self) -> bool:
        return "linf" not in self.experiment


SEEDS = (0, 1, 2, 3, 4)
PAPER_SAMPLED = {24: (4.9681, 231.11, 48.51), 40: (4.9675, 230.91, 48.56), 80: (4.9299, 259.91, 47.61),
                 400: (4.9692, 254.18, 48.26)}
#: The paper's method: Adam with a fixed step (150 steps on the sampled banks, 30 per adversarial round),
#: and the paper's adversarial signal eta sin(Omega t).
ADAM = ("tuner.method=adam", "tuner.starts=1")
ADAM_SAMPLED = (*ADAM, "tuner.steps=150")


def _sampled(n: int, s: int, adam: bool) -> Run:
    suffix = (f"_seed{s}" if s else "") + ("_adam" if adam else "")
    label = f"{n} Scenarios" + (f" (seed {s})" if s else "")
    return Run(f"l2_sampled_{n}{suffix}", label, "pd_cart_l2_sampled",
               (f"scenarios.count={n}", f"seed={s}", *(ADAM_SAMPLED if adam else ())), PAPER_SAMPLED[n] if not s else None)


RUNS = (
    *(_sampled(n, s, adam) for adam in (False, True) for n in PAPER_SAMPLED for s in SEEDS),
    # the paper's Adam step (footnote: 1.0) instead of 0.05, for the small banks
    *(Run(f"l2_sampled_{n}_paper_step", f"{n} Scenarios, Adam step 1.0", "pd_cart_l2_sampled",
          (f"scenarios.count={n}", "seed=0", *ADAM_SAMPLED, "tuner.lr=1.0"), None) for n in (24, 40)),
    Run("l2_adversarial", "Adversarial", "pd_cart_l2_adversarial", (), (5.4942, 244.24, 49.63)),
    Run("linf_adversarial", "Adversarial (L-inf cost)", "pd_cart_linf_adversarial", (), None),
    Run("l2_adversarial_adam", "Adversarial", "pd_cart_l2_adversarial", (*ADAM, "tuner.adversary.phases=false"),
        (5.4942, 244.24, 49.63)),
    Run("linf_adversarial_adam", "Adversarial (L-inf cost)", "pd_cart_linf_adversarial",
        (*ADAM, "tuner.adversary.phases=false"), None),
    # the SQP with the paper's adversarial signal, to separate the solver from the signal class
    Run("l2_adversarial_paper_signal", "Adversarial, paper's signal", "pd_cart_l2_adversarial",
        ("tuner.adversary.phases=false",), None),
)


def is_adam(r: Run) -> bool:
    return "tuner.method=adam" in r.overrides


#: The runs of the main tables (seed 0 of each experiment, per method); the others measure the spread.
MAIN = [r for r in RUNS if "_seed" not in r.name and "paper_step" not in r.name]

QUICK = ("integrator.horizon=0.3", "tuner.steps=2", "tuner.lr=0.2", "tuner.heldout=0")
QUICK_ADVERSARY = ("tuner.adversary.rounds=1", "tuner.adversary.iterations=2", "tuner.adversary.candidates=4",
                   "tuner.adversary.restarts=1")


#: The runs of ``--quick``: the smallest and the largest bank, both adversarial costs, and one Adam run.
QUICK_RUNS = ("l2_sampled_24", "l2_sampled_400", "l2_adversarial", "linf_adversarial", "l2_sampled_24_adam")


def _commands(out: Path, runs: list[Run], quick: bool) -> list[tuple[str, list[str]]]:
    """One ``train.py`` command line per run (the runs' own folders; unfinished ones resume)."""
    train = [sys.executable, str(ROOT / "train.py")]
    cmds = []
    for r in runs:
        extra = [*QUICK, *(QUICK_ADVERSARY if r.adversarial else ())] if quick else []
        overrides = [o for o in r.overrides if not (quick and o.startswith(("tuner.lr", "tuner.steps")))]
        args = [f"experiment={r.experiment}", *overrides, f"hydra.run.dir={out / 'runs' / r.name}", "progress=false",
                "resume=true", *extra]
        cmds.append((r.name, train + args))
    return cmds


def run_all(out: Path, quick: bool = False, jobs: int = 2, names: list[str] | None = None) -> dict[str, Path]:
    """Run (or reuse, or resume) the experiments; returns ``{name: run directory}``."""
    runs = [r for r in RUNS if names is None or r.name in names]
    dirs = {r.name: out / "runs" / r.name for r in runs}
    pending = _commands(out, [r for r in runs if not (dirs[r.name] / "tuned_params.json").exists()], quick)
    active: list[tuple[str, subprocess.Popen]] = []
    while pending or active:
        while pending and len(active) < jobs:
            name, cmd = pending.pop(0)
            active.append((name, subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
        name, p = active.pop(0)
        _, err = p.communicate()
        if p.returncode != 0:
            raise RuntimeError(f"run {name} failed (exit {p.returncode}):\n{err[-3000:]}")
    return dirs


@dataclass
class RunResult:
    run: Run
    cost: float
    k: float
    b: float
    scenarios: int
    path: list[tuple[float, float]]
    config: dict
    signals: Sines
    doc: dict

    @property
    def iterations(self) -> int:
        return int(self.doc["steps"])

    @property
    def wall(self) -> float:
        return float(self.doc["wall_s"])

    def certificate(self) -> str:
        cert = self.doc.get("certificate")
        if not cert:
            return "-"
        return f"{cert['measure']:.1e} {'≤' if cert['converged'] else '>'} {cert['tolerance']:g}"


def load_run(run: Run, d: Path) -> RunResult:
    doc = json.loads((d / "tuned_params.json").read_text())
    best = (doc.get("certificate") or {}).get("start", 0)
    history = list(csv.DictReader((d / "history.csv").open()))
    doc.setdefault("wall_s", next(float(r["elapsed_s"]) for r in reversed(history) if r.get("elapsed_s")))  # older runs
    rows = [r for r in history if r["phase"] in ("controller", "final") and int(r.get("start") or best) == best]
    signals = Sines.from_dict(torch.load(d / "scenarios.pt", weights_only=True))
    p = doc["parameters"]
    return RunResult(run, doc["cost"], p[K]["value"], p[B]["value"], doc["scenarios"],
                     [(float(r[K]), float(r[B])) for r in rows], doc["config"], signals, doc)


def _heldout(r: RunResult) -> str:
    h = r.doc.get("heldout")
    return f"{h['worst_cost']:.4f} / {h['mean_cost']:.4f}" if h else "-"


def table(results: list[RunResult], optimum: tuple[float, float, float]) -> str:
    """Markdown: the main runs of both methods beside the paper's Table I (with iterations, wall time,
    certificate and the held-out worst case / mean), the spread over seeds of the sampled runs (and
    whether the SQP ends no higher than Adam on each bank), the runs with the paper's Adam step, and
    the accuracy checks of the adversarial L2 runs."""
    h_opt, k_opt, b_opt = optimum
    by_name = {r.run.name: r for r in results}
    lines = []
    for adam in (False, True):
        title = "Adam, the paper's method" if adam else "SQP min–max solver (the default)"
        lines += [f"**{title}**", "",
                  "| Run | Scenarios | Cost (estimated) | k [N/m] | b [N s/m] | True H-inf at (k, b) | vs. H-inf optimum "
                  "| held out: worst / mean | iterations | wall [s] | certificate | Paper cost | Paper k | Paper b |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|---:|",
                  f"| True gain (H-inf optimum, python-control) | - | {h_opt:.4f} | {k_opt:.2f} | {b_opt:.2f} | {h_opt:.4f} "
                  f"| - | - | - | - | - | {PAPER_TRUE_GAIN[0]:.4f} | {PAPER_TRUE_GAIN[1]:.2f} | {PAPER_TRUE_GAIN[2]:.2f} |"]
        for r in (by_name[m.name] for m in MAIN if m.name in by_name and is_adam(m) == adam):
            true = pd_cart_hinf(r.k, r.b)
            paper = r.run.paper
            pc = " | ".join(f"{v:.4f}" if i == 0 else f"{v:.2f}" for i, v in enumerate(paper)) if paper else "- | - | -"
            rel = f"{100 * (true / h_opt - 1):+.2f} %"
            lines.append(f"| {r.run.label} | {r.scenarios} | {r.cost:.4f} | {r.k:.2f} | {r.b:.2f} | {true:.4f} | {rel} "
                         f"| {_heldout(r)} | {r.iterations} | {r.wall:.1f} | {r.certificate()} | {pc} |")
        lines.append("")
    lines += ["Wall times are each run's own (its `tuned_params.json`), measured when and where it ran, so they compare "
              "runs made together only; `python -m experiments.benchmarks.tuner_quality` times both methods in one "
              "process.", "",
              f"Paper's true-gain point (k, b) = ({PAPER_TRUE_GAIN[1]}, {PAPER_TRUE_GAIN[2]}) has true H-inf norm "
              f"{pd_cart_hinf(PAPER_TRUE_GAIN[1], PAPER_TRUE_GAIN[2]):.4f} (its 5.5362 equals the feedthrough ||D||)."]
    spread = ["", "Sampled runs over seeds (the seed draws the directions η of the sinusoids; the frequencies are fixed); "
              "each cell: estimated worst case, SQP / Adam, and the SQP point's true H-inf vs the optimum:", "",
              "| Scenarios | seed | SQP cost | Adam cost | SQP <= Adam | SQP true H-inf vs optimum | Adam true H-inf vs optimum |",
              "|---:|---:|---:|---:|---|---:|---:|"]
    for n in PAPER_SAMPLED:
        for seed in SEEDS:
            tail = f"_seed{seed}" if seed else ""
            sqp, adam = by_name.get(f"l2_sampled_{n}{tail}"), by_name.get(f"l2_sampled_{n}{tail}_adam")
            if sqp is None or adam is None:
                continue
            rel = [f"{100 * (pd_cart_hinf(g.k, g.b) / h_opt - 1):+.1f} %" for g in (sqp, adam)]
            spread.append(f"| {n} | {seed} | {sqp.cost:.5f} | {adam.cost:.5f} | {'yes' if sqp.cost <= adam.cost else 'NO'} "
                          f"| {rel[0]} | {rel[1]} |")
    for r in (by_name[m.name] for m in RUNS if "paper_step" in m.name and m.name in by_name):
        true = pd_cart_hinf(r.k, r.b)
        spread.append(f"| {r.run.label} | 0 | - | {r.cost:.5f} | - | - | {100 * (true / h_opt - 1):+.1f} % |")
    lines += spread
    for r in results:
        if r.run.adversarial and r.run.l2:
            true = pd_cart_hinf(r.k, r.b)
            target = 0.0025 if r.run.name == "l2_adversarial" else 0.01
            ok1 = true <= (1 + target) * h_opt
            ok2 = abs(r.cost / h_opt - 1) <= 0.02
            lines += [
                "",
                f"Adversarial L2 check ({r.run.label}, {'Adam' if is_adam(r.run) else 'SQP'}): true H-inf at tuned (k, b) = {true:.4f}, "
                f"{100 * (true / h_opt - 1):+.2f} % of the minimum {h_opt:.4f} (target within {100 * target:g} %): "
                f"{'PASS' if ok1 else 'FAIL'}; estimated cost {r.cost:.4f}, {100 * (r.cost / h_opt - 1):+.2f} % "
                f"(target within 2 %): {'PASS' if ok2 else 'FAIL'}.",
            ]
    return "\n".join(lines) + "\n"


def judged(r: RunResult, d: Path, quick: bool) -> dict[str, float]:
    """The worst signal that a fresh adversarial search (256 candidates, 4 restarts, 500 iterations,
    seed 7) finds at the run's tuned point, with the paper's signal ``eta sin`` and with phases:
    the adversarial runs judged by the same two searches (cached in the run folder's ``judged.json``)."""
    from torchvm.tuning import AdversarySettings, find_worst_signal

    cache = d / "judged.json"
    if cache.exists() and cache.stat().st_mtime > (d / "tuned_params.json").stat().st_mtime:
        return json.loads(cache.read_text())
    cfg = parse_config(r.config)
    system = pd_cart_closed_loop(r.k, r.b)
    metric = build_metric(cfg.metric, system)
    out = {}
    for label, phases in (("paper", False), ("phases", True)):
        settings = AdversarySettings(iterations=2 if quick else 500, lr=2.0, candidates=4 if quick else 256,
                                     restarts=1 if quick else 4, phases=phases)
        out[label] = find_worst_signal(system, metric, cfg.integrator, settings, torch.Generator().manual_seed(7))[1]
    cache.write_text(json.dumps(out))
    return out


def judged_table(results: list[RunResult], dirs: dict[str, Path], quick: bool) -> str:
    """Every adversarial run's tuned point judged by the same two fresh searches."""
    lines = ["", "Adversarial runs judged by the same fresh searches at their tuned points (the worst signal found; "
             "a lower value is a better controller for that cost):", "",
             "| Run | method | cost | k [N/m] | b [N s/m] | paper's signal η sin Ωt | phased signal η sin Ωt + ζ cos Ωt |",
             "|---|---|---|---:|---:|---:|---:|"]
    for r in results:
        if r.run.adversarial:
            j = judged(r, dirs[r.run.name], quick)
            lines.append(f"| {r.run.label} | {'Adam' if is_adam(r.run) else 'SQP'} | {'L2' if r.run.l2 else 'L-inf'} "
                         f"| {r.k:.2f} | {r.b:.2f} | {j['paper']:.4f} | {j['phases']:.4f} |")
    return "\n".join(lines) + "\n"


def grid(quick: bool, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Log-spaced (k, b) grid of the landscapes."""
    n = n or (5 if quick else 24)
    return np.geomspace(10.0, 2000.0, n), np.geomspace(1.0, 300.0, n)


def estimated_landscape(r: RunResult, ks: np.ndarray, bs: np.ndarray) -> np.ndarray:
    """Worst case over the run's final scenario set at every grid point, shape ``(len(ks), len(bs))``."""
    cfg = parse_config(r.config)
    # every grid point is one row of a single fast rollout of the framework-built cart
    system = pd_cart_closed_loop()
    metric = build_metric(cfg.metric, system)
    kk, bb = np.meshgrid(ks, bs, indexing="ij")
    thetas = {
        K: torch.log(torch.as_tensor(kk.ravel()) / system.tunable[K].scale),
        B: torch.log(torch.as_tensor(bb.ravel()) / system.tunable[B].scale),
    }
    costs = parameter_sweep(system, r.signals, metric, cfg.integrator, thetas)
    return costs.max(1).values.reshape(kk.shape).numpy()


def cached_landscape(path: Path, run_dir: Path, r: RunResult, ks: np.ndarray, bs: np.ndarray) -> np.ndarray:
    """:func:`estimated_landscape`, reused from ``path`` if it is newer than the run and on the same grid."""
    if path.exists() and path.stat().st_mtime > (run_dir / "tuned_params.json").stat().st_mtime:
        cached = np.load(path)
        if np.array_equal(cached["k"], ks) and np.array_equal(cached["b"], bs):
            return cached["estimated"]
    est = estimated_landscape(r, ks, bs)
    np.savez(path, k=ks, b=bs, estimated=est)
    return est


def plot_landscape(r: RunResult, ks, bs, est, true, optimum, path: Path | None = None):
    """Estimated landscape with the optimiser's path (white; star: tuned) beside the true H-inf one.

    The red cross is the true H-inf optimum. Saves to ``path``, or returns the figure if ``path`` is None.
    """
    import matplotlib

    if path is not None:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LogNorm

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2), sharey=True, layout="constrained")
    lo = min(np.nanmin(est), np.nanmin(true))
    hi = min(max(np.nanmax(est), np.nanmax(true)), 8 * lo)  # contrast near the optimum; above: saturated
    norm = LogNorm(vmin=lo, vmax=hi)
    kind = "L2" if r.run.l2 else "L-inf"
    panels = ((axes[0], est, f"{r.run.label}: estimated {kind} cost"), (axes[1], true, "True H-inf norm"))
    for ax, Z, title in panels:
        m = ax.pcolormesh(ks, bs, Z.T, norm=norm, shading="gouraud", cmap="viridis")
        ax.contour(ks, bs, Z.T, levels=np.geomspace(lo, hi, 10)[1:], colors="k", linewidths=0.4, alpha=0.6)
        ax.set(xscale="log", yscale="log", xlabel="k [N/m]", title=title)
        ax.plot(*zip(*r.path), color="white", lw=1.5)
        ax.plot(r.k, r.b, "*", color="white", ms=12, mec="k")
        ax.plot(optimum[1], optimum[2], "x", color="red", ms=9, mew=2)
    axes[0].set_ylabel("b [N s/m]")
    fig.colorbar(m, ax=axes, label="cost", extend="max")
    if path is None:
        return fig
    save_figure(fig, path)
    plt.close(fig)
    return None


def main(argv: list[str] | None = None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny settings (tests)")
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "pd_cart")
    ap.add_argument("--jobs", type=int, default=2, help="runs in parallel")
    ap.add_argument("--grid", type=int, default=None, help="landscape grid points per axis")
    ap.add_argument("--runs", nargs="*", default=None, help="subset of run names")
    args = ap.parse_args(argv)

    names = args.runs or (list(QUICK_RUNS) if args.quick else None)
    dirs = run_all(args.out, args.quick, args.jobs, names)
    results = [load_run(r, dirs[r.name]) for r in RUNS if r.name in dirs]
    optimum = pd_cart_hinf_optimum(starts=((237.68, 50.0),) if args.quick else ((237.68, 50.0), (100.0, 20.0)))
    text = table(results, optimum) + judged_table(results, dirs, args.quick)
    (args.out / "table.md").write_text(text)
    ks, bs = grid(args.quick, args.grid)
    true = pd_cart_hinf_landscape(ks, bs)
    for r in results:
        if r.run in MAIN and not is_adam(r.run):
            est = cached_landscape(args.out / f"landscape_{r.run.name}.npz", dirs[r.run.name], r, ks, bs)
            plot_landscape(r, ks, bs, est, true, optimum, args.out / f"landscape_{r.run.name}.png")
    print(text)
    return text


if __name__ == "__main__":
    main()
