"""The tuned laparoscopy controller deployed on a Panda simulated by MuJoCo, at 1 kHz.

    python -m experiments.mujoco_deploy [--run RUN] [--horizon 10] [--quick] [--out DIR]

The plant is MuJoCo's own model of the bundled URDF (its importer, its dynamics), with the
instrument payload added to link8 and the joint damping, armature, friction and limits zeroed so
it models the same rigid bodies as torchvm. The controller is
:class:`torchvm.deploy.ControllerRuntime` built from the run folder (default: the committed
``laparoscopy_7`` run, else the nominal parameters): every millisecond it reads ``(q, q̇)`` from
MuJoCo and its torque is held (zero-order hold) over the next millisecond, integrated by MuJoCo's
RK4 in 0.25 ms steps. The tip follows the experiment's figure-8 reference
``r = [0.02 sin t, 0.01 sin 2t, 0]`` m around its start; the script plots tip and RCM errors beside
a torchvm rollout of the same closed loop (continuous control, RK4 at 0.25 ms).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]

from torchvm import Integrator, link_pose
from torchvm.deploy import ControllerRuntime, load_system
from torchvm.identify import LogRecorder
from torchvm.rigid import bundled_urdf
from torchvm.rollout import trajectory
from torchvm.signals import Sines
from torchvm.systems.laparoscopy import laparoscopy_system

DEFAULT_RUN = ROOT / "experiments" / "results" / "laparoscopy" / "runs" / "laparoscopy_7"
PAYLOAD = dict(mass=0.3, com=(0.1095, 0.0, 0.042), inertia=(0.01, 0.01, 0.01))


def figure8(t: float) -> tuple[np.ndarray, np.ndarray]:
    """The reference displacement ``[0.02 sin t, 0.01 sin 2t, 0]`` m and its rate."""
    return (np.array([0.02 * math.sin(t), 0.01 * math.sin(2 * t), 0.0]),
            np.array([0.02 * math.cos(t), 0.02 * math.cos(2 * t), 0.0]))


def figure8_signal(loop) -> Sines:
    """The figure-8 as the loop's raw reference input (r = W_r w)."""
    weight = float(getattr(loop, "_w_r")[0])
    a = torch.zeros(1, 2, loop.n_w)
    sl = loop.channels["r"]
    a[0, 0, sl.start] = 0.02 / weight
    a[0, 1, sl.start + 1] = 0.01 / weight
    f = torch.tensor([[1.0, 2.0]])
    return Sines(a, f, torch.zeros_like(f))


def mujoco_panda(timestep: float = 2.5e-4, gravity_compensation: bool = False):
    """MuJoCo's model of the bundled Panda URDF with the instrument payload on link8; no joint
    damping, armature, friction or limits; RK4 at ``timestep``. ``gravity_compensation``: the plant
    adds its own gravity compensation (MuJoCo's ``gravcomp`` on every body, from its own model), as
    a Franka does under libfranka."""
    import mujoco

    spec = mujoco.MjSpec.from_file(str(bundled_urdf("panda")))
    link8 = next(b for b in spec.bodies if b.name == "link8")
    payload = link8.add_body(name="instrument")
    payload.mass, payload.ipos, payload.inertia = PAYLOAD["mass"], list(PAYLOAD["com"]), list(PAYLOAD["inertia"])
    payload.explicitinertial = True
    for body in spec.bodies:  # set before compiling: MuJoCo counts the compensated bodies at compile time
        body.gravcomp = 1.0 if gravity_compensation else 0.0
    model = spec.compile()
    model.jnt_limited[:] = 0
    model.dof_damping[:] = 0.0
    model.dof_armature[:] = 0.0
    model.dof_frictionloss[:] = 0.0
    model.opt.timestep = timestep
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    return model


