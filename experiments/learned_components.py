"""Learned passive components (the paper's future work): networks at chosen points of the virtual
mechanism, tuned min–max, judged beside the linear min–max designs.

    python -m experiments.learned_components            # full runs (each <= ~21 min of CPU), reuses finished ones
    python -m experiments.learned_components --quick    # tiny settings, for the tests

- **PD cart.** A learned spring (convex learned potential) and a learned damper (learned damping
  matrix) on q, both with two hidden layers of 8, started at the tuned linear pair of
  ``experiments/results/pd_cart/runs/l2_adversarial`` and tuned adversarially: rounds of the SQP on
  the current set of signals, starting from that run's final 17 worst signals, each followed by one
  adversarial search (64 candidates, 2 restarts, 500 iterations: fewer than the linear run's
  searches, for time) that adds the worst signal it finds. The tuned learned cart and the linear
  pair are judged by the same fresh adversarial search (phased signals, 64 candidates, 2 restarts,
  500 Adam iterations, seed 7): the worst L2 gain found, beside the linear H∞ optimum
  (python-control).
- **Laparoscopy.** The EE-ref spring and the J1 and J4 dampers as learned elements (two hidden layers
  of 32; 3 700 weights), started at the tuned linear designs of the committed runs
  ``experiments/results/laparoscopy/runs/laparoscopy_7`` and ``laparoscopy_50`` (the SQP's) and
  tuned by the SQP (limited-memory mode) on the same training scenarios. Both designs, learned and
  linear, are judged on 200 fresh held-out scenarios of the laparoscopy_50 distribution (random RCM
  and sinusoids; held-out seeds, never a training draw): worst case and mean, training and held-out;
  the energy audit of every final rollout; wall times; and the held-out worst case with each learned
  element put back to its linear part (which element the change comes from).

Writes under ``OUT`` (default ``experiments/results/learned``): ``runs/<name>/`` (``tuned_params.json``
with the weights file beside it, ``history.csv``), ``results.json``, ``table.md`` and
``components.png`` (the learned potentials and damping laws beside the linear ones).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from experiments.common import machine, open_results, save_results, write_table
from experiments.laparoscopy_table import audit
from torchvm.baselines import pd_cart_hinf_optimum
from torchvm.config import build_metric, build_scenarios, build_system, parse_config
from torchvm.evaluation import build_heldout
from torchvm.io import load_tuned_params, save_figure, save_tuned_params
from torchvm.rollout import rollout_costs
from torchvm.signals import Sines, sines_from_parameters
from torchvm.tuning import AdversarySettings, find_worst_signal, tune, write_history_csv

ROOT = Path(__file__).resolve().parents[1]
LINEAR_CART = ROOT / "experiments" / "results" / "pd_cart" / "runs" / "l2_adversarial"
LINEAR_LAPAROSCOPY = ROOT / "experiments" / "results" / "laparoscopy" / "runs"
#: The learned elements of the laparoscopy loop and their options (scales: tip errors of millimetres,
#: joint rates of a tenth of a radian per second; the joint dampers' coordinate is the joint angle).
LAPAROSCOPY_LEARNED = {"ee_ref_spring": {"length_scale": 0.005},
                       "j1_damper": {"length_scale": 1.0, "velocity_scale": 0.1},
                       "j4_damper": {"length_scale": 1.0, "velocity_scale": 0.1}}
CART_LEARNED = {"spring": {"length_scale": 0.02}, "damper": {"length_scale": 0.02, "velocity_scale": 0.2}}
HELDOUT = 200
#: Adversarial rounds of the learned cart's tuning (the last one has no search).
ADVERSARIAL_ROUNDS = 6


def linear_values(doc: dict) -> dict[str, float]:
    return {name: float(p["value"]) for name, p in doc["parameters"].items()}


def _with_hidden(learned: dict, hidden: list[int]) -> dict:
    return {name: {"hidden": list(hidden), **options} for name, options in learned.items()}


def _tune(config: dict, out: Path, scenarios: Sines | None = None) -> dict:
    """Tune the system of ``config`` (a run configuration) into ``out`` (reused when its
    ``tuned_params.json`` exists; resumed from its checkpoint otherwise). Returns the document."""
    if (out / "tuned_params.json").exists():
        return json.loads((out / "tuned_params.json").read_text())
    cfg = parse_config(config)
    system = build_system(cfg.system, cfg.scenarios.count, cfg.seed)
    signals = scenarios if scenarios is not None else build_scenarios(cfg.scenarios, system, cfg.seed)
    metric = build_metric(cfg.metric, system)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.process_time()
    result = tune(system, signals, metric, cfg.integrator, cfg.tuner, seed=cfg.seed, checkpoint=out / "checkpoint.pt",
                  resume=True, progress=False)
    final = result.history[-1]
    write_history_csv(result.history, out / "history.csv")
    torch.save(result.signals.to_dict(), out / "scenarios.pt")
    doc = save_tuned_params(out / "tuned_params.json", system, result.cost, result.signals.batch, config,
                            extra={"name": cfg.name, "method": cfg.tuner.method, "stop_reason": result.stop_reason,
                                   "steps": final["step"], "wall_s": final["elapsed_s"], "cpu_s": time.process_time() - t0,
                                   "mean_cost": final.get("mean_cost"), "certificate": result.certificate})
    (out / "checkpoint.pt").unlink(missing_ok=True)
    return doc


def tuned_system(config: dict, run: Path):
    """The system of ``config`` with the tuned parameters of ``run`` (weights checked against their digest)."""
    cfg = parse_config(config)
    system = build_system(cfg.system, cfg.scenarios.count, cfg.seed)
    load_tuned_params(run / "tuned_params.json", system)
    return cfg, system


def audit_energy(system, signals: Sines, integrator) -> dict:
    """The energy audit of the final rollouts: ``E(T) − E(0) ≤ ∫P_supplied`` in every scenario, and the
    balance residual relative to the supplied energy."""
    dE, supplied, dissipated = (t.detach() for t in audit(system, signals, integrator))
    residual = (dE - (supplied - dissipated)).abs() / supplied.abs().clamp_min(1e-300)
    return {"holds": bool((dE <= supplied + 1e-12 * supplied.abs()).all()), "max_excess": float((dE - supplied).max()),
            "max_residual": float(residual.max()), "scenarios": int(signals.batch)}


# ------------------------------------------------------------------------------------------ PD cart
def cart(out: Path, quick: bool) -> dict:
    linear_doc = json.loads((LINEAR_CART / "tuned_params.json").read_text())
    values = linear_values(linear_doc)
    config = json.loads(json.dumps(linear_doc["config"]))
    hidden = [4, 4] if quick else [8, 8]
    config.update(name="learned_cart", resume=True, progress=False, figures=False)
    config["system"] = {"name": "pd_cart", "k": values["spring.stiffness"], "b": values["damper.damping"], "mass": 1.0,
                        "learned": _with_hidden(CART_LEARNED, hidden)}
    # adversarial rounds of the SQP from the linear run's final set of worst signals: each round tunes
    # on the set, then one search (fewer candidates and restarts than the linear run's: a step of the
    # learned cart is ~50 times the linear one's) adds the worst signal it finds
    search = {"rounds": 2, "iterations": 2, "candidates": 4, "restarts": 1} if quick else \
        {"rounds": ADVERSARIAL_ROUNDS, "iterations": 500, "candidates": 64, "restarts": 2}
    config["tuner"].update(kind="adversarial", weight_decay=1e-4, steps=2 if quick else 40,
                           adversary={**config["tuner"]["adversary"], **search})
    if quick:
        config["integrator"]["horizon"] = 0.3
    start = Sines.from_dict(torch.load(LINEAR_CART / "scenarios.pt", weights_only=True))
    run = out / "runs" / "learned_cart"
    doc = _tune(config, run, start)
    cfg, learned = tuned_system(config, run)
    linear_cfg = parse_config({**config, "system": {"name": "pd_cart", "k": values["spring.stiffness"],
                                                    "b": values["damper.damping"], "mass": 1.0}})
    linear = build_system(linear_cfg.system)
    metric = build_metric(cfg.metric, learned)
    judge = AdversarySettings(iterations=2 if quick else 500, lr=2.0, candidates=4 if quick else 64,
                              restarts=1 if quick else 2, phases=True)
    final = Sines.from_dict(torch.load(run / "scenarios.pt", weights_only=True))  # the tuner's last signal set
    gains, audits = {}, {}
    for label, system in (("learned", learned), ("linear", linear)):
        t0 = time.process_time()
        omega, gain = find_worst_signal(system, metric, cfg.integrator, judge, torch.Generator().manual_seed(7))
        gains[label] = {"gain": gain, "cpu_s": time.process_time() - t0}
        worst = Sines.cat([final, sines_from_parameters(omega, True)])
        audits[label] = audit_energy(system, worst, cfg.integrator)
    return {"hidden": hidden, "rounds": config["tuner"]["adversary"]["rounds"], "initial_signals": start.batch,
            "signals": final.batch,
            "linear_k": values["spring.stiffness"], "linear_b": values["damper.damping"],
            "linear_training_gain": linear_doc["cost"], "training_gain": doc["cost"], "judged": gains, "audit": audits,
            "hinf_optimum": pd_cart_hinf_optimum(1.0)[0], "cpu_s": doc.get("cpu_s"), "wall_s": doc.get("wall_s"),
            "stop_reason": doc.get("stop_reason"), "weights": sum(p["shape"][0] for p in doc["weights"]["parameters"].values())}


# ------------------------------------------------------------------------------------- laparoscopy
def heldout_config(config: dict, learned: dict | None, quick: bool) -> dict:
    """The laparoscopy_50 distribution (random RCM and sinusoids) with ``config``'s integrator and
    metric, for the held-out judgement of either run."""
    base = json.loads((LINEAR_LAPAROSCOPY / "laparoscopy_50" / "tuned_params.json").read_text())["config"]
    out = json.loads(json.dumps(base))
    out["system"] = {**out["system"], "learned": learned or {}}
    out["integrator"] = config["integrator"]
    if quick:
        out["scenarios"]["count"] = 2
    return out


def heldout_costs(cfg_dict: dict, system, count: int) -> tuple[torch.Tensor, object, Sines, object]:
    """Costs of ``system``'s parameters on ``count`` held-out scenarios (the system rebuilt for them)."""
    cfg = parse_config(cfg_dict)
    fresh, signals = build_heldout(cfg, count)
    with torch.no_grad():
        for name, p in fresh.tunable.items():
            p.theta.copy_(system.tunable[name].theta)
        costs = rollout_costs(fresh, signals, build_metric(cfg.metric, fresh), cfg.integrator)
    return costs, fresh, signals, cfg


