"""The robots people have: every URDF of the example-robot-data collection that Pinocchio loads
(fixed base, ``pinocchio.buildModelFromUrdf``) either loads in torchvm, with M(q) and RNEA equal
to Pinocchio's to 1e-10 relative at random states, or is refused with a ``UrdfError`` that names
an undefined-dynamics reason and its opt-in (and then loads with the opt-in, equal to Pinocchio's).

The collection comes from the ``example-robot-data`` wheel (dev extra); without it these tests
skip. The summary (loaded / refused / warnings, each warning listed) is printed: ``pytest -rA``
or ``-s`` shows it. Last, a closed loop on the TIAGo arm (refused before its inertias warned
instead) runs on the fast path and equals the eager path.
"""

from __future__ import annotations

import re
import warnings
from importlib import metadata
from pathlib import Path

import pytest
import torch

import torchvm

pin = pytest.importorskip("pinocchio", reason="Pinocchio (dev extra 'pin') is the reference for these tests")

from pinocchio_ref import PinRef  # noqa: E402

RTOL = 1e-10
N_STATES = 3
#: What a refusal may say: the dynamics are undefined, and how to load the model anyway.
UNDEFINED = re.compile(r"(moves no mass|is not positive definite).*allow_singular=True")


def collection() -> tuple[str, list[Path]]:
    """The version of the installed example-robot-data and its URDF files (none if absent)."""
    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        return "", []
    files = [f for f in dist.files or () if f.suffix == ".urdf" and "example-robot-data/robots/" in f.as_posix()]
    return dist.version, sorted(Path(dist.locate_file(f)) for f in files)


VERSION, URDFS = collection()
needs_collection = pytest.mark.skipif(not URDFS, reason="example-robot-data (dev extra) is not installed")


def short(path: Path | str) -> str:
    """``robots/<description>/.../<file>`` of a collection path (inside messages too)."""
    return re.sub(r"\S*/example-robot-data/(robots/)", r"\1", str(path))


def relative_error(a: torch.Tensor, b) -> float:
    """‖a − b‖ / ‖b‖ (Frobenius), 0 when both vanish."""
    b = torch.as_tensor(b, dtype=torch.float64)
    scale = float(torch.linalg.norm(b))
    err = float(torch.linalg.norm(a - b))
    return err / scale if scale > 0 else err


def compare_with_pinocchio(model: torchvm.RigidBodyModel, path: Path, seed: int) -> tuple[float, float]:
    """The largest relative errors of M(q) and RNEA(q, q̇, q̈) against Pinocchio at N_STATES
    random states (coordinates mapped by joint name; continuous joints as angles)."""
    ref = PinRef(path, joint_order=model.joint_names)
    assert ref.n == model.nq, f"{short(path)}: Pinocchio has nv = {ref.n}, torchvm nq = {model.nq}"
    gen = torch.Generator().manual_seed(seed)
    q, qd, qdd = (torch.randn(N_STATES, model.nq, generator=gen, dtype=torch.float64) for _ in range(3))
    M, tau = torchvm.crba(model, q), torchvm.rnea(model, q, qd, qdd)
    err_M = max(relative_error(M[s], ref.mass_matrix(q[s].numpy())) for s in range(N_STATES))
    err_tau = max(relative_error(tau[s], ref.rnea(q[s].numpy(), qd[s].numpy(), qdd[s].numpy())) for s in range(N_STATES))
    return err_M, err_tau


def load_recording_warnings(path: Path, **options) -> tuple[torchvm.RigidBodyModel, list[str]]:
    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        model = torchvm.load_robot(path, **options)
    others = [str(w.message) for w in record if not issubclass(w.category, torchvm.UrdfWarning)]
    assert not others, f"{short(path)}: warnings other than UrdfWarning: {others}"
    return model, [str(w.message) for w in record]