def run_mujoco(runtime, q0: np.ndarray, horizon: float, rate: float = 1000.0, torque_sign: float = 1.0,
               plant_gravity: bool = False, reference_step: tuple[float, np.ndarray] | None = None,
               record: bool = False, log: bool = False):
    """Times and joint positions of MuJoCo's Panda driven by ``runtime`` (anything with the
    runtime's ``reset(q, qd)`` and ``step(q, qd, r, ṙ)``: a :class:`ControllerRuntime` or an
    exported C step, :class:`torchvm.export.ExportedStep`), its torque held over each control
    period. ``plant_gravity``: the plant adds its own gravity compensation (a Franka);
    ``torque_sign = -1`` is a negative control; ``reference_step = (t, Δr)`` adds Δr to the
    reference from time t on. ``record``: also return the measured inputs of every period
    ``(q, q̇, r, ṙ)`` (steps, 2 n + 6) and the torques sent (steps, n). ``log``: also return the
    replay as a :class:`torchvm.identify.Log` (the torque sent, and as ``tau_measured`` the torque
    MuJoCo applied: the torque sent plus, with ``plant_gravity``, the plant's gravity compensation
    at the sampled state; ``gravity_by_robot`` = ``plant_gravity``), last."""
    import mujoco

    period = 1.0 / rate
    model = mujoco_panda(gravity_compensation=plant_gravity)
    substeps = round(period / model.opt.timestep)
    data = mujoco.MjData(model)
    data.qpos[:], data.qvel[:] = q0, 0.0
    mujoco.mj_forward(model, data)
    runtime.reset(q0, np.zeros_like(q0))
    steps = round(horizon * rate)
    ts, qs = np.arange(steps + 1) * period, np.empty((steps + 1, len(q0)))
    inputs, torques = np.empty((steps, 2 * len(q0) + 6)), np.empty((steps, len(q0)))
    recorder = LogRecorder(len(q0), period, plant_gravity, robot="panda", note="MuJoCo replay") if log else None
    for k in range(steps):
        qs[k] = data.qpos
        r, rd = figure8(k * period)
        if reference_step is not None and k * period >= reference_step[0]:
            r = r + np.asarray(reference_step[1])
        inputs[k] = np.concatenate([data.qpos, data.qvel, r, rd])
        tau = runtime.step(data.qpos, data.qvel, r, rd)
        torques[k] = tau
        data.qfrc_applied[:] = torque_sign * tau
        if recorder is not None:
            applied = torque_sign * np.asarray(tau) + (data.qfrc_gravcomp if plant_gravity else 0.0)
            recorder.append(data.qpos, data.qvel, tau, applied)
        for _ in range(substeps):
            mujoco.mj_step(model, data)
    qs[steps] = data.qpos
    out = (ts, qs, inputs, torques) if record else (ts, qs)
    return (*out, recorder.log()) if log else out


def torque_rates(torques: np.ndarray, rate: float = 1000.0, start: np.ndarray | None = None) -> np.ndarray:
    """``max_j |τ_j(k) − τ_j(k − 1)| · rate`` per period [N·m/s] (the first against ``start``, default zero)."""
    previous = np.vstack([np.zeros(torques.shape[1]) if start is None else start, torques[:-1]])
    return np.abs(torques - previous).max(axis=1) * rate


