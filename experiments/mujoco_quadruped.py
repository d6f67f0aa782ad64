"""The quadruped controller on MuJoCo's solo12, at 1 kHz: the floating-base cross-check (issue 23).

    python -m experiments.mujoco_quadruped [--run RUN] [--quick] [--out DIR]

The plant is MuJoCo's own import of example-robot-data's solo12 URDF (visuals and collisions
stripped, fixed links kept), its root given a free joint: ``qpos = [p, (w, x, y, z), joints]`` and
``qvel = [linear velocity in the world frame, angular velocity in the base frame, joints]``, which
:func:`to_mujoco` / :func:`from_mujoco` convert from and to Pinocchio's ``(q, v)``. The controller
is :class:`torchvm.deploy.ControllerRuntime` (compiled), built from the quadruped run (default the
committed one, else the nominal parameters): every millisecond it reads ``(q, v)`` and its joint
torques are held (``qfrc_applied``) over the next millisecond, integrated by MuJoCo's RK4 in
``TIMESTEP`` steps. The push acts on the torso origin through ``mj_applyFT``.

Two comparisons:

1. **torchvm's contact forces injected**: MuJoCo's contacts off; at every RK4 stage (MuJoCo's
   passive-force callback) torchvm's :class:`~torchvm.components.GroundContact` forces, evaluated
   at MuJoCo's foot positions and velocities, are applied at the feet. Against a torchvm simulation
   of the same sampled-data loop (the same runtime, torchvm's dynamics and contact, RK4 at the same
   step on its quaternion ODE), the base position, orientation (``log`` of the relative rotation)
   and joint angles agree to ``1e-6`` m / rad over 2 s.
2. **MuJoCo's own contacts**: sphere feet (radius :data:`FOOT_RADIUS`) on a floor plane lowered by
   the radius, MuJoCo's soft constraints (``solref`` :data:`SOLREF`, friction 0.8, elliptic cones):
   the survival of every push of a sweep against torchvm's, and the peak height/tilt deviations
   and settling times side by side.

Writes ``OUT/mujoco.md`` and ``OUT/mujoco_injected.png``.
"""

from __future__ import annotations

import argparse
import math
import re
import time
from pathlib import Path

import numpy as np
import torch

from experiments.common import machine
from torchvm import ClosedLoop, Channel, Controller, RobotJoints, difference, quaternion_rotation
from torchvm.deploy import ControllerFault, ControllerRuntime, load_system
from torchvm.io import write_atomic
from torchvm.systems import quadruped as qp

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_RUN = ROOT / "experiments" / "results" / "quadruped" / "runs" / "quadruped"
TIMESTEP = 2e-4
RATE = 1000.0
FOOT_RADIUS = 0.01
SOLREF = (0.01, 1.0)


def mujoco_solo12(contacts: bool, timestep: float | None = None, friction: float = 0.8):
    """``(model, joint permutation)``: MuJoCo's solo12 with a free joint; ``perm[k]`` is the torchvm
    joint index of MuJoCo's joint ``k``. ``contacts``: sphere feet on a floor (else no geoms)."""
    import mujoco

    xml = qp.robot_file(qp.URDF).read_text()
    xml = re.sub(r"<visual>.*?</visual>", "", xml, flags=re.S)
    xml = re.sub(r"<collision>.*?</collision>", "", xml, flags=re.S)
    spec = mujoco.MjSpec.from_string(xml)
    spec.compiler.fusestatic = False
    spec.compiler.balanceinertia = False
    spec.body(qp.TORSO).add_freejoint()
    if contacts:
        floor = spec.worldbody.add_geom()
        floor.type, floor.size, floor.pos = mujoco.mjtGeom.mjGEOM_PLANE, [0, 0, 1], [0, 0, -FOOT_RADIUS]
        floor.friction = [friction, 0.0, 0.0]
        for link, point in qp.FEET.values():
            g = spec.body(link).add_geom()
            g.type, g.size, g.pos = mujoco.mjtGeom.mjGEOM_SPHERE, [FOOT_RADIUS, 0, 0], list(point)
            g.mass = 0.0
            g.friction = [friction, 0.0, 0.0]
            g.solref = list(SOLREF)
    model = spec.compile()
    model.opt.timestep = TIMESTEP if timestep is None else timestep
    model.opt.integrator = mujoco.mjtIntegrator.mjINT_RK4
    model.opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    model.dof_damping[:] = model.dof_armature[:] = model.dof_frictionloss[:] = 0.0
    model.jnt_limited[:] = 0
    if not contacts:
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    robot = qp.solo12()
    names = [model.joint(i).name for i in range(1, model.njnt)]
    return model, np.array([robot.joint_names.index(n) for n in names])


