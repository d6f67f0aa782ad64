"""Floating-base dynamics against Pinocchio's free flyer (``buildModelFromUrdf(path,
JointModelFreeFlyer())``), float64.

Robots: example-robot-data's solo12, anymal_c, go2, bolt and talos_reduced (skipped without the
collection) and random URDF trees (continuous joints as angles; Pinocchio's (cos, sin)). At random
states with normalised quaternions, RNEA (with and without external wrenches), the symmetrised
CRBA and forward dynamics (ABA) agree to 1e-10 relative, ``integrate`` and ``difference`` to 1e-12,
and the energies, frame poses and frame Jacobians to 1e-10. ``q`` and ``v`` are Pinocchio's vectors
entry for entry (same joint order), so no permutation is involved.
"""

from __future__ import annotations

import math
from importlib import metadata
from pathlib import Path

import numpy as np
import pytest
import torch

import torchvm
from torchvm import (
    crba,
    difference,
    forward_dynamics,
    forward_kinematics,
    gravity_torque,
    integrate,
    kinetic_energy,
    link_pose,
    load_robot,
    point_jacobian,
    potential_energy,
    rnea,
)

pin = pytest.importorskip("pinocchio", reason="Pinocchio (dev extra) is the reference for these tests")

from urdf_factory import write_random_urdf  # noqa: E402

RTOL = 1e-10
N_STATES = 3
ROBOTS = {  # name: path inside example-robot-data's robots folder
    "solo12": "solo_description/robots/solo12.urdf",
    "anymal_c": "anymal_c_simple_description/urdf/anymal.urdf",
    "go2": "go2_description/urdf/go2.urdf",
    "bolt": "bolt_description/robots/bolt.urdf",
    "talos_reduced": "talos_data/robots/talos_reduced.urdf",
}


def robots_folder() -> Path | None:
    """example-robot-data's ``robots`` folder, or ``None`` without the collection."""
    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        return None
    for f in dist.files or ():
        if f.as_posix().endswith("example-robot-data/robots/solo_description/robots/solo12.urdf"):
            return Path(dist.locate_file(f)).parents[2]
    return None


ROBOTS_DIR = robots_folder()


def relative(a, b) -> float:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    assert a.shape == b.shape, (a.shape, b.shape)
    return float(np.linalg.norm(a - b) / max(1.0, np.linalg.norm(b)))


class FreeFlyer:
    """A floating torchvm model, Pinocchio's free-flyer model of the same file, random states."""

    def __init__(self, path: Path, seed: int):
        self.path = path
        self.model = load_robot(path, floating_base=True)
        self.pin = pin.buildModelFromUrdf(str(path), pin.JointModelFreeFlyer())
        self.data = self.pin.createData()
        assert [self.pin.names[i] for i in range(2, self.pin.njoints)] == self.model.joint_names
        assert self.pin.nv == self.model.nv
        rng = np.random.default_rng(seed)
        n = self.model.nv
        quat = rng.normal(size=(N_STATES, 4))
        quat /= np.linalg.norm(quat, axis=1, keepdims=True)
        self.q = torch.tensor(np.concatenate((rng.normal(size=(N_STATES, 3)), quat, rng.normal(size=(N_STATES, n - 6))), 1))
        self.v, self.a = (torch.tensor(rng.normal(size=(N_STATES, n))) for _ in range(2))
        self.tau = torch.tensor(5.0 * rng.normal(size=(N_STATES, n)))
        self.f_ext = torch.tensor(rng.normal(size=(N_STATES, self.model.nj + 1, 6)))
        self.continuous = [6 + k for k, t in enumerate(self.model.joint_types) if t == "continuous"]

    def pin_q(self, q: torch.Tensor) -> np.ndarray:
        """torchvm q (joint angles) -> Pinocchio q (continuous joints as (cos, sin))."""
        q = q.detach().numpy()
        out = np.empty(self.pin.nq)
        out[:7] = q[:7]
        for j in range(2, self.pin.njoints):
            jm = self.pin.joints[j]
            x = q[jm.idx_v + 1]
            if jm.nq == 1:
                out[jm.idx_q] = x
            else:
                out[jm.idx_q : jm.idx_q + 2] = (math.cos(x), math.sin(x))
        return out

    def pin_fext(self, q: np.ndarray, f_ext: torch.Tensor) -> list:
        """World-axes wrenches about each body's origin -> Pinocchio's local joint forces."""
        pin.forwardKinematics(self.pin, self.data, q)
        forces = pin.StdVec_Force()
        forces.append(pin.Force.Zero())
        for j in range(1, self.pin.njoints):
            rot = self.data.oMi[j].rotation
            f = f_ext[j - 1].numpy()
            forces.append(pin.Force(rot.T @ f[:3], rot.T @ f[3:]))
        return forces


def _cases():
    cases = [pytest.param(("tree", s), id=f"tree{s}") for s in range(3)]
    for name in ROBOTS:
        cases.append(pytest.param(("robot", name), id=name,
                                  marks=pytest.mark.skipif(ROBOTS_DIR is None, reason="example-robot-data is not installed")))
    return cases