def laparoscopy(name: str, out: Path, quick: bool) -> dict:
    linear_run = LINEAR_LAPAROSCOPY / name
    linear_doc = json.loads((linear_run / "tuned_params.json").read_text())
    values = linear_values(linear_doc)
    hidden = [4, 4] if quick else [32, 32]
    learned_options = _with_hidden(LAPAROSCOPY_LEARNED, hidden)
    config = json.loads(json.dumps(linear_doc["config"]))
    config.update(name=f"learned_{name}", resume=True, progress=False, figures=False)
    config["system"] = {**config["system"], "initial": values, "learned": learned_options}
    config["tuner"].update(method="sqp", starts=1, halve_every=0, heldout=0, robust=None, weight_decay=1e-6,
                           steps=1 if quick else (45 if name == "laparoscopy_50" else 100))
    if quick:  # the eager path: a laparoscopy kernel takes about a minute to compile on a cold cache
        config["integrator"].update(horizon=0.004, fast=False)
        if config["system"].get("rcm_std", 0) > 0:
            config["scenarios"]["count"] = 4
    run = out / "runs" / f"learned_{name}"
    doc = _tune(config, run)
    cfg, learned = tuned_system(config, run)
    # the linear design on the same training scenarios (and integrator: the quick mode's is shorter)
    linear_config = {**config, "system": {k: v for k, v in config["system"].items() if k not in ("learned", "initial")}}
    linear_cfg = parse_config(linear_config)
    linear = build_system(linear_cfg.system, linear_cfg.scenarios.count, linear_cfg.seed)
    load_tuned_params(linear_run / "tuned_params.json", linear)
    signals = build_scenarios(cfg.scenarios, learned, cfg.seed)
    metric = build_metric(cfg.metric, learned)
    count = 2 if quick else HELDOUT
    row: dict = {"hidden": hidden, "weights": sum(p["shape"][0] for p in doc["weights"]["parameters"].values()),
                 "cpu_s": doc.get("cpu_s"), "wall_s": doc.get("wall_s"), "stop_reason": doc.get("stop_reason"),
                 "steps": doc.get("steps"), "linear_wall_s": linear_doc.get("wall_s")}
    for label, system, learned_opts in (("learned", learned, learned_options), ("linear", linear, None)):
        with torch.no_grad():
            train = rollout_costs(system, signals, metric, cfg.integrator)
        held, fresh, held_signals, held_cfg = heldout_costs(heldout_config(config, learned_opts, quick), system, count)
        row[label] = {"train_worst": float(train.max()), "train_mean": float(train.mean()),
                      "heldout_worst": float(held.max()), "heldout_mean": float(held.mean()),
                      "heldout_worst_scenario": int(held.argmax()),
                      "audit_train": audit_energy(system, signals, cfg.integrator),
                      "audit_heldout": audit_energy(fresh, held_signals, held_cfg.integrator)}
    # which learned element the held-out change comes from: each network put back to its start (its
    # linear part; not in the quick mode, where each eager laparoscopy rebuild costs seconds)
    start = None if quick else build_system(cfg.system, cfg.scenarios.count, cfg.seed)
    ablation = {}
    for element in () if quick else LAPAROSCOPY_LEARNED:
        probe = build_system(cfg.system, cfg.scenarios.count, cfg.seed)
        with torch.no_grad():
            for pname, p in probe.tunable.items():
                source = start if pname == f"{element}.network" else learned
                p.theta.copy_(source.tunable[pname].theta)
        held, *_ = heldout_costs(heldout_config(config, learned_options, quick), probe, count)
        ablation[element] = {"heldout_worst": float(held.max()), "heldout_mean": float(held.mean())}
    row["linear_network_at"] = ablation
    row["change_heldout_worst"] = row["learned"]["heldout_worst"] / row["linear"]["heldout_worst"] - 1
    return row


