"""The virtual cart on a rail (paper Fig. 4): the Panda's flange is tied by a spring and a damper
to a virtual cart on a linear rail; a constant force pulls the cart, its friction sets the speed.

Prints, for several cart masses and frictions, the flange speed along the rail at the end, the
prediction F / c_cart, and the time to reach 63 % of the final speed; writes virtual_cart.png.

    python -m experiments.virtual_cart [--quick] [--out DIR]
"""

from __future__ import annotations

from pathlib import Path

import torch

from torchvm.closed_loop import Channel, ClosedLoop, Output
from torchvm.components import LinearDamper, LinearSpring
from torchvm.controller import Controller
from torchvm.coordinates import Difference, RobotJoints, RobotPoint, StructureJoints, StructurePoint
from torchvm.rigid import load_robot, point_jacobian, point_position
from torchvm.structures import Body, rigid_tree

READY = (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398)
RAIL = (1.0, 0.0, 0.0)
FORCE = 2.0  # N on the cart
NULL_DAMPING = 0.05  # N·m·s/rad on every robot joint


def cart_loop(mass: float, friction: float, k: float = 800.0, c: float = 40.0) -> ClosedLoop:
    robot = load_robot("panda")
    q0 = torch.tensor(READY, dtype=torch.float64)
    start = point_position(robot, q0, "link8")
    rail = rigid_tree([Body("cart", "prismatic", RAIL, xyz=tuple(start.tolist()), mass=mass)], name="rail")
    tie = Difference(RobotPoint("link8"), StructurePoint("cart"))
    controller = Controller(
        robot,
        {
            "tie_spring": (tie, LinearSpring(k)),
            "tie_damper": (tie, LinearDamper(c)),
            "cart_friction": (StructureJoints(["cart"]), LinearDamper(friction)),
            # light joint damping: lets the free null-space motion of the 7-DOF arm die out; it
            # is robot-side friction, so it lowers the steady speed slightly below F / c_cart
            "null_space_damper": (RobotJoints(list(range(7))), LinearDamper(NULL_DAMPING)),
        },
        structure=rail,
    )
    return ClosedLoop(
        controller,
        q0,
        channels={"pull": Channel("force", FORCE, at=StructureJoints(["cart"]))},
        outputs={"flange": Output(RobotPoint("link8"))},
    )


def run(mass: float, friction: float, horizon: float, n: int = 121) -> dict:
    cl = cart_loop(mass, friction)
    ts = torch.linspace(0.0, horizon, n, dtype=torch.float64)
    from experiments.common import trajectory

    xs, _ = trajectory(cl, ts, lambda t: torch.ones(1, 1, dtype=torch.float64))
    q, qd = xs[:, 0, : cl.n_r], xs[:, 0, cl.n_r + cl.n_c : 2 * cl.n_r + cl.n_c]
    J = point_jacobian(cl.robot, q, "link8")[:, :3]
    speed = ((J @ qd.unsqueeze(-1)).squeeze(-1) * torch.tensor(RAIL, dtype=torch.float64)).sum(-1)
    final = float(speed[-n // 8 :].mean())  # mean over the last 1/8 of the run
    rise = float(ts[int((speed >= 0.632 * final).nonzero()[0, 0])])
    return {"mass": mass, "friction": friction, "t": ts, "speed": speed, "final": final,
            "predicted": FORCE / friction, "rise": rise, "peak": float(speed.max())}


def main(quick: bool = False, out: Path = Path("outputs/examples")) -> list[dict]:
    horizon = 3.0 if quick else 6.0
    nominal = (1.0, 40.0)
    masses = (1.0, 4.0) if quick else (1.0, 4.0, 10.0)
    frictions = (40.0, 80.0) if quick else (40.0, 80.0, 160.0)
    runs = [run(m, nominal[1], horizon) for m in masses] + [run(nominal[0], c, horizon) for c in frictions[1:]]
    print("| cart mass (kg) | cart friction (N·s/m) | final speed (m/s) | F/c (m/s) | 63 % rise time (s) |")
    print("|---|---|---|---|---|")
    for r in runs:
        print(f"| {r['mass']:g} | {r['friction']:g} | {r['final']:.4f} | {r['predicted']:.4f} | {r['rise']:.3f} |")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        from experiments.common import save_figure

        fig, axes = plt.subplots(1, 2, figsize=(10, 3.5), sharey=True)
        for r in runs[: len(masses)]:
            axes[0].plot(r["t"], r["speed"], label=f"cart {r['mass']:g} kg")
        for r in [runs[0]] + runs[len(masses):]:
            axes[1].plot(r["t"], r["speed"], label=f"friction {r['friction']:g} N·s/m")
        for ax, title in zip(axes, ("heavier cart: same top speed, slower rise", "more friction: lower top speed")):
            ax.set_xlabel("time (s)")
            ax.set_title(title)
            ax.legend()
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("flange speed along the rail (m/s)")
        print("figure:", save_figure(fig, Path(out) / "virtual_cart.png"))
    except ImportError:  # pragma: no cover
        pass
    return runs


if __name__ == "__main__":
    from experiments.common import run_example

    run_example(main, __doc__)