@pytest.fixture(scope="module", params=_cases())
def case(request, tmp_path_factory) -> FreeFlyer:
    kind, name = request.param
    if kind == "tree":
        return FreeFlyer(write_random_urdf(tmp_path_factory.mktemp(f"tree{name}"), name, n_links=9), seed=name)
    return FreeFlyer(ROBOTS_DIR / ROBOTS[name], seed=len(name))


def test_sizes_and_neutral(case):
    m = case.model
    assert m.floating and m.nq == m.nj + 7 and m.nv == m.nj + 6
    assert relative(torchvm.neutral(m)[7:], np.zeros(m.nj)) == 0.0
    assert torchvm.neutral(m)[:7].tolist() == [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]


def test_dynamics_equal_pinocchio(case):
    m, pm, pd = case.model, case.pin, case.data
    tau = rnea(m, case.q, case.v, case.a)
    tau_f = rnea(m, case.q, case.v, case.a, f_ext=case.f_ext)
    M = crba(m, case.q)
    acc = forward_dynamics(m, case.q, case.v, case.tau)
    acc_f = forward_dynamics(m, case.q, case.v, case.tau, f_ext=case.f_ext)
    g = gravity_torque(m, case.q)
    for s in range(N_STATES):
        q, v, a, t = case.pin_q(case.q[s]), case.v[s].numpy(), case.a[s].numpy(), case.tau[s].numpy()
        fext = case.pin_fext(q, case.f_ext[s])
        Mp = pin.crba(pm, pd, q)
        Mp = np.triu(Mp) + np.triu(Mp, 1).T
        errors = {
            "rnea": relative(tau[s], pin.rnea(pm, pd, q, v, a)),
            "rnea f_ext": relative(tau_f[s], pin.rnea(pm, pd, q, v, a, fext)),
            "crba": relative(M[s], Mp),
            "aba": relative(acc[s], pin.aba(pm, pd, q, v, t)),
            "aba f_ext": relative(acc_f[s], pin.aba(pm, pd, q, v, t, fext)),
            "gravity": relative(g[s], pin.computeGeneralizedGravity(pm, pd, q)),
            "kinetic energy": relative(kinetic_energy(m, case.q[s], case.v[s]), pin.computeKineticEnergy(pm, pd, q, v)),
            "potential energy": relative(potential_energy(m, case.q[s]), pin.computePotentialEnergy(pm, pd, q)),
        }
        bad = {k: e for k, e in errors.items() if not e <= RTOL}
        assert not bad, f"{case.path.name} state {s}: relative errors above {RTOL:g}: {bad}"
    assert torch.allclose(M, M.transpose(-1, -2), rtol=0, atol=0)


def test_integrate_and_difference_equal_pinocchio(case):
    m, pm = case.model, case.pin
    q1 = integrate(m, case.q, case.v)
    back = difference(m, case.q, q1)
    for s in range(N_STATES):
        q, v = case.pin_q(case.q[s]), case.v[s].numpy()
        expect = pin.integrate(pm, q, v)
        got = case.pin_q(q1[s])
        assert np.abs(got - expect).max() <= 1e-12, f"{case.path.name} integrate state {s}: {np.abs(got - expect).max():.3g}"
        other = case.pin_q(case.q[(s + 1) % N_STATES])
        d = difference(m, case.q[s], case.q[(s + 1) % N_STATES]).numpy() - pin.difference(pm, q, other)
        d[case.continuous] = (d[case.continuous] + math.pi) % (2 * math.pi) - math.pi  # Pinocchio wraps their angles
        assert np.abs(d).max() <= 1e-12
    # q ⊕ v ⊖ q = v for rotations below π
    small = case.v.clone()
    small[:, 3:6] *= 2.5 / small[:, 3:6].norm(dim=-1, keepdim=True)
    assert torch.allclose(difference(m, case.q, integrate(m, case.q, small)), small, rtol=0, atol=1e-12)
    assert torch.allclose(q1[:, 3:7].norm(dim=-1), torch.ones(N_STATES), rtol=0, atol=1e-15)


