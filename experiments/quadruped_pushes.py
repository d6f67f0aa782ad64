"""solo12 standing under pushes, tuned min–max (issue 23): floating-base virtual model control.

    python -m experiments.quadruped_pushes [--quick] [--out DIR]

Runs ``train.py experiment=quadruped`` (the SQP min–max over the pushes and holes of
``configs/system/quadruped.yaml``) into ``OUT/runs/quadruped`` (a finished run is reused, an
unfinished one resumes), then, for the untuned (configured) and the tuned parameters:

- the **largest push survived**: for every horizontal direction and duration, pushes of increasing
  impulse (``SWEEP``) until the robot no longer recovers its standing pose by the end of the
  horizon (:func:`torchvm.systems.quadruped.survival`); the largest impulse [N·s] survived in every
  direction and duration (and the per-duration values);
- on the training scenarios: the peak torso height and tilt deviation, the settling time (after
  the push, the last time the height error exceeds 2 mm or the tilt 0.01) and the worst-case cost;
- the energy audit of those rollouts (``E(T) − E(0) ≤ ∫P_supplied``, the leftover of the
  stance-mapped elements, the balance residual);

and writes ``OUT/table.md``, ``OUT/results.json`` and the figures ``OUT/worst_push.png`` (torso
height, tilt and drift over time under the worst push, both controllers) and ``OUT/survival.png``
(the largest impulse survived per direction). Every rollout runs on the compiled fast path.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from experiments.common import machine
from torchvm import Integrator, Metric, quaternion_rotation
from torchvm.closed_loop import EnergyAudit
from torchvm.config import parse_config
from torchvm.deploy import load_system
from torchvm.io import load_tuned_params, write_atomic
from torchvm.rollout import final_state, trajectory
from torchvm.systems import quadruped as qp

ROOT = Path(__file__).resolve().parents[1]
#: Push impulses [N·s] of the survival sweep.
SWEEP = tuple(round(0.1 * k, 2) for k in range(1, 31))
QUICK = ["tuner.steps=1", "integrator.horizon=0.1", "system.directions=2", "system.durations=[0.05]", "system.holes=[]",
         "scenarios.count=2", "system.start=0.0"]
QUICK_SWEEP = (0.2, 0.6)


def run(out: Path, quick: bool) -> Path:
    """Run (or reuse, or resume) ``train.py experiment=quadruped``; the run folder."""
    d = out / "runs" / "quadruped"
    if not (d / "tuned_params.json").exists():
        cmd = [sys.executable, str(ROOT / "train.py"), "experiment=quadruped", f"hydra.run.dir={d}", "progress=false",
               "resume=true", *(QUICK if quick else [])]
        p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(f"train.py experiment=quadruped failed (exit {p.returncode}):\n{p.stderr[-3000:]}")
    return d


def parameters_of(loop) -> dict[str, float]:
    return {name: float(p.value.detach()) for name, p in loop.tunable.items()}


def build(options: dict, scenarios: qp.PushScenarios, values: dict[str, float] | None):
    """The quadruped loop of the system options (``configs/system/quadruped.yaml``) on ``scenarios``
    at the parameter ``values``."""
    cfg = qp.QuadrupedConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in options.items()})
    loop = qp.quadruped_closed_loop(cfg.parameters(), scenarios, cfg.ground_parameters(), cfg.height_weight, cfg.tilt_weight)
    if values is not None:
        with torch.no_grad():
            for name, v in values.items():
                loop.tunable[name].theta.copy_(loop.tunable[name].theta_of(v))
    return loop


def largest_push(options: dict, values, integrator: Integrator, impulses, directions: int, durations) -> dict:
    """Survival of every push of the sweep: ``{"survived": (impulses, directions, durations) bool,
    "largest": N·s survived in every direction and duration (every smaller impulse too),
    "per_duration": {T: N·s}, "per_direction": (directions,) N·s over the durations}``."""
    sc = qp.push_scenarios(impulses, directions, durations, start=options.get("start", 0.05))
    loop = build(options, sc, values)
    z = final_state(loop, qp.quadruped_pushes(loop, len(sc)), Metric(eps=1.0), integrator)
    ok = qp.survival(loop.robot, loop.q0, z[:, : loop.n_x]).reshape(len(impulses), directions, len(durations)).numpy()

    def largest(mask) -> float:
        best = 0.0
        for J, row in zip(impulses, mask):
            if not row.all():
                break
            best = J
        return best

    return {"survived": ok, "largest": largest(ok.reshape(len(impulses), -1)),
            "per_duration": {T: largest(ok[:, :, k]) for k, T in enumerate(durations)},
            "per_direction": [largest(ok[:, k, :]) for k in range(directions)]}


def metrics(loop, integrator: Integrator, every: int = 4) -> dict:
    """Peak deviations, settling times and the energy audit of ``loop``'s scenarios."""
    B = len(loop.build_info["scenarios"]) if hasattr(loop, "build_info") else loop.pushes["push"].impulse.shape[0]
    signals = qp.quadruped_pushes(loop, B)
    ts, xs = trajectory(loop, signals, integrator, every=every)
    q = xs[..., : loop.n_r]
    R = quaternion_rotation(q[..., 3:7])
    dh = (q[..., 2] - loop.q0[2]).abs()
    tilt = R[..., :2, 2].norm(dim=-1)
    drift = (q[..., :2] - loop.q0[:2]).norm(dim=-1)
    end = loop.pushes["push"].start + loop.pushes["push"].duration
    settle = []
    for b in range(B):
        bad = ((dh[:, b] > 2e-3) | (tilt[:, b] > 1e-2)).nonzero().flatten()
        last = float(ts[bad[-1]]) if len(bad) else 0.0
        settle.append(max(0.0, last - float(end[b])) if len(bad) else 0.0)
    ea = EnergyAudit(loop)
    za = final_state(ea, signals, Metric(eps=1.0), integrator)
    n = loop.n_x
    x0 = ea.initial_state(B)[:, :n]
    dE = loop.storage(torch.tensor(integrator.horizon), za[:, :n]) - loop.storage(torch.tensor(0.0), x0)
    supplied, dissipated, leftover = za[:, n], za[:, n + 1], za[:, n + 2]
    return {"times": ts.numpy(), "height": (q[..., 2] - loop.q0[2]).numpy(), "tilt": tilt.numpy(), "drift": drift.numpy(),
            "peak_height": dh.max(0).values.numpy(), "peak_tilt": tilt.max(0).values.numpy(),
            "settling": np.array(settle), "dE": dE.detach().numpy(), "supplied": supplied.detach().numpy(),
            "dissipated": dissipated.detach().numpy(), "leftover": leftover.detach().numpy(),
            "residual": (dE - supplied + dissipated).detach().numpy(),
            "survived": qp.survival(loop.robot, loop.q0, xs[-1]).numpy()}


