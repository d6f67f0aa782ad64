"""Data-driven tuning, the whole loop: excite the "real" robot, log, identify, re-tune, deploy.

    python -m experiments.data_driven [--plant experiments/real_panda.json] [--out DIR] [--quick]
                                      [--only excite|identify|tune|deploy|report]

1. **Excite** (:mod:`torchvm.identify.excite`): Fourier trajectories designed for the Panda's
   regressor, played by the computed-torque tracker on the real robot
   (:class:`experiments.real_panda.RealPanda`, perturbed in ways the identifier is not told), with
   the instrument off and on; the logs are written to ``DIR/logs``. One more trajectory, not used
   for fitting, is the validation log.
2. **Identify** (:func:`torchvm.identify.identify`): the plant folder ``DIR/plant``
   (``plant.json``, ``robot.urdf``), scored against the perturbations (read only here): held-out
   torque RMSE per joint, payload mass and centre of mass, viscous friction, lag and delay, the
   identifiable base parameters, physical consistency.
3. **Re-tune**: ``python train.py experiment=laparoscopy_7 system.plant=DIR/plant`` (the identified
   plant: inertias, payload, friction, armature, actuator).
4. **Deploy** both controllers — the nominal-tuned committed ``laparoscopy_7`` run and the re-tuned
   one — on the real robot on the 7 scenarios of paper Table III, and compare each one's predicted
   worst case (in its model) with its measured one.

Results: ``DIR/results.json``, ``DIR/report.md`` and figures; the committed ones are under
``experiments/results/data_driven/``. ``--quick`` runs a short version of every step (for tests).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from experiments.real_panda import DEFAULT, INSTRUMENT, Perturbation, RealPanda
from torchvm.identify import FitSettings, Log, RefineSettings, identify, load_plant, nominal_plant, predict_torque
from torchvm.identify.excite import DesignSettings, Fourier, Tracker, design
from torchvm.identify.report import validation_figure
from torchvm.io import write_atomic
from torchvm.rigid import load_robot
from torchvm.rigid.dynamics import BodyInertias

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "experiments" / "results" / "data_driven"
#: The Panda's joint velocity limits [rad/s] (shared/reference).
VELOCITY = (2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61)
READY = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)


def nominal():
    """The nominal plant: the bundled Panda and the paper's instrument on link8."""
    p = INSTRUMENT
    payload = BodyInertias(torch.tensor(p["mass"], dtype=torch.float64), torch.tensor(p["com"], dtype=torch.float64),
                           torch.diag(torch.tensor(p["inertia"], dtype=torch.float64)))
    return nominal_plant(load_robot("panda"), payload, "link8")


#: The excitation design (``python -m torchvm.identify.excite`` with these settings) and the
#: ``--quick`` one.
DESIGN = DesignSettings(trajectories=3, harmonics=6, period=8.0, samples=300, iterations=200, velocity=0.8, lr=0.05)
QUICK = DesignSettings(trajectories=1, harmonics=4, period=2.0, samples=60, iterations=5)


def play(perturbation: Perturbation, trajectories: list[Fourier], payload: bool, note: str, quick: bool) -> Log:
    """Play ``trajectories`` on the real robot (instrument mounted or not) from its ready pose; the log."""
    plant = nominal()
    robot = RealPanda(perturbation, payload=payload)
    timing = {"approach": 0.5, "settle": 0.2} if quick else {}
    tracker = Tracker(plant.model(payload), trajectories, kp=400.0, kd=40.0, **timing)
    q, qd, tau_s = robot.reset(np.array(READY))
    tracker.reset(q, qd, payload=payload, note=note)
    while not tracker.done:
        tau = tracker.step(q, qd, tau_s)
        q, qd, tau_s = robot.step(tau)
    return tracker.log()