def test_kinematics_equal_pinocchio(case):
    m, pm, pd = case.model, case.pin, case.data
    T = forward_kinematics(m, case.q)
    rng = np.random.default_rng(5)
    for s in range(N_STATES):
        q = case.pin_q(case.q[s])
        pin.framesForwardKinematics(pm, pd, q)
        for k, link in enumerate(m.link_names):
            fid = pm.getFrameId(link, pin.BODY)
            assert relative(T[s, k], pd.oMf[fid].homogeneous) <= RTOL, f"{case.path.name}: pose of {link}"
        for link in (m.link_names[0], m.link_names[-1], m.body_names[len(m.body_names) // 2]):
            fid = pm.getFrameId(link, pin.BODY)
            point = torch.tensor(rng.normal(size=3) * 0.2)
            R, p = link_pose(m, case.q[s], link)
            assert relative(R, pd.oMf[fid].rotation) <= RTOL and relative(p, pd.oMf[fid].translation) <= RTOL
            J = pin.computeFrameJacobian(pm, pd, q, fid, pin.LOCAL_WORLD_ALIGNED).copy()
            r = pd.oMf[fid].rotation @ point.numpy()
            J[:3] -= np.cross(r[:, None], J[3:], axis=0)  # v_point = v_origin + ω × r
            assert relative(point_jacobian(m, case.q[s], link, point), J) <= RTOL, f"{case.path.name}: J of {link}"


def test_normalises_the_quaternion(case):
    """Any non-zero quaternion is read as its unit quaternion (the dynamics never see a scaled
    rotation)."""
    q = case.q.clone()
    q[:, 3:7] *= 3.7
    assert relative(crba(case.model, q), crba(case.model, case.q)) <= 1e-14
    assert relative(forward_dynamics(case.model, q, case.v, case.tau),
                    forward_dynamics(case.model, case.q, case.v, case.tau)) <= 1e-12


# ------------------------------------------------------------------------------------------ batches
@pytest.fixture(scope="module")
def tree(tmp_path_factory) -> FreeFlyer:
    return FreeFlyer(write_random_urdf(tmp_path_factory.mktemp("fb"), 11, n_links=6), seed=11)


def test_batches_match_per_state(tree):
    """Broadcast batch shapes and the large-batch paths (blocked kinematics, unrolled Cholesky)
    give the per-state values."""
    m = tree.model
    rng = np.random.default_rng(0)
    B = 2100  # past the kinematics block (2048) and the unrolled-Cholesky threshold (32)
    quat = rng.normal(size=(B, 4))
    q = torch.tensor(np.concatenate((rng.normal(size=(B, 3)), quat / np.linalg.norm(quat, axis=1, keepdims=True),
                                     rng.normal(size=(B, m.nj))), 1))
    v, tau = (torch.tensor(rng.normal(size=(B, m.nv))) for _ in range(2))
    acc = forward_dynamics(m, q, v, tau)
    for s in (0, 1500, B - 1):
        assert relative(acc[s], forward_dynamics(m, q[s], v[s], tau[s])) <= 1e-12
    q2 = q[:6].reshape(2, 3, m.nq)
    assert crba(m, q2).shape == (2, 3, m.nv, m.nv)
    assert rnea(m, q2, v[:1], tau[:1]).shape == (2, 3, m.nv)
    assert point_jacobian(m, q2, m.link_names[-1]).shape == (2, 3, 6, m.nv)


def test_armature_on_the_joints_equals_pinocchio(tree):
    """``forward_dynamics(armature=)`` (one entry per moving joint) as ``pinocchio.aba`` with
    ``model.armature = [0 (base), armature]``; a wrong shape is named."""
    m = tree.model
    armature = torch.linspace(0.1, 0.5, m.nj, dtype=torch.float64)
    pin_model = tree.pin.copy()
    pin_model.armature = np.concatenate((np.zeros(6), armature.numpy()))
    data = pin_model.createData()
    acc = forward_dynamics(m, tree.q, tree.v, tree.tau, armature=armature)
    for s in range(3):
        ref = pin.aba(pin_model, data, tree.pin_q(tree.q[s]), tree.v[s].numpy(), tree.tau[s].numpy())
        assert relative(acc[s], torch.tensor(ref)) <= 1e-10
    with pytest.raises(ValueError, match=r"armature must have shape \(%d,\)" % m.nj):
        forward_dynamics(m, tree.q, tree.v, tree.tau, armature=torch.zeros(m.nv))


def test_gradients_by_gradcheck(tree):
    m = tree.model
    q, v, tau = tree.q[:1].clone(), tree.v[:1].clone(), tree.tau[:1].clone()

    def fd(q, v, tau):
        return forward_dynamics(m, q, v, tau)

    def lie(q, v):
        return integrate(m, q, v), difference(m, q, integrate(m, q, v))

    args = tuple(x.requires_grad_(True) for x in (q, v, tau))
    assert torch.autograd.gradcheck(fd, args)
    assert torch.autograd.gradcheck(lie, args[:2])
    # the small-angle series at exactly zero rotation
    v0 = v.detach().clone()
    v0[:, 3:6] = 0.0
    assert torch.autograd.gradcheck(lie, (q.detach().clone().requires_grad_(True), v0.requires_grad_(True)))


# ------------------------------------------------------------------------------------------ errors
def test_floating_model_where_a_fixed_base_is_required(tree):
    from torchvm.rigid.compiled import CompiledDynamics

    m = tree.model
    with pytest.raises(ValueError, match="floating base"):
        torchvm.body_kinematics(m, tree.q, origin=torch.zeros(3))
    with pytest.raises(ValueError, match="floating base"):
        CompiledDynamics(m)
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., %d\).*quaternion" % m.nq):
        crba(m, tree.q[:, 1:])
    with pytest.raises(ValueError, match=r"qd must have shape \(\.\.\., %d\)" % m.nv):
        rnea(m, tree.q, tree.q, tree.a)
