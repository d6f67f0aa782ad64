"""The paper's experiment in simulation, and robustness beyond it (paper Sec. VII).

    python -m experiments.laparoscopy_robustness [--run RUN] [--draws 25] [--horizon 10] [--end-stops] [--quick] [--out DIR]

The tuned laparoscopy controller (``RUN``, default the committed ``laparoscopy_7`` run) follows the
experiment's figure-8 reference ``r = [0.02 sin t, 0.01 sin 2t, 0]`` m around its start tip for
``horizon`` seconds, at four RCM poses a few centimetres from the training one (the paper does not
give its poses):

    A = nominal + (+3, +3, 0) cm,  B = nominal + (+3, −3, 0) cm,
    C = nominal + (−3, +3, −2) cm, D = nominal + (−3, −3, +2) cm,

each on ``draws`` perturbed plants: every body's mass and rotational inertia scaled by a factor
uniform in [0.8, 1.2], viscous joint friction uniform in [0, 0.5] N·m·s/rad and Coulomb friction
uniform in [0, 0.5] N·m (smoothed as f·tanh(q̇ / 1e-3 rad/s)) per joint. The controller runs at
1 kHz (:meth:`torchvm.deploy.ControllerRuntime.step_batch`, its torques held over each millisecond)
on the nominal model it was tuned on; the plant is integrated by RK4 in 0.25 ms steps.

Energy: with the plant's gravity only partly compensated, the storage is
``E = T(q, q̇) + T_VI + V_springs + V_g,true(q) − V_g,nominal(q)`` (the mismatch acts as an extra
potential), supplied only through the moving reference; friction dissipates. The script reports
the largest ``E(t) − E(0) − ∫P_reference`` over every draw (≤ 0 up to the zero-order-hold error
means the closed loop stayed within the supplied energy) and the largest |q − q0|.

``--end-stops`` adds passive virtual end stops (:func:`torchvm.controller.end_stops`) on every
joint to the tuned controller: 0.2 rad inside each URDF limit, a one-sided spring of 20 N·m/rad
and a damper reaching 2 N·m·s/rad at the limit. The table gives, per pose, how close any plant's
joint came to its limit (negative: beyond it) and how many plants left a limit; with end stops
the energy storage includes their springs.

Writes ``OUT/robustness.md`` (RCM and tip error mean ± std per pose beside the paper's real-robot
table, the worst draw) and ``OUT/robustness.png``; returns the numbers.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

from torchvm.codegen.rows import compile_rows
from torchvm.controller import end_stops
from torchvm.coordinates import mechanism_state
from torchvm.deploy import ControllerRuntime, RobotInterface
from torchvm.io import load_tuned_params, write_atomic
from torchvm.rigid import BodyInertias, forward_dynamics, kinetic_energy, link_pose
from torchvm.systems.laparoscopy import RCM, laparoscopy_system

DEFAULT_RUN = ROOT / "experiments" / "results" / "laparoscopy" / "runs" / "laparoscopy_7"
POSES = {"A": (0.03, 0.03, 0.0), "B": (0.03, -0.03, 0.0), "C": (-0.03, 0.03, -0.02), "D": (-0.03, -0.03, 0.02)}
#: Paper Table VI (real robot): (RCM error mean, std, tip error mean, std) [mm].
PAPER = {"A": (1.92, 1.10, 4.52, 3.77), "B": (2.34, 1.43, 5.70, 3.69), "C": (2.27, 0.79, 5.39, 3.65), "D": (2.15, 0.99, 5.30, 3.65)}
EPS_COULOMB = 1e-3
#: The end stops of ``--end-stops``: margin inside each limit [rad], stiffness [N·m/rad], damping at the limit [N·m·s/rad].
END_STOPS = dict(margin=0.2, stiffness=20.0, damping=2.0)


def figure8(t: float) -> tuple[list[float], list[float]]:
    return [0.02 * math.sin(t), 0.01 * math.sin(2 * t), 0.0], [0.02 * math.cos(t), 0.02 * math.cos(2 * t), 0.0]


def controller_at(pose: tuple[float, float, float], run: Path | None):
    """The tuned closed loop with its RCM moved by ``pose`` (start pose re-solved)."""
    rcm = [r + d for r, d in zip(RCM, pose)]
    loop = laparoscopy_system(rcm=rcm)
    if run is not None and (run / "tuned_params.json").exists():
        load_tuned_params(run / "tuned_params.json", loop)
    return loop


def plant_kernels(robot):
    """Compiled forward dynamics and energies of ``robot`` with per-row scales of every body's mass
    and inertia (one kernel for all draws)."""
    m, c, inertia = robot.mass, robot.com, robot.inertia

    def scaled(s):
        return BodyInertias(m * s[0], c, inertia * s[0][:, None, None])

    fd = compile_rows(lambda q, qd, tau, s: forward_dynamics(robot, q, qd, tau, inertias=scaled(s)),
                      [robot.nq] * 4, "the perturbed plant's forward dynamics")
    energy = compile_rows(
        lambda q, qd, s: torch.stack([kinetic_energy(robot, q, qd, inertias=scaled(s)),
                                      _potential(robot, q, m * s[0]) - _potential(robot, q, m)], -1),
        [robot.nq] * 3, "the perturbed plant's energies")
    return fd, energy


def _potential(robot, q, mass):
    """Gravitational potential −Σ mᵢ g·cᵢ with the body masses ``mass``."""
    from torchvm.rigid import body_kinematics

    kin = body_kinematics(robot, q)
    com = kin.p + (kin.R @ robot.com.unsqueeze(-1)).squeeze(-1)
    return 9.81 * (mass * com[..., 2]).sum(-1)


def with_end_stops(controller):
    """The controller with :data:`END_STOPS` on every joint of its robot."""
    return controller.with_components(end_stops(controller.robot, **END_STOPS))


def simulate(loop, draws: int, horizon: float, seed: int, rate: float = 1000.0, substeps: int = 4,
             controller=None) -> dict:
    """``controller``: the controller to run (default the loop's)."""
    g = torch.Generator().manual_seed(seed)
    robot, n = loop.robot, loop.robot.nq
    scale = 0.8 + 0.4 * torch.rand(draws, n, generator=g)
    viscous = 0.5 * torch.rand(draws, n, generator=g)
    coulomb = 0.5 * torch.rand(draws, n, generator=g)
    runtime = ControllerRuntime(controller or loop.controller, RobotInterface("controller", rate=rate, name="simulator"),
                                qc0=loop.qc0)
    fd, energy = plant_kernels(robot)
    q = loop.q0.expand(draws, n).clone()
    qd = torch.zeros_like(q)
    qc, qcd = loop.qc0.expand(draws, -1).clone(), torch.zeros(draws, loop.n_c)
    period, h = 1.0 / rate, 1.0 / (rate * substeps)
    steps = round(horizon * rate)
    qs, qds, qcs, qcds, refs, rates = (np.empty((steps + 1, draws, k)) for k in (n, n, loop.n_c, loop.n_c, 3, 3))
    clamps = 0

    def accel(q, qd, tau):
        friction = viscous * qd + coulomb * torch.tanh(qd / EPS_COULOMB)
        return fd(q, qd, tau - friction, scale)

    for k in range(steps + 1):
        r, rd = (torch.tensor(v).expand(draws, 3) for v in figure8(k * period))
        qs[k], qds[k], qcs[k], qcds[k], refs[k], rates[k] = q, qd, qc, qcd, r, rd
        if k == steps:
            break
        tau, qc, qcd, clamped = runtime.step_batch(q, qd, qc, qcd, r, rd)
        clamps += int(clamped.any(-1).sum())
        for _ in range(substeps):  # RK4 with the torque held
            k1q, k1v = qd, accel(q, qd, tau)
            k2q, k2v = qd + 0.5 * h * k1v, accel(q + 0.5 * h * k1q, qd + 0.5 * h * k1v, tau)
            k3q, k3v = qd + 0.5 * h * k2v, accel(q + 0.5 * h * k2q, qd + 0.5 * h * k2v, tau)
            k4q, k4v = qd + h * k3v, accel(q + h * k3q, qd + h * k3v, tau)
            q = q + h / 6 * (k1q + 2 * k2q + 2 * k3q + k4q)
            qd = qd + h / 6 * (k1v + 2 * k2v + 2 * k3v + k4v)
        if not (torch.isfinite(q).all() and torch.isfinite(qd).all()):
            raise FloatingPointError(f"the plant diverged at t = {k * period:.3f} s")
    return dict(t=np.arange(steps + 1) * period, q=qs, qd=qds, qc=qcs, qcd=qcds, r=refs, rd=rates, scale=scale,
                clamps=clamps, energy_kernel=energy)


@torch.no_grad()
def analyse(loop, sim: dict, controller=None) -> dict:
    """Tip and RCM errors [mm], the energy balance and the joints' distance to their limits of a
    simulation (``controller``: the one that ran, default the loop's)."""
    K, D = sim["q"].shape[:2]
    q = torch.from_numpy(sim["q"].reshape(K * D, -1))
    qd = torch.from_numpy(sim["qd"].reshape(K * D, -1))
    qc = torch.from_numpy(sim["qc"].reshape(K * D, -1))
    qcd = torch.from_numpy(sim["qcd"].reshape(K * D, -1))
    r, rd = torch.from_numpy(sim["r"].reshape(K * D, 3)), torch.from_numpy(sim["rd"].reshape(K * D, 3))
    nominal = loop.output_coordinates["tip_error"].b.nominal
    tip = link_pose(loop.robot, q, "tip")[1]
    c = controller or loop.controller
    s = mechanism_state(loop.robot, q, qd, c.structure, qc, qcd, r, rd, structure_origin=c.structure_origin,
                        structure_inertias=c.structure_inertias())
    rcm = loop.output_coordinates["rcm_error"].evaluate(s).z
    tip_err = (tip - nominal - r).norm(dim=-1).reshape(K, D) * 1e3
    rcm_err = rcm.norm(dim=-1).reshape(K, D) * 1e3
    scale = sim["scale"].repeat(K, 1)
    plant = sim["energy_kernel"](q, qd, scale)
    E = (plant[:, 0] + plant[:, 1] + c.storage(s)
         + kinetic_energy(c.structure, s.kin_c, s.qcd, inertias=s.inertias_c)).reshape(K, D)
    P = c.reference_power(s).reshape(K, D)
    supplied = torch.cat([torch.zeros(1, D), torch.cumsum(0.5 * (P[1:] + P[:-1]) * (sim["t"][1] - sim["t"][0]), 0)])
    excess = (E - E[0] - supplied)[1:].max().item()  # after the start (at t = 0 it is 0)
    lower, upper = loop.robot.lower.numpy(), loop.robot.upper.numpy()
    room = np.minimum(sim["q"] - lower, upper - sim["q"])  # (K, D, n): distance to the nearer limit, < 0 beyond it
    per_plant = room.min(axis=(0, 2))
    return dict(tip=tip_err.numpy(), rcm=rcm_err.numpy(), excess_energy=excess, supplied=float(supplied[-1].max()),
                max_dq=float(np.abs(sim["q"] - sim["q"][0]).max()), limit_room=float(per_plant.min()),
                outside=int((per_plant < 0).sum()), q_min=sim["q"].min(axis=(0, 1)), q_max=sim["q"].max(axis=(0, 1)))


def main(run: Path | None = DEFAULT_RUN, draws: int = 25, horizon: float = 10.0, quick: bool = False,
         out: Path | None = None, stops: bool = False) -> dict:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.common import save_figure

    torch.set_default_dtype(torch.float64)
    torch.set_num_threads(1)
    if quick:
        draws, horizon = 3, 0.5
    out = out or ROOT / "outputs" / "robustness"
    results = {}
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    for i, (name, pose) in enumerate(POSES.items()):
        loop = controller_at(pose, run)
        controller = with_end_stops(loop.controller) if stops else None
        sim = simulate(loop, draws, horizon, seed=i, controller=controller)
        res = analyse(loop, sim, controller)
        res["clamps"] = sim["clamps"]
        results[name] = res
        axes[0].plot(sim["t"], res["tip"].mean(1), label=f"RCM-{name}")
        axes[1].plot(sim["t"], res["rcm"].mean(1), label=f"RCM-{name}")
        print(f"pose {name}: tip {res['tip'].mean():.3f} ± {res['tip'].std():.3f} mm, RCM {res['rcm'].mean():.3f} ± "
              f"{res['rcm'].std():.3f} mm, energy excess {res['excess_energy']:.3e} J, max |Δq| {res['max_dq']:.3f} rad, "
              f"closest to a joint limit {res['limit_room']:+.3f} rad ({res['outside']} plants beyond one)",
              flush=True)
    axes[0].set_ylabel("tip error [mm]")
    axes[1].set_ylabel("RCM error [mm]")
    axes[1].set_xlabel("time [s]")
    axes[0].legend(fontsize="small", ncol=4)
    axes[0].set_title(f"Figure-8 reference, mean over {draws} perturbed plants per pose")
    save_figure(fig, out / ("robustness_end_stops.png" if stops else "robustness.png"))
    plt.close(fig)
    stop_text = (f" With virtual end stops on every joint ({END_STOPS['margin']} rad inside each limit, "
                 f"{END_STOPS['stiffness']} N·m/rad, {END_STOPS['damping']} N·m·s/rad at the limit)." if stops else "")
    lines = [f"Figure-8 reference for {horizon:g} s at four RCM poses, {draws} perturbed plants each (masses and "
             "inertias ×U[0.8, 1.2], viscous friction U[0, 0.5] N·m·s/rad, Coulomb friction U[0, 0.5] N·m, torques held "
             f"1 ms).{stop_text} Mean ± std over time and plants; paper: real robot (Table VI).", "",
             "| pose | RCM offset [cm] | RCM error [mm] | tip error [mm] | worst plant: RCM / tip mean [mm] | "
             "paper RCM [mm] | paper tip [mm] | max E(t)−E(0)−∫P_ref [J] | max abs(q − q0) [rad] | "
             "closest to a joint limit [rad] | plants beyond a limit | clamped steps |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for name, res in results.items():
        worst = int(np.argmax(res["tip"].mean(0)))
        p = PAPER[name]
        lines.append(f"| RCM-{name} | {', '.join(f'{100 * d:+.0f}' for d in POSES[name])} | {res['rcm'].mean():.3f} ± "
                     f"{res['rcm'].std():.3f} | {res['tip'].mean():.3f} ± {res['tip'].std():.3f} | "
                     f"{res['rcm'][:, worst].mean():.3f} / {res['tip'][:, worst].mean():.3f} | {p[0]} ± {p[1]} | "
                     f"{p[2]} ± {p[3]} | {res['excess_energy']:.2e} | {res['max_dq']:.2f} | {res['limit_room']:+.3f} | "
                     f"{res['outside']} | {res['clamps']} |")
    text = "\n".join(lines) + "\n"
    name = "robustness_end_stops" if stops else "robustness"
    write_atomic(out / f"{name}.md", text.encode())
    print(text)
    return results


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, default=DEFAULT_RUN)
    ap.add_argument("--draws", type=int, default=25)
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--end-stops", action="store_true", help="add virtual end stops on every joint (END_STOPS)")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    main(a.run, a.draws, a.horizon, a.quick, a.out, a.end_stops)