def excite(perturbation: Perturbation, out: Path, quick: bool) -> dict:
    """Design (``OUT/design/excitation.json``, :func:`~torchvm.identify.excite.write_design`), play
    the design with the instrument off and on, and a validation trajectory (another design, not
    used for fitting) with it on; the logs in ``OUT/logs``, their index ``OUT/excitation.json``."""
    from dataclasses import replace

    from torchvm.identify.excite import write_design

    settings = QUICK if quick else DESIGN
    robot = load_robot("panda")
    t0 = time.perf_counter()
    trajectories, info = design(robot, settings, velocity_limits=torch.tensor(VELOCITY))
    design_s = time.perf_counter() - t0
    write_design(out / "design", robot, trajectories, info, settings)
    validation, _ = design(robot, replace(settings, trajectories=1, seed=settings.seed + 5,
                                          iterations=max(settings.iterations // 5, 1)),
                           velocity_limits=torch.tensor(VELOCITY))
    logs = out / "logs"
    names = {}
    for payload in (False, True):
        tag = "instrument" if payload else "bare"
        log = play(perturbation, trajectories, payload, f"excitation, {tag}", quick)
        names[f"train_{tag}"] = str(log.save(logs / f"train_{tag}.npz").relative_to(out))
    log = play(perturbation, validation, True, "validation, instrument", quick)
    names["validation"] = str(log.save(logs / "validation.npz").relative_to(out))
    design_doc = json.loads((out / "design" / "excitation.json").read_text())
    doc = {"design": "design/excitation.json", "validation": [t.to_dict() for t in validation],
           "condition_number": design_doc["condition"], "condition_at_1kHz": design_doc["condition_at_rate"],
           "violation": info["violation"], "design_s": design_s, "logs": names}
    write_atomic(out / "excitation.json", (json.dumps(doc, indent=2) + "\n").encode())
    return doc


def score(ident, truth, validation: Log, fit: FitSettings) -> dict:
    """The identified plant against the real one (module docstring)."""
    plant = ident.plant
    t, predicted, measured = predict_torque(plant, validation, fit)
    rmse = np.sqrt(np.mean((predicted - measured) ** 2, axis=0))
    pm, pt = plant.payload, truth.payload
    com = lambda p: (p[1:4] / p[0]).numpy()  # noqa: E731
    K = ident.identifiability.base
    from torchvm.identify.fit import plant_vector

    beta_true, beta_fit = K @ plant_vector(truth), K @ plant_vector(plant)
    std = ident.identifiability.std
    rel = ((beta_fit - beta_true).abs() / beta_true.abs().clamp(min=1e-12)).numpy()
    significant = (beta_true.abs() > 10 * std).numpy()
    from torchvm.rigid.inertia import consistency

    report = consistency(torch.cat((plant.arm, plant.payload[None])))
    return {
        "validation_rmse": rmse.tolist(),
        "payload": {"mass": [float(pm[0]), float(pt[0])], "mass_error": float(abs(pm[0] - pt[0]) / pt[0]),
                    "com": [com(pm).tolist(), com(pt).tolist()], "com_error_m": float(np.linalg.norm(com(pm) - com(pt)))},
        "viscous": [plant.viscous.tolist(), truth.viscous.tolist()],
        "viscous_error": (((plant.viscous - truth.viscous).abs() / truth.viscous.clamp(min=1e-12)).tolist()),
        "lag": [plant.lag.tolist(), truth.lag.tolist()], "lag_error_s": (plant.lag - truth.lag).abs().tolist(),
        "delay": [plant.delay.tolist(), truth.delay.tolist()], "delay_error_s": (plant.delay - truth.delay).abs().tolist(),
        "base": {"count": int(len(rel)), "significant": int(significant.sum()),
                 "max_error_significant": float(rel[significant].max()) if significant.any() else None,
                 "within_2_percent": int((rel[significant] <= 0.02).sum()),
                 "worst": sorted(([ident.identifiability.names[c], float(r)] for c, r, ok in
                                  zip(ident.identifiability.columns, rel, significant) if ok), key=lambda e: -e[1])[:6],
                 "norm_error": float((beta_fit - beta_true).norm() / beta_true.norm())},
        "consistency": {"min_mass": float(report["mass"].min()), "min_pseudo_inertia_eig": float(report["min_eig"].min()),
                        "min_triangle": float(report["triangle"].min())},
    }


def measure(run: Path, perturbation: Perturbation, horizon: float | None = None,
            scenarios: list[int] | None = None) -> dict:
    """The controller of ``run`` (a laparoscopy run folder) on the real robot over the run's own
    scenarios: ``{"predicted": (B,), "measured": (B,), ...}`` costs.

    *Predicted*: the run's closed loop (in the model it was tuned on, nominal or identified) rolled
    out with its own integrator. *Measured*: :class:`~torchvm.deploy.ControllerRuntime` at 1 kHz on
    :class:`RealPanda` from the run's initial pose, the scenario's exogenous inputs applied as they
    are in the model (:meth:`~torchvm.closed_loop.ClosedLoop.exogenous`): the force channels as
    generalized forces ``Σ Jᵀ d`` at the true state, the noise channels added to the robot's own
    noisy measurement, the reference given to the runtime; held over each period. The performance
    outputs are those of the loop at the true state and the controller's virtual-structure state;
    the cost states integrate the metric at 1 kHz (rectangle rule)."""
    import dataclasses

    from torchvm.config import build_metric, build_scenarios, parse_config
    from torchvm.deploy import ControllerRuntime, load_system
    from torchvm.rollout import rollout_costs

    loop, doc = load_system(run, "laparoscopy")
    cfg = parse_config(doc["config"])
    signals = build_scenarios(cfg.scenarios, loop, cfg.seed)
    metric = build_metric(cfg.metric, loop)
    integrator = cfg.integrator if horizon is None else dataclasses.replace(cfg.integrator, horizon=horizon)
    chosen = list(range(signals.batch)) if scenarios is None else list(scenarios)
    signals = signals[chosen]
    with torch.no_grad():
        predicted = rollout_costs(loop, signals, metric, integrator)
    B, steps = signals.batch, round(integrator.horizon * 1000.0)
    runtimes = [ControllerRuntime.from_run(run, "simulator", max_energy=100.0) for _ in range(B)]
    robots = [RealPanda(perturbation, payload=True) for _ in range(B)]
    measurements = []
    for runtime, robot in zip(runtimes, robots):
        q, qd, _ = robot.reset(runtime.q0.numpy())
        runtime.reset(q, qd)
        measurements.append((q, qd))
    states, inputs, rates = [], [], []
    actuators = np.zeros(loop.n_a)  # the performance outputs do not depend on the model's actuator states

    def true_state(robot, runtime) -> np.ndarray:
        (q, qd), (qc, qcd) = robot.state(), runtime.structure_state
        return np.concatenate((q, qc, qd, qcd, actuators))

    for k in range(steps):  # the B scenarios in lockstep: one batched call of the loop per period
        t = k * 1e-3
        w, wd = signals(t), signals.rate(t)
        x = torch.from_numpy(np.stack([true_state(robot, rt) for robot, rt in zip(robots, runtimes)]))
        states.append(x)
        inputs.append(w)
        rates.append(wd)
        with torch.no_grad():
            ex = {key: v.numpy() for key, v in loop.exogenous(x, w, wd).items()}
        for b, (runtime, robot) in enumerate(zip(runtimes, robots)):
            q, qd = measurements[b]
            if "q_noise" in ex:
                q = q + ex["q_noise"][b]
            if "qd_noise" in ex:
                qd = qd + ex["qd_noise"][b]
            tau = runtime.step(q, qd, *(ex[key][b] if key in ex else None for key in ("reference", "reference_rate")))
            measurements[b] = robot.step(tau, external=ex["tau"][b])[:2]
    xs, ws, wds = torch.stack(states), torch.stack(inputs), torch.stack(rates)  # (steps, B, ·)
    with torch.no_grad():
        ys = loop.dynamics(torch.zeros(()), xs, ws, wds)[1]
        c = metric.initial(B, xs)
        for k in range(steps):
            c = c + 1e-3 * metric.derivative(c, ws[k], ys[k])
        measured = metric.cost(c)
    clamps = [int(rt.clamp_events) for rt in runtimes]
    peaks = ys.norm(dim=-1).max(0).values.tolist()
    return {"run": str(run), "scenarios": chosen, "horizon": integrator.horizon, "integrator_dt": integrator.dt,
            "predicted": predicted.tolist(), "measured": measured.tolist(), "clamp_events": clamps, "peak_output": peaks,
            "predicted_worst": float(predicted.max()), "measured_worst": float(measured.max()),
            "run_cost": doc.get("cost")}


#: The nominal-tuned controller: the committed laparoscopy_7 run (paper Table III, nominal model).
NOMINAL_RUN = ROOT / "experiments" / "results" / "laparoscopy" / "runs" / "laparoscopy_7"


def _shown(path: Path) -> str:
    """``path`` relative to the repository when inside it (so that committed results name no
    machine's folders), else as given."""
    path = path.resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


#: The re-tuning runs: (folder, on the identified plant, with the paper's soft limits).
RUNS = {"retuned": (True, True), "retuned_without_limits": (True, False), "nominal_without_limits": (False, False)}


def retune(out: Path, quick: bool) -> dict[str, Path]:
    """``python train.py experiment=laparoscopy_7 system.plant=OUT/plant`` into ``OUT/runs/retuned``,
    and, to see what the paper's soft limits still do once the actuators are modelled, the same
    without them (``tuner.limit_weight=0``) on the identified plant and on the nominal model
    (``--quick``: 2 SQP iterations on a 0.3 s horizon, the first run only); the run folders."""
    shortest = load_plant(out / "plant")[0].shortest_time_constant()
    # RK4 is stable on the actuator states for dt < 2.785 τ (torchvm.config.check_actuator_step):
    # the laparoscopy step of 2 ms, or the shortest time constant rounded down to 0.25 ms
    dt = 2e-3 if shortest is None else min(2e-3, max(2.5e-4, math.floor(shortest[0] / 2.5e-4) * 2.5e-4))
    runs = {}
    for name, (identified, limits) in RUNS.items():
        if quick and name != "retuned":
            continue
        run = out / "runs" / name
        command = [sys.executable, "train.py", "experiment=laparoscopy_7", f"name=laparoscopy_7_{name}",
                   f"hydra.run.dir={_shown(run)}", "figures=false", "progress=false"]
        if identified:
            command += [f"system.plant={_shown(out / 'plant')}", f"integrator.dt={dt}"]
        if not limits:
            command.append("tuner.limit_weight=0")
        if quick:
            command += ["tuner.steps=2", "integrator.horizon=0.3"]
        print(" ".join(command[1:]), flush=True)
        subprocess.run(command, cwd=ROOT, check=True)
        runs[name] = run
    return runs


def deploy(out: Path, perturbation: Perturbation, quick: bool) -> dict:
    """Both controllers on the real robot (:func:`measure`), and the nominal-tuned one on the
    nominal robot too (the measuring chain's own error: 1 kHz zero-order hold against the model's
    continuous control); written to ``OUT/deployment.json``."""
    horizon, chosen = (0.3, [0, 3]) if quick else (None, None)
    nominal_robot = Perturbation(noise={"q": 0.0, "qd": 0.0, "tau": 0.0})
    result = {
        "nominal_tuned_on_nominal_robot": measure(NOMINAL_RUN, nominal_robot, horizon, chosen),
        "nominal_tuned": measure(NOMINAL_RUN, perturbation, horizon, chosen),
        "retuned": measure(out / "runs" / "retuned", perturbation, horizon, chosen),
    }
    for part in result.values():
        part["run"] = _shown(Path(part["run"]))
    write_atomic(out / "deployment.json", (json.dumps(result, indent=2) + "\n").encode())
    return result


def audit(out: Path) -> dict:
    """The energy audit of the re-tuned controller on the identified plant, over its scenarios:
    per scenario ``ΔE`` (the storage's change, the identified gravity mismatch, friction and
    actuators included), ``∫P_supplied`` and ``∫P_dissipated`` (:class:`~torchvm.closed_loop.EnergyAudit`);
    passive when ``ΔE ≤ ∫P_supplied``. Written to ``OUT/audit.json``."""
    from experiments.laparoscopy_table import audit as energy_audit
    from torchvm.config import build_scenarios, parse_config
    from torchvm.deploy import load_system

    loop, doc = load_system(out / "runs" / "retuned", "laparoscopy")
    cfg = parse_config(doc["config"])
    signals = build_scenarios(cfg.scenarios, loop, cfg.seed)
    delta, supplied, dissipated = energy_audit(loop, signals, cfg.integrator)
    result = {"delta_E": delta.tolist(), "supplied": supplied.tolist(), "dissipated": dissipated.tolist(),
              "largest_excess_J": float((delta - supplied).max()),
              "largest_balance_error_J": float((delta - (supplied - dissipated)).abs().max()),
              "integrator_dt": cfg.integrator.dt}
    write_atomic(out / "audit.json", (json.dumps(result, indent=2) + "\n").encode())
    return result


def report(out: Path) -> str:
    """``OUT/report.md`` (identification and deployment tables) and ``OUT/deployment.png`` from the
    JSON files of the earlier steps; returns the Markdown."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.common import save_figure

    ident = json.loads((out / "identification.json").read_text())
    dep = json.loads((out / "deployment.json").read_text())
    j = range(1, len(ident["validation_rmse"]) + 1)
    ms = lambda v: " ".join(f"{1e3 * x:.2f}" for x in v)  # noqa: E731
    excitation = json.loads((out / "excitation.json").read_text())
    lines = [
        "### Identification", "",
        f"Excitation design: condition number of the column-scaled base regressor "
        f"{excitation.get('condition_at_1kHz', float('nan')):.1f} on the 1 kHz samples of the logs "
        f"({excitation['condition_number']:.1f} on the design's own grid); every limit held "
        f"(largest effort-limit violation {excitation['violation']:.3g}).", "",
        f"Identification: {ident['rank']} base parameters, condition number {ident['condition_number']:.1f}, "
        f"{ident['identify_s']:.0f} s.", "",
        "| quantity | identified | true | error |", "|---|---|---|---|",
        f"| payload mass [kg] | {ident['payload']['mass'][0]:.4f} | {ident['payload']['mass'][1]:.4f} | "
        f"{100 * ident['payload']['mass_error']:.2f} % |",
        f"| payload centre of mass [mm] | {' '.join(f'{1e3 * x:.1f}' for x in ident['payload']['com'][0])} | "
        f"{' '.join(f'{1e3 * x:.1f}' for x in ident['payload']['com'][1])} | {1e3 * ident['payload']['com_error_m']:.2f} mm |",
        f"| viscous [N·m·s/rad] | {' '.join(f'{x:.3f}' for x in ident['viscous'][0])} | "
        f"{' '.join(f'{x:.3f}' for x in ident['viscous'][1])} | ≤ {100 * max(ident['viscous_error']):.1f} % |",
        f"| lag [ms] | {ms(ident['lag'][0])} | {ms(ident['lag'][1])} | ≤ {1e3 * max(ident['lag_error_s']):.3f} ms |",
        f"| delay [ms] | {ms(ident['delay'][0])} | {ms(ident['delay'][1])} | ≤ {1e3 * max(ident['delay_error_s']):.3f} ms |",
        f"| base parameters (> 10 σ: {ident['base']['significant']} of {ident['base']['count']}) | | | "
        f"{ident['base'].get('within_2_percent', '?')} within 2 %, ≤ {100 * (ident['base']['max_error_significant'] or 0.0):.1f} % "
        f"each, {100 * ident['base']['norm_error']:.2f} % in norm |",
        "", "The base parameters farthest from the truth (relative error): "
        + ", ".join(f"{name} {100 * err:.1f} %" for name, err in ident["base"].get("worst", [])) + ".",
        "", "Held-out torque RMSE [N·m], validation log, joints " + ", ".join(map(str, j)) + ": "
        + ", ".join(f"{x:.3f}" for x in ident["validation_rmse"]) + ".", "",
        f"Physical consistency of every identified body: smallest mass {ident['consistency']['min_mass']:.3g} kg, "
        f"smallest pseudo-inertia eigenvalue {ident['consistency']['min_pseudo_inertia_eig']:.3g}, "
        f"smallest triangle-inequality margin {ident['consistency']['min_triangle']:.3g}.", "",
        "### Deployment on the real robot", "",
        "| controller | robot | predicted worst | measured worst | measured / predicted |", "|---|---|---|---|---|",
    ]
    names = {"nominal_tuned_on_nominal_robot": ("nominal-tuned", "nominal (no perturbation)"),
             "nominal_tuned": ("nominal-tuned", "real"), "retuned": ("re-tuned on the identified plant", "real")}
    for key, (controller, robot) in names.items():
        part = dep[key]
        lines.append(f"| {controller} | {robot} | {part['predicted_worst']:.5f} | {part['measured_worst']:.5f} | "
                     f"{part['measured_worst'] / part['predicted_worst']:.3f} |")
    lines += ["", "Per scenario (predicted → measured):", "",
              "| scenario | " + " | ".join(f"{names[k][0]} on {names[k][1]}" for k in names) + " |",
              "|---|" + "---|" * len(names)]
    for i, scenario in enumerate(dep["nominal_tuned"]["scenarios"]):
        lines.append(f"| {scenario} | " + " | ".join(f"{dep[k]['predicted'][i]:.5f} → {dep[k]['measured'][i]:.5f}"
                                                       for k in names) + " |")
    if (out / "audit.json").exists():
        energy = json.loads((out / "audit.json").read_text())
        lines += ["", f"Energy audit of the re-tuned controller on the identified plant (RK4 at "
                  f"{1e3 * energy['integrator_dt']:g} ms): largest ΔE − ∫P_supplied over the scenarios "
                  f"{energy['largest_excess_J']:.3g} J (passive: ≤ 0), largest |ΔE − (∫P_supplied − ∫P_dissipated)| "
                  f"{energy['largest_balance_error_J']:.3g} J."]
    runs = {"nominal-tuned (committed laparoscopy_7)": NOMINAL_RUN,
            **{name: out / "runs" / name for name in RUNS if (out / "runs" / name / "tuned_params.json").exists()}}
    docs = {label: json.loads((run / "tuned_params.json").read_text()) for label, run in runs.items()}
    names_of = list(next(iter(docs.values()))["parameters"])
    lines += ["", "### The tuned parameters", "",
              "| run | model | soft limits | worst case (its model) | " + " | ".join(names_of) + " |",
              "|---|---|---|---|" + "---|" * len(names_of)]
    for label, doc in docs.items():
        system = doc["config"]["system"]
        weight = doc["config"]["tuner"].get("limit_weight", 1.0)
        lines.append(f"| {label} | {'identified' if system.get('plant') else 'nominal'} | "
                     f"{'yes' if weight else 'no'} | {doc['cost']:.5f} | "
                     + " | ".join(f"{doc['parameters'][n]['value']:.1f}" for n in names_of) + " |")
    text = "\n".join(lines) + "\n"
    write_atomic(out / "report.md", text.encode())
    fig, ax = plt.subplots(figsize=(7, 3.2))
    scen = dep["nominal_tuned"]["scenarios"]
    width = 0.2
    for i, (key, colour) in enumerate((("nominal_tuned", "C0"), ("retuned", "C1"))):
        x = np.arange(len(scen)) + (i - 0.5) * 2 * width
        ax.bar(x - width / 2, dep[key]["predicted"], width, color=colour, alpha=0.45, label=f"{names[key][0]}: predicted")
        ax.bar(x + width / 2, dep[key]["measured"], width, color=colour, label=f"{names[key][0]}: measured")
    ax.set_xticks(np.arange(len(scen)), [str(s) for s in scen])
    ax.set_xlabel("scenario (paper Table III)")
    ax.set_ylabel("L2 gain cost")
    ax.legend(fontsize="x-small")
    save_figure(fig, out / "deployment.png")
    plt.close(fig)
    return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.data_driven", description=__doc__.split("\n\n")[0])
    ap.add_argument("--plant", type=Path, default=DEFAULT, help="the real robot's perturbations (JSON)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", choices=["excite", "identify", "tune", "deploy", "audit", "report"])
    a = ap.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    perturbation = Perturbation.load(a.plant)
    out = a.out
    out.mkdir(parents=True, exist_ok=True)
    steps = [a.only] if a.only else ["excite", "identify", "tune", "deploy", "audit", "report"]
    if "excite" in steps:
        excite(perturbation, out, a.quick)
    if "identify" in steps:
        info = json.loads((out / "excitation.json").read_text())
        logs = [Log.load(out / info["logs"][k]) for k in ("train_bare", "train_instrument")]
        fit = FitSettings()
        refine = RefineSettings(windows=8 if a.quick else 16, iterations=3 if a.quick else 8)
        t0 = time.perf_counter()
        ident = identify(logs, nominal(), fit, refine, progress=True)
        ident.save(out / "plant", ROOT / "torchvm" / "rigid" / "data" / "panda.urdf")
        validation_figure(out / "validation.png", ident.plant, Log.load(out / info["logs"]["validation"]), fit, nominal())
        result = {"identify_s": time.perf_counter() - t0, "condition_number": ident.identifiability.condition,
                  "rank": ident.identifiability.rank,
                  **score(ident, perturbation.truth(nominal()), Log.load(out / info["logs"]["validation"]), fit)}
        write_atomic(out / "identification.json", (json.dumps(result, indent=2) + "\n").encode())
        print(json.dumps(result, indent=2))
    if "tune" in steps:
        retune(out, a.quick)
    if "deploy" in steps:
        result = deploy(out, perturbation, a.quick)
        for name, part in result.items():
            print(f"{name}: predicted worst {part['predicted_worst']:.5f}, measured worst {part['measured_worst']:.5f}")
    if "audit" in steps:
        result = audit(out)
        print(f"energy audit on the identified plant: largest ΔE − ∫P_supplied {result['largest_excess_J']:.3g} J")
    if "report" in steps:
        report(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
