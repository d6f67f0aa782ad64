"""torchvm's floating base against Pinocchio's free flyer on example-robot-data's legged robots.

    python -m experiments.floating_base_pinocchio [--states 20] [--out FILE]

For solo12, anymal_c, go2, bolt and talos_reduced, ``load_robot(path, floating_base=True)`` against
``pinocchio.buildModelFromUrdf(path, JointModelFreeFlyer())`` at random states (normalised
quaternions, joints and velocities standard normal, torques ×5): the largest relative error
``‖a − b‖ / max(1, ‖b‖)`` of RNEA, the symmetrised CRBA and forward dynamics (ABA), and the largest
absolute error of ``integrate`` and ``difference``. Writes a markdown table (default
``experiments/results/quadruped/pinocchio.md``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pinocchio as pin
import torch

from experiments.common import machine
from torchvm import crba, difference, forward_dynamics, integrate, load_robot, rnea
from torchvm.io import write_atomic
from torchvm.systems.quadruped import robot_file

ROOT = Path(__file__).resolve().parents[1]
ROBOTS = {
    "solo12": "solo_description/robots/solo12.urdf",
    "anymal_c": "anymal_c_simple_description/urdf/anymal.urdf",
    "go2": "go2_description/urdf/go2.urdf",
    "bolt": "bolt_description/robots/bolt.urdf",
    "talos_reduced": "talos_data/robots/talos_reduced.urdf",
}


def errors(path: Path, states: int, seed: int) -> dict[str, float]:
    model = load_robot(path, floating_base=True)
    pm = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer())
    pd = pm.createData()
    rng = np.random.default_rng(seed)
    worst = dict.fromkeys(("rnea", "crba", "aba", "integrate", "difference"), 0.0)
    rel = lambda a, b: float(np.linalg.norm(a - b) / max(1.0, np.linalg.norm(b)))  # noqa: E731
    for _ in range(states):
        qs = []
        for _ in range(2):
            quat = rng.normal(size=4)
            qs.append(np.concatenate((rng.normal(size=3), quat / np.linalg.norm(quat), rng.normal(size=model.nj))))
        q, q1 = qs
        v, a, tau = rng.normal(size=model.nv), rng.normal(size=model.nv), 5.0 * rng.normal(size=model.nv)
        t = lambda x: torch.as_tensor(x)  # noqa: E731
        M = pin.crba(pm, pd, q)
        M = np.triu(M) + np.triu(M, 1).T
        worst["rnea"] = max(worst["rnea"], rel(rnea(model, t(q), t(v), t(a)).numpy(), pin.rnea(pm, pd, q, v, a)))
        worst["crba"] = max(worst["crba"], rel(crba(model, t(q)).numpy(), M))
        worst["aba"] = max(worst["aba"], rel(forward_dynamics(model, t(q), t(v), t(tau)).numpy(), pin.aba(pm, pd, q, v, tau)))
        worst["integrate"] = max(worst["integrate"], float(np.abs(integrate(model, t(q), t(v)).numpy() - pin.integrate(pm, q, v)).max()))
        worst["difference"] = max(worst["difference"], float(np.abs(difference(model, t(q), t(q1)).numpy()
                                                                   - pin.difference(pm, q, q1)).max()))
    return {"nq": model.nq, "nv": model.nv, **worst}


def main(states: int, out: Path) -> str:
    lines = [f"torchvm floating base vs Pinocchio's free flyer, {states} random states per robot; {machine()}", "",
             "| robot | nq | nv | RNEA (rel.) | CRBA (rel.) | ABA (rel.) | integrate (abs.) | difference (abs.) |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for k, (name, rel) in enumerate(ROBOTS.items()):
        e = errors(robot_file(rel), states, seed=k)
        lines.append(f"| {name} | {e['nq']} | {e['nv']} | {e['rnea']:.1e} | {e['crba']:.1e} | {e['aba']:.1e} | "
                     f"{e['integrate']:.1e} | {e['difference']:.1e} |")
    text = "\n".join(lines) + "\n"
    write_atomic(out, text.encode())
    print(text)
    return text


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, default=20)
    p.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "quadruped" / "pinocchio.md")
    a = p.parse_args()
    main(a.states, a.out)
