"""Reaching with a tanh spring and a tanh damper (paper Sec. IV.A) against a static obstacle.

The Panda's flange is pulled towards a target 0.25 m away, behind a wall 0.05 m in front of it.
The wall is a passive environment (a stiff one-sided spring with damping) acting on the flange.
With a tanh spring saturating at σ₁ the static force on the wall settles at σ₁ at most, however
far the target is; with a linear spring of the same stiffness it is k × (remaining distance).
The impact peak is larger than the static force: it also stops the arm's momentum. Prints the
peak and final (static) wall forces for both; writes reaching_obstacle.png.

    python -m experiments.reaching_obstacle [--quick] [--out DIR]
"""

from __future__ import annotations

from pathlib import Path

import torch

from experiments.common import save_figure, trajectory
from torchvm.closed_loop import ClosedLoop, Output
from torchvm.components import ContactSpring, LinearDamper, LinearSpring, LocalisedDamper, TanhDamper, TanhSpring
from torchvm.controller import Controller
from torchvm.coordinates import Difference, Projection, Reference, RobotJoints, RobotPoint
from torchvm.rigid import load_robot, point_position

READY = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)
K, SIGMA_SPRING, C, SIGMA_DAMPER = 300.0, 5.0, 40.0, 5.0
WALL_K, WALL_C = 5000.0, 50.0
GAP, DISTANCE = 0.05, 0.25


def in_contact(z: torch.Tensor) -> torch.Tensor:
    """Smooth contact indicator of the wall damper, in [0, 1] (≈ 1 beyond 1 mm penetration)."""
    return torch.sigmoid(4000.0 * z[..., 0])


def reaching_loop(saturating: bool) -> tuple[ClosedLoop, Projection, Controller]:
    robot = load_robot("panda")
    q0 = torch.tensor(READY, dtype=torch.float64)
    start = point_position(robot, q0, "link8")
    target = start + torch.tensor([DISTANCE, 0.0, 0.0], dtype=torch.float64)
    pull = Difference(RobotPoint("link8"), Reference(target))
    spring = TanhSpring(K, SIGMA_SPRING) if saturating else LinearSpring(K)
    damper = TanhDamper(C, SIGMA_DAMPER) if saturating else LinearDamper(C)
    controller = Controller(
        robot,
        {"spring": (pull, spring), "damper": (pull, damper), "joints": (RobotJoints(list(range(7))), LinearDamper(0.5))},
    )
    penetration = Projection(RobotPoint("link8"), (1.0, 0.0, 0.0), offset=float(start[0]) + GAP)
    wall = Controller(
        robot,
        {"wall": (penetration, ContactSpring(WALL_K)), "wall_damping": (penetration, LocalisedDamper(WALL_C, in_contact))},
        gravity_compensation=False,
    )
    return ClosedLoop(controller, q0, outputs={"penetration": Output(penetration)}, environment=wall), penetration, wall


def run(saturating: bool, horizon: float, n: int = 201) -> dict:
    cl, penetration, wall = reaching_loop(saturating)
    ts = torch.linspace(0.0, horizon, n, dtype=torch.float64)
    xs, ys = trajectory(cl, ts, rtol=1e-8, atol=1e-10)
    from torchvm.coordinates import mechanism_state

    q, qd = xs[:, 0, :7], xs[:, 0, 7:]
    s = mechanism_state(cl.robot, q, qd)
    v = penetration.evaluate(s)
    with torch.no_grad():
        force = (wall.components["wall"].force(v.z) + wall.components["wall_damping"].force(v.z, v.zd))[:, 0]
    return {"t": ts, "force": force, "peak": float(force.max()), "final": float(force[-n // 10 :].mean()),
            "penetration": ys[:, 0, 0]}


def main(quick: bool = False, out: Path = Path("outputs/examples")) -> dict:
    horizon = 2.5 if quick else 5.0
    sat, lin = run(True, horizon), run(False, horizon)
    print(f"target {DISTANCE} m away, wall after {GAP} m; tanh spring σ₁ = {SIGMA_SPRING} N, tanh damper σ₂ = {SIGMA_DAMPER} N")
    print("| controller | peak wall force (N) | final wall force (N) |")
    print("|---|---|---|")
    print(f"| tanh spring + tanh damper | {sat['peak']:.3f} | {sat['final']:.3f} |")
    print(f"| linear spring + linear damper (k = {K:g}, c = {C:g}) | {lin['peak']:.3f} | {lin['final']:.3f} |")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(6, 3.5))
        ax.plot(sat["t"], sat["force"], label="tanh spring + damper")
        ax.plot(lin["t"], lin["force"], label="linear spring + damper")
        ax.axhline(SIGMA_SPRING, color="k", ls=":", label="σ₁")
        ax.set_xlabel("time (s)")
        ax.set_ylabel("force on the wall (N)")
        ax.set_yscale("symlog", linthresh=1.0)
        ax.legend()
        ax.grid(alpha=0.3)
        print("figure:", save_figure(fig, Path(out) / "reaching_obstacle.png"))
    except ImportError:  # pragma: no cover
        pass
    return {"tanh": sat, "linear": lin}


if __name__ == "__main__":
    from experiments.common import run_example

    run_example(main, __doc__)