def main(out: Path, quick: bool) -> dict:
    torch.set_num_threads(1)
    d = run(out, quick)
    _, doc = load_system(d)
    config = parse_config(doc["config"])
    integrator = config.integrator
    tuned_loop, _ = load_system(d)
    load_tuned_params(d / "tuned_params.json", tuned_loop)
    tuned = parameters_of(tuned_loop)
    untuned = parameters_of(qp.quadruped_system(**config.system.params))
    sweep = QUICK_SWEEP if quick else SWEEP
    horizon = Integrator(method=integrator.method, dt=integrator.dt, horizon=max(integrator.horizon, 0.1 if quick else 1.5))
    params = config.system.params
    directions, durations = int(params.get("directions", 8)), tuple(params.get("durations", (0.05, 0.2)))
    results = {"machine": machine(), "run": d.name, "certificate": doc.get("certificate"), "stop_reason": doc.get("stop_reason")}
    for label, values in (("untuned", untuned), ("tuned", tuned)):
        survival = largest_push(dict(params), values, horizon, sweep, directions, durations)
        loop = qp.quadruped_system(**params)
        with torch.no_grad():
            for name, v in values.items():
                loop.tunable[name].theta.copy_(loop.tunable[name].theta_of(v))
        m = metrics(loop, integrator)
        results[label] = {"parameters": values, "survival": survival, "metrics": m, "labels": loop.build_info["scenarios"]}
    write(out, results, quick)
    return results


