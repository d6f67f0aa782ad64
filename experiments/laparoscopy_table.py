"""Laparoscopy experiments of the paper (Sec. VI.B–C, VII): the optimal virtual instrument.

    python -m experiments.laparoscopy_table [--quick] [--out DIR] [--jobs 1]

Runs ``train.py experiment=laparoscopy_7`` (the seven scenarios of Table III) and
``experiment=laparoscopy_50`` (fifty random scenarios with one RCM each) into ``OUT/runs/<name>``
(finished runs are reused, unfinished ones resume), then re-simulates their scenarios and writes

- ``OUT/table.md``: the tuned parameters beside the paper's Table II / Table V, the worst-case and
  per-scenario costs before and after tuning, the cost of the paper's parameters in this model,
  the energy audit of the final rollouts, and each run's wall time and machine;
- ``OUT/cost_<name>.png``: the worst-case cost per Adam step (log-log) and the per-scenario bar
  chart of initial and final costs (paper Fig. 12 and its extended twin);
- ``OUT/errors_laparoscopy_7.png``: tip and RCM error over time for scenarios 2 and 4 before and
  after tuning (paper Fig. 13);
- the robustness experiment of ``experiments/laparoscopy_robustness.py`` (``OUT/robustness.md``),
  and again with virtual end stops (``OUT/robustness_end_stops.md``).
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

from experiments.common import machine
from torchvm import Integrator, Metric
from torchvm.closed_loop import EnergyAudit
from torchvm.components import positive
from torchvm.config import parse_config
from torchvm.evaluation import training_system
from torchvm.deploy import load_system
from torchvm.io import load_tuned_params, write_atomic
from torchvm.rollout import final_state, rollout_costs, trajectory
from torchvm.signals import Sines

#: The runs: ``name: (experiment, extra overrides)``; the ``_adam`` runs are the paper's method.
RUNS = {
    "laparoscopy_7": ("laparoscopy_7", ()),
    "laparoscopy_50": ("laparoscopy_50", ()),
    # the robust-tuning loop: 400 candidates (other seeds than the held-out ones), the 5 worst above the
    # training worst case added per round, 3 rounds
    "laparoscopy_50_robust": ("laparoscopy_50", ("tuner.robust={pool:400,rounds:3,add:5}",)),
    "laparoscopy_7_adam": ("laparoscopy_7", ("tuner.method=adam", "tuner.steps=400")),
    "laparoscopy_50_adam": ("laparoscopy_50", ("tuner.method=adam", "tuner.steps=1000", "tuner.starts=1", "tuner.halve_every=0")),
}
NAMES = {"laparoscopy_7": "paper Table II (7 scenarios)", "laparoscopy_50": "paper Table V (50 scenarios)"}
ORDER = ["ee_ref_spring.stiffness", "base_vi_spring.stiffness", "ee_vi_spring.stiffness", "ee_ref_damper.damping",
         "base_vi_damper.damping", "ee_vi_damper.damping", "j1_damper.damping", "j4_damper.damping"]
PAPER = {
    "laparoscopy_7": (3056.4, 1368.4, 2993.7, 30.1, 25.8, 28.8, 0.421, 5.29),
    "laparoscopy_50": (3040.2, 3002.4, 252.7, 30.1, 28.1, 30.4, 21.6, 3.44),
}
QUICK = {"laparoscopy_7": ["tuner.steps=3", "integrator.horizon=0.2"],
         "laparoscopy_50": ["tuner.steps=2", "integrator.horizon=0.2", "scenarios.count=4", "tuner.starts=2",
                            "tuner.heldout=4"]}
#: In quick mode a run's own overrides are replaced by these.
QUICK_OWN = {"laparoscopy_50_robust": ("tuner.robust={pool:4,rounds:1,add:1}",)}


def experiment(name: str) -> str:
    """The experiment (``laparoscopy_7`` or ``laparoscopy_50``) of a run name."""
    return RUNS[name][0]


def run_all(out: Path, quick: bool, jobs: int = 1, names=None) -> dict[str, Path]:
    """Run (or reuse, or resume) the experiments; ``{name: run folder}``."""
    dirs = {n: out / "runs" / n for n in (names or RUNS)}
    pending = [n for n, d in dirs.items() if not (d / "tuned_params.json").exists()]
    procs = []
    for name in pending:
        exp, extra = RUNS[name]
        extra = QUICK_OWN.get(name, extra) if quick else extra
        quick_args = [a for a in QUICK[exp] if not any(a.split("=")[0] == e.split("=")[0] for e in extra)] if quick else []
        cmd = [sys.executable, str(ROOT / "train.py"), f"experiment={exp}", *extra, f"hydra.run.dir={dirs[name]}",
               "progress=false", "resume=true", *quick_args]
        procs.append((name, subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)))
        if len(procs) >= jobs:
            _wait(procs.pop(0))
    for p in procs:
        _wait(p)
    return dirs


def _wait(item) -> None:
    name, p = item
    _, err = p.communicate()
    if p.returncode != 0:
        raise RuntimeError(f"run {name} failed (exit {p.returncode}):\n{err[-3000:]}")


def load(d: Path):
    """The tuned system (on the scenarios it was tuned on, the robust loop's added ones included), the
    initial parameters ``{name: θ}``, its document, history rows, scenarios and integrator."""
    _, doc = load_system(d)
    system, _ = training_system(parse_config(doc["config"]), doc)
    load_tuned_params(d / "tuned_params.json", system)
    fresh = _fresh(doc["config"])
    initial = {name: p.theta.detach().clone() for name, p in fresh.tunable.items()}
    rows = list(csv.DictReader((d / "history.csv").open()))
    doc.setdefault("wall_s", next(float(r["elapsed_s"]) for r in reversed(rows) if r.get("elapsed_s")))  # older runs
    signals = Sines.from_dict(torch.load(d / "scenarios.pt", weights_only=True))
    integrator = parse_config(doc["config"]).integrator
    return system, initial, doc, rows, signals, integrator


@contextlib.contextmanager
def thetas_at(system, thetas: dict[str, torch.Tensor]):
    """``system`` with the given parameters ``{name: θ}`` for the duration of the block (the same
    object, so its compiled kernel is reused)."""
    saved = {name: p.theta.detach().clone() for name, p in system.tunable.items()}
    with torch.no_grad():
        for name, theta in thetas.items():
            system.tunable[name].theta.copy_(theta)
    try:
        yield system
    finally:
        with torch.no_grad():
            for name, theta in saved.items():
                system.tunable[name].theta.copy_(theta)


def paper_thetas(system, values: dict[str, float]) -> dict[str, torch.Tensor]:
    """``{name: θ}`` of the given physical parameter values."""
    return {name: system.tunable[name].theta_of(v) for name, v in values.items()}


def _fresh(config: dict):
    from torchvm.config import SystemConfig, build_system

    params = {k: v for k, v in config["system"].items() if k != "name"}
    return build_system(SystemConfig(config["system"]["name"], params), config["scenarios"]["count"], config["seed"])


@torch.no_grad()
def audit(system, signals: Sines, integrator: Integrator):
    """``(ΔE, ∫P_supplied, ∫P_dissipated)`` per scenario of the rollout (energy audit, fast path)."""
    loop = system
    z = final_state(EnergyAudit(loop), signals, Metric(), integrator)
    xa = z[:, : loop.n_x + 2]
    T = torch.tensor(integrator.horizon)
    E0 = loop.storage(torch.tensor(0.0), loop.initial_state(signals.batch), signals(torch.tensor(0.0)))
    ET = loop.storage(T, xa[:, : loop.n_x], signals(T))
    return (ET - E0), xa[:, -2], xa[:, -1]


@torch.no_grad()
def errors_over_time(system, signals: Sines, integrator: Integrator, every: int = 5):
    """Tip and RCM errors [mm] over time of every scenario: ``(t (K,), tip (K, B), rcm (K, B))``."""
    ts, xs = trajectory(system, signals, integrator, every)
    K, B = xs.shape[:2]
    w = torch.stack([signals(t) for t in ts])  # (K, B, n_w)
    _, y = system.dynamics(ts[0], xs.reshape(K * B, -1), w.reshape(K * B, -1))
    y = y.reshape(K, B, -1)
    tip = y[..., :3].norm(dim=-1) * 1e3
    rcm = y[..., 3:5].norm(dim=-1) / math.sqrt(0.2) * 1e3
    return ts.numpy(), tip.numpy(), rcm.numpy()


def figures(name: str, rows, before, after, out: Path, best: int = 0) -> None:
    """Worst case per controller step (one line per SQP start, the tuned one bold) and the
    per-scenario costs before and after."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.common import save_figure

    controller = [r for r in rows if r["phase"] == "controller"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8), layout="constrained")
    for start in sorted({r.get("start") or "0" for r in controller}, key=int):
        path = [r for r in controller if (r.get("start") or "0") == start]
        tuned = int(start) == best
        a.loglog([int(r["step"]) + 1 for r in path], [float(r["worst_cost"]) for r in path],
                 lw=2 if tuned else 0.8, color="tab:blue" if tuned else "0.6")
    a.set(xlabel="iteration (SQP) or step (Adam) + 1", ylabel="worst-case cost ||y||/||w||", title=f"{name}: cost vs step")
    idx = np.arange(len(before))
    b.bar(idx - 0.2, before, 0.4, label="initial")
    b.bar(idx + 0.2, after, 0.4, label="tuned")
    b.set(xlabel="scenario", ylabel="cost ||y||/||w||", title="cost per scenario")
    b.set_xticks(idx, [str(i + 1) for i in idx] if len(idx) <= 10 else [""] * len(idx))
    b.legend()
    save_figure(fig, out / f"cost_{name}.png")
    plt.close(fig)