# ------------------------------------------------------------------------------------------ figure
def figure(out: Path, quick: bool, names: list[str]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 3, figsize=(14, 7.5))
    if (out / "runs" / "learned_cart" / "tuned_params.json").exists():
        _cart_panels(out, ax)
    else:  # the cart part not run
        ax[0, 0].axis("off")
        ax[0, 1].axis("off")
    _laparoscopy_panels(out, ax, names[0])  # laparoscopy_7 where both ran
    for a in ax.flat:
        if a.get_legend_handles_labels()[0]:
            a.legend(fontsize=7)
        a.grid(alpha=0.3)
    fig.suptitle("Learned passive components beside the linear ones they replace" + (" (quick mode)" if quick else ""))
    fig.tight_layout()
    path = out / "components.png"
    save_figure(fig, path)
    plt.close(fig)
    return path


def _cart_panels(out: Path, ax) -> None:
    cart_config = json.loads((out / "runs" / "learned_cart" / "tuned_params.json").read_text())["config"]
    _, cart_sys = tuned_system(cart_config, out / "runs" / "learned_cart")
    comps = cart_sys.controller.components
    k = float(comps["spring"].stiffness.value.detach())
    q = torch.linspace(-0.1, 0.1, 201, dtype=torch.float64)[:, None]
    with torch.no_grad():
        ax[0, 0].plot(q[:, 0], comps["spring"].energy(q), label="learned V(q)")
        ax[0, 0].plot(q[:, 0], 0.5 * k * q[:, 0] ** 2, "--", label=f"its linear part ½·{k:.0f}·q²")
        lin = json.loads((LINEAR_CART / "tuned_params.json").read_text())["parameters"]
        kl, bl = lin["spring.stiffness"]["value"], lin["damper.damping"]["value"]
        ax[0, 0].plot(q[:, 0], 0.5 * kl * q[:, 0] ** 2, ":", label=f"tuned linear ½·{kl:.0f}·q²")
        v = torch.linspace(-1.0, 1.0, 201, dtype=torch.float64)[:, None]
        for q0 in (0.0, 0.02):
            ax[0, 1].plot(v[:, 0], comps["damper"].force(torch.full_like(v, q0), v)[:, 0], label=f"learned F(q̇), q = {q0:g} m")
        ax[0, 1].plot(v[:, 0], bl * v[:, 0], ":", label=f"tuned linear {bl:.1f}·q̇")
    ax[0, 0].set(title="PD cart: spring potential", xlabel="q [m]", ylabel="V [J]")
    ax[0, 1].set(title="PD cart: damper force", xlabel="q̇ [m/s]", ylabel="F [N]")