def write(out: Path, results: dict, quick: bool) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    u, t = results["untuned"], results["tuned"]
    lines = ["# solo12 standing under pushes: untuned vs tuned min–max", "",
             f"Machine: {results['machine']}. Run: `{Path(results['run']).name}`, stop: {results['stop_reason']}.", "",
             "| | untuned | tuned |", "|---|---|---|",
             f"| largest push survived in every direction and duration [N·s] | {u['survival']['largest']:.2f} | "
             f"{t['survival']['largest']:.2f} |"]
    for T in u["survival"]["per_duration"]:
        lines.append(f"| … pushes of {1000 * float(T):g} ms [N·s] | {u['survival']['per_duration'][T]:.2f} | "
                     f"{t['survival']['per_duration'][T]:.2f} |")
    for key, name, scale, unit in (("peak_height", "peak height deviation (worst scenario)", 1000, "mm"),
                                   ("peak_tilt", "peak tilt (worst scenario)", 180 / math.pi, "°"),
                                   ("settling", "settling time (worst scenario)", 1, "s")):
        lines.append(f"| {name} [{unit}] | {scale * float(np.max(u['metrics'][key])):.3g} | "
                     f"{scale * float(np.max(t['metrics'][key])):.3g} |")
    lines += ["", "Parameters:", "", "| parameter | untuned | tuned |", "|---|---|---|"]
    lines += [f"| {n} | {u['parameters'][n]:.4g} | {t['parameters'][n]:.4g} |" for n in u["parameters"]]
    cert = results.get("certificate") or {}
    lines += ["", f"Certificate: stationarity {cert.get('measure', float('nan')):.3g} (tolerance {cert.get('tolerance', float('nan')):.3g}), "
              f"converged {cert.get('converged')}, active scenarios {cert.get('active')}.", "",
              "Energy audit of the training rollouts (tuned): "
              f"max E(T)−E(0)−∫P_supplied = {float(np.max(t['metrics']['dE'] - t['metrics']['supplied'])):.3g} J (≤ 0), "
              f"max |residual| = {float(np.max(np.abs(t['metrics']['residual']))):.3g} J, "
              f"leftover ∫P in [{float(np.min(t['metrics']['leftover'])):.3g}, {float(np.max(t['metrics']['leftover'])):.3g}] J.", ""]
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "table.md", ("\n".join(lines) + "\n").encode())
    plain = json.loads(json.dumps(results, default=lambda x: x.tolist() if hasattr(x, "tolist") else str(x)))
    for label in ("untuned", "tuned"):
        for key in ("times", "height", "tilt", "drift"):
            plain[label]["metrics"].pop(key, None)
    write_atomic(out / "results.json", json.dumps(plain, indent=1).encode())
    # the worst training scenario of the untuned controller, both controllers
    worst = int(np.argmax(u["metrics"]["peak_height"] / 0.01 + u["metrics"]["peak_tilt"] / 0.05))
    fig, axes = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    for label, style in (("untuned", "--"), ("tuned", "-")):
        m = results[label]["metrics"]
        axes[0].plot(m["times"], 1000 * m["height"][:, worst], style, label=label)
        axes[1].plot(m["times"], np.degrees(np.arcsin(np.clip(m["tilt"][:, worst], 0, 1))), style, label=label)
        axes[2].plot(m["times"], 1000 * m["drift"][:, worst], style, label=label)
    axes[0].set_ylabel("height error [mm]")
    axes[1].set_ylabel("tilt [°]")
    axes[2].set_ylabel("drift [mm]")
    axes[2].set_xlabel("t [s]")
    axes[0].set_title(f"solo12, worst training scenario: {u['labels'][worst]}")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(out / "worst_push.png", dpi=120)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(5, 4), subplot_kw={"projection": "polar"})
    n = len(u["survival"]["per_direction"])
    angles = np.linspace(0, 2 * np.pi, n, endpoint=False)
    for label in ("untuned", "tuned"):
        r = results[label]["survival"]["per_direction"]
        ax.plot(np.append(angles, angles[0]), np.append(r, r[0]), "o-", label=label)
    ax.set_title("largest impulse survived per direction [N·s]")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "survival.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a short run (what the tests execute)")
    p.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "quadruped")
    a = p.parse_args()
    main(a.out, a.quick)