def error_figure(series: dict, out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.common import save_figure

    fig, axes = plt.subplots(2, 2, figsize=(10, 5.5), sharex=True, layout="constrained")
    for col, scenario in enumerate((1, 3)):
        for label, (t, tip, rcm) in series.items():
            axes[0, col].plot(t, tip[:, scenario], label=label)
            axes[1, col].plot(t, rcm[:, scenario], label=label)
        axes[0, col].set_title(f"scenario {scenario + 1}")
        axes[1, col].set_xlabel("time [s]")
    axes[0, 0].set_ylabel("tip error [mm]")
    axes[1, 0].set_ylabel("RCM error [mm]")
    axes[0, 0].legend()
    save_figure(fig, out / "errors_laparoscopy_7.png")
    plt.close(fig)


@torch.no_grad()
def sensitivity(system, signals: Sines, integrator: Integrator, name: str, tuned: float) -> list[str]:
    """The worst case when one tuned parameter at a time takes the paper's value: how much each
    disagreement with the paper matters in this model."""
    cells = []
    for key, paper in zip(ORDER, PAPER[name]):
        with thetas_at(system, paper_thetas(system, {key: paper})):
            worst = float(rollout_costs(system, signals, Metric(), integrator).max())
        cells.append(f"{100 * (worst / tuned - 1):+.1f} %")
    return ["Worst case with one parameter at the paper's value (the others tuned): "
            + ", ".join(f"{system.tunable[k].name} {c}" for k, c in zip(ORDER, cells)) + ".", ""]


def method_line(doc: dict, signals: Sines, integrator: Integrator) -> str:
    """How the run was tuned: the solver, its iterations, starts and stop, and the wall time."""
    tuner = doc["config"]["tuner"]
    where = (f"{signals.batch} scenarios, horizon {integrator.horizon:.4g} s, {integrator.method} dt = "
             f"{integrator.dt * 1e3:g} ms, ")
    if doc.get("method", "adam") == "adam":
        how = f"{doc['steps']} Adam steps (lr {tuner['lr']})"
    else:
        starts = doc.get("starts") or []
        halving = f", successive halving every {tuner['halve_every']}" if tuner.get("halve_every") else ""
        how = (f"the SQP min–max solver from {len(starts)} start(s){halving}, {doc['steps']} iterations; "
               f"stop: {doc['stop_reason']}")
    return f"{where}{how}; wall time {float(doc['wall_s']):.0f} s on {machine()} ({doc['config']['threads']} thread(s))."


def certificate_lines(doc: dict) -> list[str]:
    cert = doc.get("certificate")
    if not cert:
        return ["No stationarity certificate (Adam has none).", ""]
    lines = [f"Certificate: stationarity ω = {cert['measure']:.2e} {'≤' if cert['converged'] else '>'} tolerance "
             f"{cert['tolerance']:g} (θ units); active scenarios {', '.join(str(i + 1) for i in cert['active'])} with "
             f"multipliers {', '.join(f'{v:.3g}' for v in cert['multipliers'])}.", ""]
    if len(doc.get("starts") or []) > 1:
        lines += ["Every start's end (worst case, status, iterations): " + "; ".join(
            f"{s['start']}: {s['worst_cost']:.5f} {s['status']} {s['iterations']}" for s in doc["starts"]) + ".", ""]
    return lines


def branch_stats(system) -> tuple[float, float, float]:
    """Start poses of a laparoscopy loop: ``(smallest margin to a joint limit, largest |q0 − q_nominal|∞,
    largest distance between two start poses)`` [rad]."""
    from torchvm.systems.laparoscopy import RCM, REFERENCE_OFFSET, initial_configurations, panda_with_instrument

    robot = panda_with_instrument()
    rcm = torch.tensor(RCM, dtype=torch.float64)
    nominal, _, _ = initial_configurations(robot, rcm, rcm + torch.tensor(REFERENCE_OFFSET, dtype=torch.float64))
    q0 = system.q0.reshape(-1, 7)
    margin = torch.minimum(q0 - robot.lower.double(), robot.upper.double() - q0).min()
    return float(margin), float((q0 - nominal).abs().max()), float(torch.cdist(q0, q0).max())


@torch.no_grad()
def heldout_lines(name: str, system, doc: dict) -> list[str]:
    """The tuned point and the paper's parameters on the run's held-out draws, and the start poses."""
    from torchvm.evaluation import build_heldout

    info = doc.get("heldout")
    if not info:
        return []
    cfg = parse_config(doc["config"])
    fresh, signals = build_heldout(cfg, info["count"])
    costs = {}
    for label, thetas in (("tuned", {n: p.theta for n, p in system.tunable.items()}),
                          ("paper", paper_thetas(fresh, dict(zip(ORDER, PAPER[experiment(name)]))))):
        with thetas_at(fresh, thetas):
            costs[label] = rollout_costs(fresh, signals, Metric(), cfg.integrator)
    lines = [f"Held out: {signals.batch} fresh draws of the same distribution (seeds {info['seed']}…): tuned worst case "
             f"{float(costs['tuned'].max()):.5f}, mean {float(costs['tuned'].mean()):.5f}; the paper's parameters worst "
             f"{float(costs['paper'].max()):.5f}, mean {float(costs['paper'].mean()):.5f}; training worst "
             f"{info['training_worst_cost']:.5f}, mean {info['training_mean_cost']:.5f}."]
    if hasattr(system, "q0") and system.q0.ndim == 2:
        for label, loop in (("training", system), ("held-out", fresh)):
            margin, far, pair = branch_stats(loop)
            lines.append(f"Start poses ({label}): one IK branch, every joint ≥ {margin:.2f} rad inside its limits, at most "
                         f"{far:.2f} rad from the nominal pose in any joint, at most {pair:.2f} rad apart.")
    return lines + [""]


def report(name: str, d: Path, out: Path) -> tuple[list[str], dict]:
    """The run's section of ``table.md`` and its row of the method comparison."""
    exp = experiment(name)
    system, initial, doc, rows, signals, integrator = load(d)
    with torch.no_grad():
        after = rollout_costs(system, signals, Metric(), integrator).numpy()
        with thetas_at(system, initial):
            before = rollout_costs(system, signals, Metric(), integrator).numpy()
        with thetas_at(system, paper_thetas(system, dict(zip(ORDER, PAPER[exp])))):
            paper_costs = rollout_costs(system, signals, Metric(), integrator).numpy()
    figures(name, rows, before, after, out, (doc.get("certificate") or {}).get("start", 0))
    dE, supplied, dissipated = audit(system, signals, integrator)
    residual = float(((dE - (supplied - dissipated)).abs() / supplied.clamp(min=1e-12)).max())
    passive = bool((dE <= supplied + 1e-9 * supplied.abs().max()).all())
    method = "Adam (the paper's method)" if doc.get("method", "adam") == "adam" else "SQP"
    lines = [f"### {name}: {NAMES[exp]}, {method}", "", method_line(doc, signals, integrator), "",
             "| parameter | initial | tuned θ | tuned | paper final |", "|---|---:|---:|---:|---:|"]
    for key, paper in zip(ORDER, PAPER[exp]):
        p = system.tunable[key]
        lines.append(f"| {p.name} [{p.unit}] | {float(positive(initial[key], p.scale)):.4g} | {p.theta.item():.3f} | {p.value.item():.4g} | {paper:g} |")
    lines += ["", f"Worst-case cost: initial {before.max():.5f}, tuned {after.max():.5f} "
              f"({100 * (after.max() / before.max() - 1):+.1f} %); the paper's final parameters give {paper_costs.max():.5f} "
              f"in this model (tuned / paper: {after.max() / paper_costs.max():.3f}).", ""]
    lines += certificate_lines(doc)
    lines += sensitivity(system, signals, integrator, exp, after.max())
    if signals.batch <= 10:
        lines += ["| scenario | " + " | ".join(str(i + 1) for i in range(signals.batch)) + " |",
                  "|---|" + "---:|" * signals.batch,
                  "| initial cost | " + " | ".join(f"{c:.5f}" for c in before) + " |",
                  "| tuned cost | " + " | ".join(f"{c:.5f}" for c in after) + " |",
                  "| paper's parameters | " + " | ".join(f"{c:.5f}" for c in paper_costs) + " |", ""]
    else:
        better = int((after < before).sum())
        lines += [f"Per scenario: tuned below initial in {better} of {signals.batch}; initial costs "
                  f"{before.min():.5f}–{before.max():.5f}, tuned {after.min():.5f}–{after.max():.5f}.", ""]
    lines += heldout_lines(name, system, doc)
    info = doc.get("system_info") or {}
    if "rcm_draws_rejected" in info:
        lines += [f"RCM draws rejected because no start pose in the nominal IK branch reached them (redrawn): "
                  f"{info['rcm_draws_rejected']}.", ""]
    lines += [f"Energy audit of the tuned final rollouts: E(T) − E(0) ≤ ∫P_supplied in every scenario: "
              f"{'yes' if passive else 'NO'}; |E(T) − E(0) − (∫P_supplied − ∫P_dissipated)| / ∫P_supplied ≤ {residual:.1e}.", ""]
    if name == "laparoscopy_7":
        with thetas_at(system, initial):
            before_errors = errors_over_time(system, signals, integrator)
        error_figure({"initial": before_errors, "tuned": errors_over_time(system, signals, integrator)}, out)
    cert = doc.get("certificate")
    held = doc.get("heldout")
    row = {"experiment": exp, "method": "SQP" if cert else "Adam", "worst": float(after.max()), "paper": float(paper_costs.max()),
           "heldout": f"{held['worst_cost']:.5f} / {held['mean_cost']:.5f}" if held else "-",
           "iterations": doc["steps"], "wall": float(doc["wall_s"]),
           "certificate": f"{cert['measure']:.1e} {'≤' if cert['converged'] else '>'} {cert['tolerance']:g}" if cert else "-"}
    return lines, row


def comparison(rows: list[dict]) -> list[str]:
    """The two methods side by side on both experiments (wall times: each run's own)."""
    lines = ["Wall times are each run's own, measured when it ran (`python -m experiments.benchmarks.tuner_quality` "
             "times both methods in one process).", "","| experiment | method | worst case | vs. the paper's parameters | held out: worst / mean | iterations | wall [s] "
             "| certificate |", "|---|---|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        lines.append(f"| {r['experiment']} | {r['method']} | {r['worst']:.5f} | {r['worst'] / r['paper']:.3f} × {r['paper']:.5f} "
                     f"| {r['heldout']} | {r['iterations']} | {r['wall']:.0f} | {r['certificate']} |")
    return lines + [""]


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny settings (tests)")
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "laparoscopy")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--skip-robustness", action="store_true")
    ap.add_argument("--runs", nargs="+", choices=list(RUNS), help="only these runs (default: all)")
    args = ap.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    dirs = run_all(args.out, args.quick, args.jobs, args.runs)
    sections, rows = [], []
    for name, d in dirs.items():
        section, row = report(name, d, args.out)
        sections += section
        rows.append(row)
    lines = ["## Laparoscopy: the optimal virtual instrument", "", *comparison(rows), *sections]
    text = "\n".join(lines) + "\n"
    write_atomic(args.out / "table.md", text.encode())
    print(text)
    if not args.skip_robustness:
        from experiments import laparoscopy_robustness

        laparoscopy_robustness.main(dirs["laparoscopy_7"], quick=args.quick, out=args.out)
        laparoscopy_robustness.main(dirs["laparoscopy_7"], quick=args.quick, out=args.out, stops=True)
    return text


if __name__ == "__main__":
    main()