def run_torchvm(loop, horizon: float, dt: float = 2.5e-4, every: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Times and joint positions of the torchvm closed loop under the figure-8 (continuous control)."""
    ts, xs = trajectory(loop, figure8_signal(loop), Integrator(method="rk4", dt=dt, horizon=horizon), every=every)
    return ts.numpy(), xs[:, 0, : loop.n_r].numpy()


def errors(loop, qs: np.ndarray, ts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Tip error |x_tip − r_tip(t)| and RCM error (distance of the RCM from the axis) [m]."""
    q = torch.from_numpy(qs)
    tip = link_pose(loop.robot, q, "tip")[1].numpy()
    ref = loop.output_coordinates["tip_error"].b.nominal.reshape(-1, 3)[0].numpy()
    r = np.stack([figure8(t)[0] for t in ts])
    rcm_coord = loop.output_coordinates["rcm_error"]
    from torchvm.coordinates import mechanism_state

    e_rcm = rcm_coord.evaluate(mechanism_state(loop.robot, q, torch.zeros_like(q))).z.numpy()
    return np.linalg.norm(tip - ref - r, axis=-1), np.linalg.norm(e_rcm, axis=-1)


def load(run: Path | None, target="simulator"):
    """The closed loop and its runtime on ``target``: from ``run`` if it exists, else the nominal
    parameters."""
    if run is not None and (run / "tuned_params.json").exists():
        loop, _ = load_system(run, "laparoscopy")
        runtime = ControllerRuntime.from_run(run, target, max_energy=1.0)
        return loop, runtime, str(run)
    loop = laparoscopy_system()
    return loop, ControllerRuntime(loop.controller, target, qc0=loop.qc0), "nominal parameters"


def main(run: Path | None = DEFAULT_RUN, horizon: float = 10.0, quick: bool = False, out: Path | None = None) -> dict:
    import dataclasses

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from experiments.common import save_figure

    from torchvm.deploy import TARGETS

    torch.set_default_dtype(torch.float64)
    horizon = 1.0 if quick else horizon
    loop, runtime, label = load(run, "simulator")
    q0 = loop.q0.reshape(-1, 7)[0].numpy()
    t_mj, q_mj = run_mujoco(runtime, q0, horizon)
    franka = load(run, "franka")[1]
    _, q_fr = run_mujoco(franka, q0, horizon, plant_gravity=True)
    t_tv, q_tv = run_torchvm(loop, horizon)
    tip_mj, rcm_mj = errors(loop, q_mj, t_mj)
    tip_tv, rcm_tv = errors(loop, q_tv, t_tv)
    # the torque rate under a 1 cm step of the reference at 0.3 s, with and without the Franka's limit
    step = (0.3, np.array([0.01, 0.0, 0.0]))
    unlimited = load(run, dataclasses.replace(TARGETS["franka"], torque_rate_limit=None, name="franka without rate limit"))[1]
    rates = {}
    for name, rt in (("franka (1000 N·m/s)", franka), ("no rate limit", unlimited)):
        _, _, _, torques = run_mujoco(rt, q0, min(horizon, 1.0), plant_gravity=True, reference_step=step, record=True)
        rates[name] = torque_rates(torques)
    result = {"controller": label, "tip_mm": 1e3 * tip_mj, "rcm_mm": 1e3 * rcm_mj,
              "max_tip_difference_mm": 1e3 * float(np.abs(tip_mj - tip_tv).max()),
              "max_q_difference": float(np.abs(q_mj - q_tv).max()),
              "max_q_difference_franka": float(np.abs(q_fr - q_tv).max()), "clamp_events": runtime.clamp_events,
              "max_torque_rate": {k: float(v.max()) for k, v in rates.items()}}
    print(f"{label}: MuJoCo at 1 kHz vs torchvm: max |Δq| {result['max_q_difference']:.3e} rad (simulator target), "
          f"{result['max_q_difference_franka']:.3e} rad (franka target on a plant that adds its own gravity "
          f"compensation), max |Δ tip error| {result['max_tip_difference_mm']:.4f} mm; tip error mean "
          f"{result['tip_mm'].mean():.3f} mm, RCM error mean {result['rcm_mm'].mean():.4f} mm; torque clamped "
          f"{runtime.clamp_events} times; largest torque rate after a 1 cm reference step: "
          + ", ".join(f"{k} {v:.0f} N·m/s" for k, v in result["max_torque_rate"].items()))
    fig, axes = plt.subplots(3, 1, figsize=(7, 7.5))
    for ax, mj, tv, name in ((axes[0], tip_mj, tip_tv, "tip error"), (axes[1], rcm_mj, rcm_tv, "RCM error")):
        ax.plot(t_mj, 1e3 * mj, label="MuJoCo plant, runtime at 1 kHz")
        ax.plot(t_tv, 1e3 * tv, "--", label="torchvm closed loop")
        ax.set_ylabel(f"{name} [mm]")
    axes[0].legend(fontsize="small")
    axes[1].set_xlabel("time [s]")
    axes[0].set_title(f"Figure-8 reference, {label}")
    for name, r in rates.items():
        axes[2].semilogy(np.arange(len(r)) * 1e-3, np.maximum(r, 1e-3), label=name)
    axes[2].axhline(1000.0, color="k", lw=0.8, ls=":", label="libfranka's limit")
    axes[2].set_ylabel("max |dτ/dt| [N·m/s]")
    axes[2].set_xlabel("time [s] (1 cm reference step at 0.3 s; the plant adds its own gravity compensation)")
    axes[2].legend(fontsize="small")
    fig.tight_layout()
    save_figure(fig, (out or ROOT / "outputs" / "examples") / "mujoco_deploy.png")
    plt.close(fig)
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, default=DEFAULT_RUN)
    ap.add_argument("--horizon", type=float, default=10.0)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--out", type=Path, default=None)
    a = ap.parse_args()
    main(a.run, a.horizon, a.quick, a.out)
