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


def play(perturbation: Perturbation, trajectories: list[Fourier], payload: bool, note: str) -> Log:
    """Play ``trajectories`` on the real robot (instrument mounted or not) from its ready pose; the log."""
    plant = nominal()
    robot = RealPanda(perturbation, payload=payload)
    tracker = Tracker(plant.model(payload), trajectories, kp=400.0, kd=40.0)
    q, qd, tau_s = robot.reset(np.array(READY))
    tracker.reset(q, qd, payload=payload, note=note)
    while not tracker.done:
        tau = tracker.step(q, qd, tau_s)
        q, qd, tau_s = robot.step(tau)
    return tracker.log()


def excite(perturbation: Perturbation, out: Path, quick: bool) -> dict:
    settings = DesignSettings(trajectories=2, harmonics=5, period=4.0 if quick else 8.0,
                              iterations=10 if quick else 60, samples=100 if quick else 150)
    t0 = time.perf_counter()
    trajectories, info = design(load_robot("panda"), settings, velocity_limits=torch.tensor(VELOCITY))
    validation, _ = design(load_robot("panda"), DesignSettings(**{**settings.__dict__, "trajectories": 1, "seed": 5,
                                                                  "iterations": 10 if quick else 30}),
                           velocity_limits=torch.tensor(VELOCITY))
    design_s = time.perf_counter() - t0
    logs = out / "logs"
    names = {}
    for payload in (False, True):
        tag = "instrument" if payload else "bare"
        log = play(perturbation, trajectories, payload, f"excitation, {tag}")
        names[f"train_{tag}"] = str(log.save(logs / f"train_{tag}.npz").relative_to(out))
    log = play(perturbation, validation, True, "validation, instrument")
    names["validation"] = str(log.save(logs / "validation.npz").relative_to(out))
    doc = {"trajectories": [t.to_dict() for t in trajectories], "validation": [t.to_dict() for t in validation],
           "condition_number": info["condition"], "violation": info["violation"], "design_s": design_s, "logs": names}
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
                 "norm_error": float((beta_fit - beta_true).norm() / beta_true.norm())},
        "consistency": {"min_mass": float(report["mass"].min()), "min_pseudo_inertia_eig": float(report["min_eig"].min()),
                        "min_triangle": float(report["triangle"].min())},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.data_driven", description=__doc__.split("\n\n")[0])
    ap.add_argument("--plant", type=Path, default=DEFAULT, help="the real robot's perturbations (JSON)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--only", choices=["excite", "identify", "tune", "deploy", "report"])
    a = ap.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    perturbation = Perturbation.load(a.plant)
    out = a.out
    out.mkdir(parents=True, exist_ok=True)
    steps = [a.only] if a.only else ["excite", "identify"]
    if "excite" in steps:
        excite(perturbation, out, a.quick)
    if "identify" in steps:
        info = json.loads((out / "excitation.json").read_text())
        logs = [Log.load(out / info["logs"][k]) for k in ("train_bare", "train_instrument")]
        fit = FitSettings()
        refine = RefineSettings(windows=8 if a.quick else 40, iterations=3 if a.quick else 15)
        t0 = time.perf_counter()
        ident = identify(logs, nominal(), fit, refine, progress=True)
        ident.save(out / "plant", ROOT / "torchvm" / "rigid" / "data" / "panda.urdf")
        result = {"identify_s": time.perf_counter() - t0, "condition_number": ident.identifiability.condition,
                  "rank": ident.identifiability.rank,
                  **score(ident, perturbation.truth(nominal()), Log.load(out / info["logs"]["validation"]), fit)}
        write_atomic(out / "identification.json", (json.dumps(result, indent=2) + "\n").encode())
        print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