@needs_collection
def test_every_urdf_pinocchio_loads_loads_or_is_refused_for_undefined_dynamics():
    not_pinocchio, loaded, refused, failures, all_warnings = [], [], [], [], []
    worst = {"M": (0.0, ""), "rnea": (0.0, "")}
    for k, path in enumerate(URDFS):
        try:
            pin.buildModelFromUrdf(str(path))
        except Exception as exc:  # Pinocchio refuses it: out of scope
            not_pinocchio.append(f"{short(path)} ({type(exc).__name__})")
            continue
        options = {}
        try:
            model, found = load_recording_warnings(path)
            loaded.append(path)
        except torchvm.UrdfError as exc:
            if not UNDEFINED.search(str(exc)):
                failures.append(f"{short(path)}: refused without an undefined-dynamics reason: {short(exc)}")
                continue
            refused.append(f"{short(path)}: {short(exc)}")
            options = {"allow_singular": True}
            model, found = load_recording_warnings(path, **options)
        all_warnings += [short(w) for w in found]
        err_M, err_tau = compare_with_pinocchio(model, path, seed=k)
        for key, err in (("M", err_M), ("rnea", err_tau)):
            worst[key] = max(worst[key], (err, short(path)))
            if not err <= RTOL:
                failures.append(f"{short(path)} {options or ''}: {key} relative error {err:.3g} > {RTOL:g}")

    inertia = sum("<inertia>" in w for w in all_warnings)
    lines = [
        f"example-robot-data {VERSION}: {len(URDFS)} URDFs, {len(URDFS) - len(not_pinocchio)} that Pinocchio loads "
        f"(it refuses {', '.join(not_pinocchio) or 'none'})",
        f"torchvm: {len(loaded)} load, {len(refused)} refused for undefined dynamics, {len(failures)} failures",
        f"largest relative error vs Pinocchio over {N_STATES} random states each: "
        f"M(q) {worst['M'][0]:.2g} ({worst['M'][1]}), RNEA {worst['rnea'][0]:.2g} ({worst['rnea'][1]})",
        f"warnings: {len(all_warnings)} ({inertia} inertias, {len(all_warnings) - inertia} visual) in "
        f"{len({w.split(':')[0] for w in all_warnings})} files",
        *(f"  refused: {r}" for r in refused),
        *(f"  warning: {w}" for w in all_warnings),
        *(f"  FAILED: {f}" for f in failures),
    ]
    print("\n".join(lines))
    assert not failures, "\n".join(lines)
    assert loaded, "nothing loaded"


# ------------------------------------------------------------------------------------------
# A closed loop on a newly accepted arm: fast path equals eager path


def tiago_closed_loop():
    """TIAGo (no hand, fixed base: wheels, torso lift, head, 7-DOF arm) with a saturating spring
    and a damper pulling the wrist (arm_7_link) towards a point 5 cm away, and a force channel
    at the wrist; its antenna links' inertias warn."""
    from torchvm.closed_loop import Channel, ClosedLoop, Output
    from torchvm.components import LinearDamper, TanhSpring
    from torchvm.controller import Controller
    from torchvm.coordinates import Difference, Reference, RobotPoint

    (path,) = [p for p in URDFS if p.name == "tiago_no_hand.urdf"]
    with pytest.warns(torchvm.UrdfWarning) as record:
        robot = torchvm.load_robot(path)
    warned = sorted(re.search(r"link '(\w+)' <inertia>", str(w.message)).group(1) for w in record)
    assert warned == ["base_antenna_left_link", "base_antenna_right_link"]
    q0 = torch.full((robot.nq,), 0.2)
    target = torchvm.point_position(robot, q0, "arm_7_link") + torch.tensor([0.05, 0.0, 0.02])
    pull = Difference(RobotPoint("arm_7_link"), Reference(target))
    controller = Controller(robot, {"spring": (pull, TanhSpring(200.0, 5.0)), "damper": (pull, LinearDamper(10.0))})
    return ClosedLoop(controller, q0, channels={"push": Channel("force", 2.0, at=RobotPoint("arm_7_link"))},
                      outputs={"error": Output(pull)})


@needs_collection
@pytest.mark.slow
def test_closed_loop_on_the_tiago_arm_fast_equals_eager(capsys):
    from test_fast import L2, assert_fast_equals_eager

    from torchvm import Integrator
    from torchvm.signals import sum_of_sines

    loop = tiago_closed_loop()
    sig = sum_of_sines(3, loop.n_w, loop.channels, {"push": (1.0, 8.0)}, generator=torch.Generator().manual_seed(0))
    costs, grads = assert_fast_equals_eager(loop, sig, L2, Integrator(dt=1e-3, horizon=0.02), wrt_signals=True)
    assert "fast path does not apply" not in capsys.readouterr().err  # it ran on the fast path
    assert bool((costs > 0).all()) and all(bool(g.abs().max() > 0) for g in grads)