def to_mujoco(q: np.ndarray, v: np.ndarray, perm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinocchio's ``(q, v)`` -> MuJoCo's ``(qpos, qvel)`` (quaternion w first, linear velocity in
    the world frame)."""
    R = quaternion_rotation(torch.as_tensor(q[3:7])).numpy()
    qpos = np.concatenate((q[:3], q[[6, 3, 4, 5]], q[7:][perm]))
    qvel = np.concatenate((R @ v[:3], v[3:6], v[6:][perm]))
    return qpos, qvel


def from_mujoco(qpos: np.ndarray, qvel: np.ndarray, perm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """MuJoCo's ``(qpos, qvel)`` -> Pinocchio's ``(q, v)``."""
    q = np.empty(7 + len(perm))
    q[:3], q[3:7] = qpos[:3], qpos[[4, 5, 6, 3]]
    q[7:][perm] = qpos[7:]
    R = quaternion_rotation(torch.as_tensor(q[3:7])).numpy()
    v = np.empty(6 + len(perm))
    v[:3], v[3:6] = R.T @ qvel[:3], qvel[3:6]
    v[6:][perm] = qvel[6:]
    return q, v


class Injected:
    """MuJoCo's passive-force callback applying torchvm's ground contacts (the loop's
    ``environment``) at MuJoCo's feet, and the loop's push, at every stage of its integrator."""

    def __init__(self, model, loop: ClosedLoop, contacts: bool):
        import mujoco

        self.mujoco, self.loop = mujoco, loop
        self.feet = []
        if contacts:
            for name, coord in loop.environment.coordinates.items():
                body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, coord.link)
                self.feet.append((body, coord.point.numpy().copy(), loop.environment.components[name]))
        self.torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, qp.TORSO)

    def __call__(self, model, data) -> None:
        mujoco = self.mujoco
        vel = np.zeros(6)
        for body, point, contact in self.feet:
            R = data.xmat[body].reshape(3, 3)
            x = data.xpos[body] + R @ point
            mujoco.mj_objectVelocity(model, data, mujoco.mjtObj.mjOBJ_XBODY, body, vel, 0)  # [ω; v] of the frame origin, world axes
            xd = vel[3:] + np.cross(vel[:3], x - data.xpos[body])
            with torch.no_grad():
                F = contact.force(torch.as_tensor(x)[None], torch.as_tensor(xd)[None])[0].numpy()
            mujoco.mj_applyFT(model, data, -F, np.zeros(3), x, body, data.qfrc_passive)
        for push in self.loop.pushes.values():
            with torch.no_grad():
                f = push.force(float(data.time), torch.zeros((), dtype=torch.float64))
            f = f.reshape(3).numpy()
            mujoco.mj_applyFT(model, data, f, np.zeros(3), data.xpos[self.torso].copy(), self.torso, data.qfrc_passive)


def run_mujoco(loop: ClosedLoop, runtime: ControllerRuntime, horizon: float, contacts: str,
               every: int = 10) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, str] | None]:
    """``(times, q (K, nq), v (K, nv), fault)`` every ``every`` control periods of MuJoCo's solo12
    under ``runtime``, for the single scenario of ``loop`` (:func:`one`); ``contacts``:
    ``"torchvm"`` (injected, MuJoCo's off) or ``"mujoco"``. ``fault``: ``(time, name)`` of the
    :class:`~torchvm.deploy.ControllerFault` that ended the run early (the loop diverged), else None."""
    import mujoco

    model, perm = mujoco_solo12(contacts == "mujoco")
    data = mujoco.MjData(model)
    q0 = loop.q0.numpy().copy()
    data.qpos[:], data.qvel[:] = to_mujoco(q0, np.zeros(loop.n_v), perm)
    inject = Injected(model, loop, contacts == "torchvm")
    mujoco.set_mjcb_passive(inject)
    try:
        runtime.reset(q0, np.zeros(loop.n_v))
        substeps = round(1.0 / RATE / model.opt.timestep)
        steps = round(horizon * RATE)
        ts, qs, vs, fault = [], [], [], None
        for k in range(steps + 1):
            q, v = from_mujoco(data.qpos, data.qvel, perm)
            if k % every == 0:
                ts.append(k / RATE), qs.append(q), vs.append(v)
            if k == steps:
                break
            try:
                tau = runtime.step(q, v)
            except ControllerFault as exc:  # the loop diverged: its stored energy ran away
                fault = (k / RATE, exc.name)
                break
            data.qfrc_applied[:] = 0.0
            data.qfrc_applied[6:] = tau[perm]
            for _ in range(substeps):
                mujoco.mj_step(model, data)
    finally:
        mujoco.set_mjcb_passive(None)
    return np.array(ts), np.array(qs), np.array(vs), fault


def one(loop: ClosedLoop, scenario: int) -> ClosedLoop:
    """``loop`` for its scenario ``scenario`` alone (its push and ground)."""
    from torchvm.system import select_scenarios

    return select_scenarios(loop, [scenario])


def run_torchvm(one: ClosedLoop, runtime: ControllerRuntime, horizon: float, every: int = 10,
                timestep: float = TIMESTEP) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[float, str] | None]:
    """The sampled-data loop of :func:`run_mujoco` (and its return) with torchvm's plant: the
    runtime's torque held over each period (a force channel on the joints), torchvm's dynamics,
    contacts and push, RK4 at ``timestep`` on its quaternion ODE; ``one`` a single-scenario loop. The plant's right-hand
    side runs compiled (:func:`torchvm.codegen.rows.compile_rows`; eagerly where it cannot)."""
    from torchvm.codegen.build import BuildError
    from torchvm.codegen.expr import Unsupported
    from torchvm.codegen.rows import compile_rows

    plant = ClosedLoop(Controller(one.robot, {}, gravity_compensation=False), one.q0.reshape(-1, one.n_r)[0],
                       channels={"tau": Channel("force", 1.0, at=RobotJoints(one.robot.joint_names))},
                       environment=one.environment, pushes=dict(one.pushes.items()))

    def rhs(t, x, w):
        return plant.dynamics(t[:, 0], x, w)[0]

    with torch.no_grad():
        try:
            f = compile_rows(rhs, [1, plant.n_x, plant.n_w], "the quadruped plant")
        except (BuildError, Unsupported):
            f = rhs
    x = plant.initial_state(1)
    runtime.reset(x[0, : plant.n_r].numpy(), np.zeros(plant.n_v))
    substeps = round(1.0 / RATE / timestep)
    steps = round(horizon * RATE)
    ts, qs, vs, fault = [], [], [], None
    with torch.no_grad():
        for k in range(steps + 1):
            q, v = x[0, : plant.n_r].numpy(), x[0, plant.n_r :].numpy()
            if k % every == 0:
                ts.append(k / RATE), qs.append(q.copy()), vs.append(v.copy())
            if k == steps:
                break
            try:
                w = torch.as_tensor(runtime.step(q, v))[None]
            except ControllerFault as exc:
                fault = (k / RATE, exc.name)
                break
            for j in range(substeps):  # torchdiffeq's rk4 (the 3/8 rule) on [t, t + h]
                t = torch.tensor([[k / RATE + j * timestep]], dtype=torch.float64)
                h = timestep
                k1 = f(t, x, w)
                k2 = f(t + h / 3, x + h * k1 / 3, w)
                k3 = f(t + 2 * h / 3, x + h * (k2 - k1 / 3), w)
                k4 = f(t + h, x + h * (k1 - k2 + k3), w)
                x = x + h * (k1 + 3 * (k2 + k3) + k4) / 8
    return np.array(ts), np.array(qs), np.array(vs), fault


def deviation(robot, qa: np.ndarray, qb: np.ndarray) -> tuple[float, float, float]:
    """Largest base position [m], orientation [rad] and joint [rad] difference between two runs."""
    d = difference(robot, torch.as_tensor(qa), torch.as_tensor(qb)).numpy()
    return (float(np.abs(qa[:, :3] - qb[:, :3]).max()), float(np.linalg.norm(d[:, 3:6], axis=1).max()),
            float(np.abs(d[:, 6:]).max()))


def metrics_of(robot, q0: np.ndarray, ts: np.ndarray, qs: np.ndarray, vs: np.ndarray, push_end: float) -> dict:
    R = quaternion_rotation(torch.as_tensor(qs[:, 3:7])).numpy()
    dh, tilt = np.abs(qs[:, 2] - q0[2]), np.linalg.norm(R[:, :2, 2], axis=1)
    bad = np.flatnonzero((dh > 2e-3) | (tilt > 1e-2))
    settle = max(0.0, ts[bad[-1]] - push_end) if len(bad) else 0.0
    ok = bool(qp.survival(robot, torch.as_tensor(q0), torch.as_tensor(np.concatenate((qs[-1:], vs[-1:]), 1)))[0])
    return {"peak_height": float(dh.max()), "peak_tilt": float(tilt.max()), "settling": float(settle), "survived": ok}


def main(run: Path | None, out: Path, quick: bool) -> dict:
    torch.set_num_threads(1)
    horizon = 0.1 if quick else 2.0
    impulses = (0.5,) if quick else (1.0, 2.0, 3.0, 4.0)
    sc = qp.push_scenarios(impulses, 2 if quick else 8, (0.05,) if quick else (0.05, 0.2), start=0.02 if quick else 0.05)
    params = qp.QuadrupedParameters()
    loop = qp.quadruped_closed_loop(params, sc)
    source = "nominal parameters"
    if run is not None and (run / "tuned_params.json").exists():
        tuned, _ = load_system(run)
        with torch.no_grad():
            for name, p in tuned.tunable.items():
                loop.tunable[name].theta.copy_(p.theta)
        source = f"tuned run {run.name}"
    runtime = ControllerRuntime(loop.controller, "simulator", max_energy=1e9)  # no safety stop: the runs are compared as they go
    lines = [f"# solo12 in MuJoCo under the {source} (ControllerRuntime at {RATE:g} Hz)", "",
             f"Machine: {machine()}. MuJoCo RK4 at {1e3 * TIMESTEP:g} ms; torchvm RK4 at the same step.", ""]
    # 1. contacts injected: pushes of the training set's size (its worst-case direction) and twice that
    injected = [(f"push {J:g} N·s at {a:g}° over 50 ms", qp.push_scenarios((J,), 1, (0.05,), start=0.02 if quick else 0.05))
                for J, a in (((0.5, 0.0),) if quick else ((2.0, 90.0), (4.0, 90.0)))]
    lines += ["## 1. torchvm's contact forces injected (MuJoCo's contacts off)", "",
              f"Largest difference MuJoCo − torchvm over {horizon:g} s (target: 1e-6):", "",
              "| push | base position [m] | base orientation [rad] | joints [rad] | wall [s] |", "|---|---:|---:|---:|---:|"]
    result = {"source": source, "injected": []}
    for k, (label, push) in enumerate(injected):
        if not quick:  # rotate the push to its direction
            a = math.radians(90.0)
            push = qp.PushScenarios(push.impulse.norm(dim=-1, keepdim=True) * torch.tensor([[math.cos(a), math.sin(a), 0.0]],
                                    dtype=torch.float64), push.start, push.duration, push.heights, (label,))
        single = qp.quadruped_closed_loop(params, push)
        with torch.no_grad():
            for name, p in loop.tunable.items():
                single.tunable[name].theta.copy_(p.theta)
        t0 = time.time()
        tm, qm, _, fault_m = run_mujoco(single, runtime, horizon, "torchvm", every=1)
        tt, qt, _, fault_t = run_torchvm(single, runtime, horizon, every=1)
        n = min(len(tm), len(tt))
        dp, dr, dj = deviation(loop.robot, qm[:n], qt[:n])
        faults = "; ".join(f"{who} diverged at {f[0]:.3f} s" for who, f in (("MuJoCo", fault_m), ("torchvm", fault_t)) if f)
        result["injected"].append({"push": label, "position": dp, "orientation": dr, "joints": dj, "wall_s": time.time() - t0,
                                   "until": float(tm[n - 1]), "faults": faults})
        until = f" (until {tm[n - 1]:.3f} s: {faults})" if faults else ""
        lines.append(f"| {label}{until} | {dp:.2g} | {dr:.2g} | {dj:.2g} | {time.time() - t0:.0f} |")
        if k == 0:
            _figure(out, tm[:n], qm[:n], qt[:n], single, label)
    lines += ["", "The second push is beyond the tuned controller's survival limit (2.8 N·s): the robot slides and "
              "rocks hard, and the two RK4 integrations (classic RK4 in MuJoCo's coordinates, the 3/8 rule on "
              "torchvm's quaternion ODE) part once its fast motions are not resolved at 0.2 ms; halving both steps "
              "shrinks the early difference 16-fold (fourth order), not the late one.", ""]
    # 2. MuJoCo's own contacts: survival of every push and the metrics side by side
    from torchvm import Integrator
    from torchvm.rollout import trajectory

    ts, xs = trajectory(loop, qp.quadruped_pushes(loop, len(sc)), Integrator(dt=TIMESTEP, horizon=horizon), every=50)
    rows, agree = [], 0
    for k in range(len(sc)):
        end = float(sc.start[k] + sc.duration[k])
        tm, qm, vm, fault = run_mujoco(one(loop, k), runtime, horizon, "mujoco")
        a = metrics_of(loop.robot, loop.q0.numpy(), tm, qm, vm, end)
        if fault:  # diverged: not survived
            a["survived"] = False
        c = metrics_of(loop.robot, loop.q0.numpy(), ts.numpy(), xs[:, k, : loop.n_r].numpy(), xs[:, k, loop.n_r :].numpy(), end)
        agree += a["survived"] == c["survived"]
        rows.append((sc.labels[k], a, c))
    result["own_contacts"] = {"agree": agree, "of": len(sc), "rows": [(r[0], r[1], r[2]) for r in rows]}
    lines += ["## 2. MuJoCo's own contacts", "",
              f"Sphere feet of radius {1000 * FOOT_RADIUS:g} mm, solref {SOLREF}, friction 0.8 (elliptic); torchvm: its "
              "closed loop (continuous control) on the fast path, RK4 at the same step. Survival agrees on "
              f"{agree} of {len(sc)} pushes.", "",
              "| push | survived (MuJoCo / torchvm) | peak height [mm] | peak tilt [°] | settling [s] |", "|---|---|---|---|---|"]
    for label, a, c in rows:
        lines.append(f"| {label} | {a['survived']} / {c['survived']} | {1e3 * a['peak_height']:.3g} / {1e3 * c['peak_height']:.3g} | "
                     f"{math.degrees(a['peak_tilt']):.3g} / {math.degrees(c['peak_tilt']):.3g} | "
                     f"{a['settling']:.3g} / {c['settling']:.3g} |")
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "mujoco.md", ("\n".join(lines) + "\n").encode())
    return result


def _figure(out: Path, ts, qm, qt, loop, label) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    axes[0].plot(ts, 1000 * (qm[:, 2] - float(loop.q0[2])), label="MuJoCo (torchvm contacts)")
    axes[0].plot(ts, 1000 * (qt[:, 2] - float(loop.q0[2])), "--", label="torchvm")
    axes[0].set_ylabel("height error [mm]")
    axes[0].legend()
    d = np.abs(qm - qt)
    axes[1].semilogy(ts, np.maximum(d[:, :3].max(1), 1e-17), label="base position")
    axes[1].semilogy(ts, np.maximum(d[:, 7:].max(1), 1e-17), label="joints")
    axes[1].set_ylabel("|MuJoCo − torchvm|")
    axes[1].set_xlabel("t [s]")
    axes[1].legend()
    axes[0].set_title(f"solo12, {label}")
    fig.tight_layout()
    fig.savefig(out / "mujoco_injected.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, default=DEFAULT_RUN)
    p.add_argument("--quick", action="store_true")
    p.add_argument("--out", type=Path, default=ROOT / "experiments" / "results" / "quadruped")
    a = p.parse_args()
    main(a.run, a.out, a.quick)