def _laparoscopy_panels(out: Path, ax, name: str) -> None:
    run = out / "runs" / f"learned_{name}"
    config = json.loads((run / "tuned_params.json").read_text())["config"]
    cfg, lap = tuned_system(config, run)
    comps = lap.controller.components
    linear = linear_values(json.loads((LINEAR_LAPAROSCOPY / name / "tuned_params.json").read_text()))
    e = torch.linspace(-0.02, 0.02, 201, dtype=torch.float64)
    spring = comps["ee_ref_spring"]
    with torch.no_grad():
        for axis, label in enumerate("xyz"):
            z = torch.zeros(len(e), 3, dtype=torch.float64)
            z[:, axis] = e
            ax[0, 2].plot(e * 1e3, spring.energy(z), label=f"learned, along {label}")
        kl = linear["ee_ref_spring.stiffness"]
        ax[0, 2].plot(e * 1e3, 0.5 * kl * e**2, "k:", label=f"linear ½·{kl:.0f}·e²")
        q0 = lap.initial_state(cfg.scenarios.count)[0, : lap.n_r]  # the first scenario's start (one RCM each in laparoscopy_50)
        w = torch.linspace(-0.5, 0.5, 201, dtype=torch.float64)[:, None]
        for col, (element, joint) in enumerate((("j1_damper", 0), ("j4_damper", 3))):
            damper = comps[element]
            for offset in (0.0, 0.3):
                zq = torch.full_like(w, float(q0[joint]) + offset)
                ax[1, col].plot(w[:, 0], damper.force(zq, w)[:, 0], label=f"learned, q = q₀ {offset:+g} rad")
            cl = linear[f"{element}.damping"]
            ax[1, col].plot(w[:, 0], cl * w[:, 0], "k:", label=f"linear {cl:.2f}·q̇")
            ax[1, col].set(title=f"laparoscopy ({name}): {element}", xlabel="q̇ [rad/s]", ylabel="τ [N m]")
        # the EE-ref spring's stiffness along x: V'' by differences of the force
        zx = torch.zeros(len(e), 3, dtype=torch.float64)
        zx[:, 0] = e
        F = spring.force(zx)[:, 0]
        ax[1, 2].plot(e[1:-1] * 1e3, (F[2:] - F[:-2]) / (e[2:] - e[:-2]), label="learned dF/dz along x")
        ax[1, 2].axhline(kl, color="k", ls=":", label=f"linear {kl:.0f}")
    ax[0, 2].set(title=f"laparoscopy ({name}): EE-ref potential", xlabel="tip error [mm]", ylabel="V [J]")
    ax[1, 2].set(title="EE-ref stiffness along x", xlabel="tip error x [mm]", ylabel="N/m")


