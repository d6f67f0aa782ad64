"""The laparoscopic virtual instrument on the bundled Panda (paper Figs. 6 and 7), nominal
parameters (springs 1000 N/m, dampers 10 N·s/m, J1/J4 dampers 10 N·m·s/rad).

(a) null-space motion: 1 N·m on joint 1 for 12 s; prints the largest tip and RCM errors and how
    far joint 1 travelled;
(b) a 5 N and a 10 N step force at the RCM (on the instrument, at its point nearest the RCM,
    along world y) with linear springs versus tanh springs saturating at 10 N; prints the largest
    RCM and tip errors.

Writes laparoscopy_nullspace.png and laparoscopy_rcm_force.png.

    python -m experiments.laparoscopy_examples [--quick] [--out DIR]
"""

from __future__ import annotations

from pathlib import Path

import torch

from experiments.common import save_figure, trajectory
from torchvm.closed_loop import Channel, ClosedLoop
from torchvm.coordinates import RobotJoints
from torchvm.systems.laparoscopy import LaparoscopyParameters, laparoscopy_closed_loop

DIRECTION = torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64)


def errors(cl: ClosedLoop, ys: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Tip error norm (K, B) and RCM error norm (K, B) in metres (outputs are unweighted here:
    the RCM block carries the weight √0.2, undone)."""
    tip = ys[..., cl.outputs_slices["tip_error"]].norm(dim=-1)
    rcm = ys[..., cl.outputs_slices["rcm_error"]].norm(dim=-1) / 0.2**0.5
    return tip, rcm


def null_space(horizon: float = 12.0, n: int = 121) -> dict:
    base = laparoscopy_closed_loop(inputs=())
    cl = ClosedLoop(base.controller, base.q0, {"tau_j1": Channel("force", 1.0, at=RobotJoints(["joint1"]))},
                    base.output_specs, qc0=base.qc0)
    ts = torch.linspace(0.0, horizon, n, dtype=torch.float64)
    xs, ys = trajectory(cl, ts, lambda t: torch.ones(1, 1, dtype=torch.float64))
    tip, rcm = errors(cl, ys)
    q1 = xs[:, 0, 0]
    return {"t": ts, "tip": tip[:, 0], "rcm": rcm[:, 0], "q1": q1, "max_tip": float(tip.max()), "max_rcm": float(rcm.max()),
            "travel": float((q1 - q1[0]).abs().max())}


def rcm_force(saturation: float | None, horizon: float = 3.0, n: int = 151) -> dict:
    cl = laparoscopy_closed_loop(LaparoscopyParameters(saturation=saturation), inputs=("d_rcm",), weights={"d_rcm": 1.0})
    forces = torch.tensor([5.0, 10.0], dtype=torch.float64)
    ts = torch.linspace(0.0, horizon, n, dtype=torch.float64)
    step = lambda t: forces[:, None] * DIRECTION * (t >= 0.1 * horizon).to(torch.float64)  # (2, 3)
    xs, ys = trajectory(cl, ts, step, batch=2)
    tip, rcm = errors(cl, ys)
    return {"t": ts, "tip": tip, "rcm": rcm, "forces": forces, "max_tip": tip.max(0).values, "max_rcm": rcm.max(0).values}


def main(quick: bool = False, out: Path = Path("outputs/examples")) -> dict:
    ns = null_space(horizon=2.0 if quick else 12.0, n=41 if quick else 121)
    print(f"(a) null space, 1 N·m on J1 for {float(ns['t'][-1]):g} s: joint 1 moved {ns['travel']:.3f} rad; "
          f"max tip error {1e3 * ns['max_tip']:.4f} mm, max RCM error {1e3 * ns['max_rcm']:.4f} mm")
    horizon = 1.5 if quick else 3.0
    lin, sat = rcm_force(None, horizon), rcm_force(10.0, horizon)
    print("(b) step force at the RCM (world y):")
    print("| springs | force (N) | max RCM error (mm) | max tip error (mm) |")
    print("|---|---|---|---|")
    for name, r in (("linear", lin), ("tanh, σ = 10 N", sat)):
        for k, f in enumerate(r["forces"].tolist()):
            print(f"| {name} | {f:g} | {1e3 * float(r['max_rcm'][k]):.3f} | {1e3 * float(r['max_tip'][k]):.3f} |")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(1, 2, figsize=(10, 3.5))
        ax[0].plot(ns["t"], 1e3 * ns["tip"], label="tip error")
        ax[0].plot(ns["t"], 1e3 * ns["rcm"], label="RCM error")
        ax[0].set_ylabel("error (mm)")
        ax[1].plot(ns["t"], ns["q1"])
        ax[1].set_ylabel("joint 1 (rad)")
        for a in ax:
            a.set_xlabel("time (s)")
            a.grid(alpha=0.3)
        ax[0].legend()
        fig.suptitle("null-space motion under 1 N·m on J1")
        save_figure(fig, Path(out) / "laparoscopy_nullspace.png")
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.5), sharey=True)
        for a, (name, r) in zip(ax, (("linear springs", lin), ("tanh springs, σ = 10 N", sat))):
            for k, f in enumerate(r["forces"].tolist()):
                a.plot(r["t"], 1e3 * r["rcm"][:, k], label=f"RCM error, {f:g} N")
                a.plot(r["t"], 1e3 * r["tip"][:, k], "--", label=f"tip error, {f:g} N")
            a.set_title(name)
            a.set_xlabel("time (s)")
            a.grid(alpha=0.3)
            a.legend(fontsize=8)
        ax[0].set_ylabel("error (mm)")
        print("figures:", save_figure(fig, Path(out) / "laparoscopy_rcm_force.png").parent)
    except ImportError:  # pragma: no cover
        pass
    return {"null_space": ns, "linear": lin, "tanh": sat}


if __name__ == "__main__":
    from experiments.common import run_example

    run_example(main, __doc__)