# ------------------------------------------------------------------------------------------- table
def table(results: dict, quick: bool) -> str:
    lines = ["## Learned passive components" + (" (quick mode: tiny settings, not results)" if quick else ""), "",
             f"Machine: {machine()}, 1 torch thread.", ""]
    c = results.get("cart")
    j = c["judged"] if c else None
    lines += [] if c is None else ["### PD cart (learned spring and damper on q, two hidden layers of "
              f"{c['hidden'][0]}; {c['weights']} weights)", "",
              f"Tuned adversarially: {c['rounds']} rounds of the SQP, each but the last followed by a search (64 candidates, "
              f"2 restarts, 500 iterations) adding the worst signal found, from the linear adversarial run's final "
              f"{c['initial_signals']} worst signals; training worst on the final set ({c['signals']} signals; the linear "
              "design's on its own run's set). Then both are judged by a fresh search.", "",
              "Worst L2 gain found by the same fresh adversarial search (phased signals, 64 candidates, 2 restarts, "
              "500 Adam iterations, seed 7):", "",
              "| design | training worst (adversarial set) | judged worst L2 gain | vs linear H∞ optimum |",
              "|---|---:|---:|---:|",
              f"| linear (k = {c['linear_k']:.2f}, b = {c['linear_b']:.2f}) | {c['linear_training_gain']:.4f} | "
              f"{j['linear']['gain']:.4f} | {100 * (j['linear']['gain'] / c['hinf_optimum'] - 1):+.2f} % |",
              f"| learned | {c['training_gain']:.4f} | {j['learned']['gain']:.4f} | "
              f"{100 * (j['learned']['gain'] / c['hinf_optimum'] - 1):+.2f} % |", "",
              f"Linear H∞ optimum (python-control): {c['hinf_optimum']:.4f}. Tuning: {c['stop_reason']}; "
              f"CPU {c['cpu_s']:.0f} s, wall {c['wall_s']:.0f} s. Energy audit (final rollouts on the worst signals): "
              f"E(T) − E(0) ≤ ∫P_supplied: learned {'yes' if c['audit']['learned']['holds'] else 'NO'}, "
              f"linear {'yes' if c['audit']['linear']['holds'] else 'NO'}; balance residual ≤ "
              f"{max(a['max_residual'] for a in c['audit'].values()):.1e} of the supplied energy.", ""]
    for name in ("laparoscopy_7", "laparoscopy_50"):
        if name not in results:
            continue
        r = results[name]
        L, N = r["learned"], r["linear"]
        lines += [f"### {name}: learned EE-ref spring, J1 and J4 dampers ({r['weights']} weights)", "",
                  f"Held-out: {HELDOUT if not quick else 2} fresh scenarios of the laparoscopy_50 distribution "
                  "(random RCM, random sinusoids; held-out seeds).", "",
                  "| design | train worst | train mean | held-out worst | held-out mean | audit (train / held-out) |",
                  "|---|---:|---:|---:|---:|---|"]
        for label, x in (("linear (SQP run)", N), ("learned", L)):
            ok = "yes" if x["audit_train"]["holds"] else "NO", "yes" if x["audit_heldout"]["holds"] else "NO"
            lines.append(f"| {label} | {x['train_worst']:.5f} | {x['train_mean']:.5f} | {x['heldout_worst']:.5f} | "
                         f"{x['heldout_mean']:.5f} | {ok[0]} / {ok[1]} |")
        if name != "laparoscopy_50" and "laparoscopy_50" in results:  # the other linear min–max design, same held-out
            x = results["laparoscopy_50"]["linear"]
            lines.append(f"| linear (laparoscopy_50 SQP run) | {x['train_worst']:.5f} (its 50) | "
                         f"{x['train_mean']:.5f} (its 50) | {x['heldout_worst']:.5f} | {x['heldout_mean']:.5f} | "
                         f"- / {'yes' if x['audit_heldout']['holds'] else 'NO'} |")
        change = 100 * r["change_heldout_worst"]
        goal = "met" if change <= -10 else f"NOT met (short by {change + 10:.1f} points)"
        lines += ["", f"Held-out worst case: {change:+.1f} % against the linear design; the goal (≤ −10 %) is {goal}. "
                  f"Tuning: {r['steps']} SQP iterations, {r['stop_reason']}; CPU {r['cpu_s']:.0f} s, wall {r['wall_s']:.0f} s "
                  f"(the linear run: {r['linear_wall_s']:.0f} s wall). Balance residual ≤ "
                  f"{max(x[k]['max_residual'] for x in (L, N) for k in ('audit_train', 'audit_heldout')):.1e}.", "",
                  "Held-out with one network put back to its start (its linear part), the others learned:", "",
                  "| element at its linear part | held-out worst | held-out mean |", "|---|---:|---:|"]
        for element, a in r["linear_network_at"].items():
            lines.append(f"| {element} | {a['heldout_worst']:.5f} | {a['heldout_mean']:.5f} |")
        lines.append("")
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="tiny settings (tests)")
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "learned")
    ap.add_argument("--only", choices=("cart", "laparoscopy_7", "laparoscopy_50"), action="append",
                    help="run only these parts (repeatable; the table and figure use what is in OUT)")
    ap.add_argument("--report-only", action="store_true", help="run nothing: the table and figure of OUT/results.json")
    args = ap.parse_args(argv)
    out = args.out
    path, results = open_results(out, args.quick)
    parts = args.only or ["cart", "laparoscopy_7", "laparoscopy_50"]
    if args.quick:
        parts = ["cart", "laparoscopy_7"]
    if args.report_only:
        parts = []
    for part in parts:
        results[part] = cart(out, args.quick) if part == "cart" else laparoscopy(part, out, args.quick)
        save_results(path, results)
    names = [n for n in ("laparoscopy_7", "laparoscopy_50") if n in results]
    if names:
        figure(out, args.quick, names)
    write_table(out, table(results, args.quick))
    return results


if __name__ == "__main__":
    main()
