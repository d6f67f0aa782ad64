"""torchvm rigid-body dynamics vs Pinocchio (float64) on the bundled Panda and random URDF trees.

Every quantity must agree to ``‖a − b‖ ≤ 1e-9 · max(1, ‖b‖)`` (b = Pinocchio). Pinocchio is
driven through ``tests/pinocchio_ref.py`` in torchvm's joint order (``model.joint_names``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
import yourdfpy

pytest.importorskip("pinocchio", reason="Pinocchio (dev extra 'pin') is the reference for these tests")

from pinocchio_ref import PinRef  # noqa: E402
from urdf_factory import random_urdf, write_random_urdf  # noqa: E402
from torchvm import (  # noqa: E402
    crba,
    forward_dynamics,
    forward_kinematics,
    kinetic_energy,
    load_robot,
    point_jacobian,
    potential_energy,
    rnea,
)

PANDA_URDF = Path(__file__).resolve().parents[1] / "torchvm" / "rigid" / "data" / "panda.urdf"
TREE_SEEDS = [0, 1, 2, 3, 4, 5]
CASES = ["panda"] + [f"tree{s}" for s in TREE_SEEDS]
N_STATES = 4
RTOL = 1e-9


def assert_close(a: torch.Tensor | float, b: torch.Tensor | np.ndarray | float, what: str) -> None:
    """‖a − b‖ ≤ 1e-9 · max(1, ‖b‖) (Frobenius/2-norm over all entries)."""
    a = torch.as_tensor(a, dtype=torch.float64)
    b = torch.as_tensor(b, dtype=torch.float64)
    assert a.shape == b.shape, f"{what}: shape {tuple(a.shape)} != {tuple(b.shape)}"
    err = torch.linalg.norm(a - b).item()
    scale = max(1.0, torch.linalg.norm(b).item())
    assert err <= RTOL * scale, f"{what}: ‖torchvm − pinocchio‖ = {err:.3e} > {RTOL:g}·{scale:.3e}\n{a}\nvs\n{b}"


class Case:
    """A torchvm model, its Pinocchio reference (same joint order) and random float64 states."""

    def __init__(self, name: str, urdf: Path, source: str | Path) -> None:
        self.name = name
        self.urdf = urdf
        self.model = load_robot(source)
        self.ref = PinRef(urdf, joint_order=self.model.joint_names)
        self.n = self.model.nq
        gen = torch.Generator().manual_seed(1234 + len(name))
        shape = (N_STATES, self.n)
        self.q = torch.randn(shape, generator=gen, dtype=torch.float64)
        self.qd = torch.randn(shape, generator=gen, dtype=torch.float64)
        self.qdd = torch.randn(shape, generator=gen, dtype=torch.float64)
        self.tau = 5.0 * torch.randn(shape, generator=gen, dtype=torch.float64)
        self.f_ext = torch.randn((N_STATES, self.n, 6), generator=gen, dtype=torch.float64)

    def to_np(self, x: torch.Tensor) -> np.ndarray:
        """Detached float64 numpy view of a tensor."""
        return x.detach().numpy()


@pytest.fixture(scope="module", params=CASES)
def case(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Case:
    torch.manual_seed(0)
    name = request.param
    if name == "panda":
        return Case(name, PANDA_URDF, "panda")
    seed = int(name.removeprefix("tree"))
    path = write_random_urdf(tmp_path_factory.mktemp(name), seed, n_links=9)
    return Case(name, path, path)


# ------------------------------------------------------------------------------------- model
def test_names_match_urdf(case: Case) -> None:
    urdf = yourdfpy.URDF.load(str(case.urdf), load_meshes=False, build_scene_graph=False)
    moving = {j.name: j for j in urdf.robot.joints if j.type != "fixed"}
    assert sorted(case.model.joint_names) == sorted(moving)
    assert sorted(case.model.link_names) == sorted(link.name for link in urdf.robot.links)
    assert case.model.body_names == [moving[j].child for j in case.model.joint_names]
    assert sorted(case.ref.link_names) == sorted(case.model.link_names)


# ------------------------------------------------------------------------------------- kinematics
def test_forward_kinematics_all_links(case: Case) -> None:
    T = forward_kinematics(case.model, case.q)
    assert T.shape == (N_STATES, len(case.model.link_names), 4, 4)
    for s in range(N_STATES):
        for k, link in enumerate(case.model.link_names):
            assert_close(T[s, k], case.ref.frame_pose(case.to_np(case.q[s]), link), f"{case.name} pose of {link} (state {s})")


def test_point_jacobian_random_points(case: Case) -> None:
    gen = torch.Generator().manual_seed(7)
    links = case.model.link_names
    for s in range(N_STATES):
        q = case.q[s]
        for _ in range(3):
            link = links[int(torch.randint(len(links), (1,), generator=gen))]
            point = 0.3 * torch.randn(3, generator=gen, dtype=torch.float64)
            J = point_jacobian(case.model, q, link, point)
            assert J.shape == (6, case.n)
            assert_close(J, case.ref.point_jacobian(case.to_np(q), link, case.to_np(point)), f"{case.name} J({link}, {point.tolist()})")
        for link in links:  # default point = link origin, every link
            J0 = point_jacobian(case.model, q, link)
            assert_close(J0, case.ref.point_jacobian(case.to_np(q), link), f"{case.name} J({link}, origin)")


def test_point_jacobian_batched_points(case: Case) -> None:
    link = case.model.body_names[-1]
    points = 0.2 * torch.randn((N_STATES, 3), dtype=torch.float64, generator=torch.Generator().manual_seed(3))
    J = point_jacobian(case.model, case.q, link, points)
    assert J.shape == (N_STATES, 6, case.n)
    for s in range(N_STATES):
        assert_close(J[s], case.ref.point_jacobian(case.to_np(case.q[s]), link, case.to_np(points[s])), f"{case.name} batched J state {s}")


# ------------------------------------------------------------------------------------- dynamics
def test_mass_matrix(case: Case) -> None:
    M = crba(case.model, case.q)
    assert M.shape == (N_STATES, case.n, case.n)
    for s in range(N_STATES):
        assert_close(M[s], case.ref.mass_matrix(case.to_np(case.q[s])), f"{case.name} M(q) state {s}")


def test_rnea(case: Case) -> None:
    tau = rnea(case.model, case.q, case.qd, case.qdd)
    assert tau.shape == (N_STATES, case.n)
    for s in range(N_STATES):
        ref = case.ref.rnea(case.to_np(case.q[s]), case.to_np(case.qd[s]), case.to_np(case.qdd[s]))
        assert_close(tau[s], ref, f"{case.name} rnea state {s}")


def test_rnea_f_ext(case: Case) -> None:
    tau = rnea(case.model, case.q, case.qd, case.qdd, f_ext=case.f_ext)
    for s in range(N_STATES):
        ref = case.ref.rnea(case.to_np(case.q[s]), case.to_np(case.qd[s]), case.to_np(case.qdd[s]), fext=case.to_np(case.f_ext[s]))
        assert_close(tau[s], ref, f"{case.name} rnea with f_ext state {s}")


def test_rnea_custom_gravity(case: Case) -> None:
    g = torch.tensor([1.3, -2.1, -7.7], dtype=torch.float64)
    tau = rnea(case.model, case.q, case.qd, case.qdd, gravity=g)
    ref = PinRef(case.urdf, joint_order=case.model.joint_names, gravity=g.numpy())
    for s in range(N_STATES):
        expect = ref.rnea(case.to_np(case.q[s]), case.to_np(case.qd[s]), case.to_np(case.qdd[s]))
        assert_close(tau[s], expect, f"{case.name} rnea gravity {g.tolist()} state {s}")


def test_forward_dynamics(case: Case) -> None:
    qdd = forward_dynamics(case.model, case.q, case.qd, case.tau)
    assert qdd.shape == (N_STATES, case.n)
    for s in range(N_STATES):
        ref = case.ref.aba(case.to_np(case.q[s]), case.to_np(case.qd[s]), case.to_np(case.tau[s]))
        assert_close(qdd[s], ref, f"{case.name} forward dynamics state {s}")


def test_forward_dynamics_f_ext(case: Case) -> None:
    qdd = forward_dynamics(case.model, case.q, case.qd, case.tau, f_ext=case.f_ext)
    for s in range(N_STATES):
        ref = case.ref.aba(case.to_np(case.q[s]), case.to_np(case.qd[s]), case.to_np(case.tau[s]), fext=case.to_np(case.f_ext[s]))
        assert_close(qdd[s], ref, f"{case.name} forward dynamics with f_ext state {s}")


def test_energies(case: Case) -> None:
    ke = kinetic_energy(case.model, case.q, case.qd)
    pe = potential_energy(case.model, case.q)
    assert ke.shape == (N_STATES,) and pe.shape == (N_STATES,)
    for s in range(N_STATES):
        q, qd = case.to_np(case.q[s]), case.to_np(case.qd[s])
        assert_close(ke[s], case.ref.kinetic_energy(q, qd), f"{case.name} kinetic energy state {s}")
        # torchvm ignores the root and links fixed to it (constant term), as Pinocchio does.
        assert_close(pe[s], case.ref.potential_energy(q), f"{case.name} potential energy state {s}")


# ------------------------------------------------------------------------------------- batching
def test_batch_shapes_match_per_sample(case: Case) -> None:
    gen = torch.Generator().manual_seed(11)
    n, L = case.n, len(case.model.link_names)
    q, qd, qdd = (torch.randn((2, 3, n), generator=gen, dtype=torch.float64) for _ in range(3))
    f_ext = torch.randn((2, 3, n, 6), generator=gen, dtype=torch.float64)
    link = case.model.link_names[-1]
    point = torch.randn(3, generator=gen, dtype=torch.float64)
    out = {
        "crba": crba(case.model, q),
        "rnea": rnea(case.model, q, qd, qdd, f_ext=f_ext),
        "fd": forward_dynamics(case.model, q, qd, qdd, f_ext=f_ext),
        "fk": forward_kinematics(case.model, q),
        "jac": point_jacobian(case.model, q, link, point),
        "ke": kinetic_energy(case.model, q, qd),
        "pe": potential_energy(case.model, q),
    }
    shapes = {"crba": (2, 3, n, n), "rnea": (2, 3, n), "fd": (2, 3, n), "fk": (2, 3, L, 4, 4), "jac": (2, 3, 6, n), "ke": (2, 3), "pe": (2, 3)}
    for key, shape in shapes.items():
        assert tuple(out[key].shape) == shape, f"{case.name} {key}: shape {tuple(out[key].shape)} != {shape}"
    for i in range(2):
        for j in range(3):
            single = {
                "crba": crba(case.model, q[i, j]),
                "rnea": rnea(case.model, q[i, j], qd[i, j], qdd[i, j], f_ext=f_ext[i, j]),
                "fd": forward_dynamics(case.model, q[i, j], qd[i, j], qdd[i, j], f_ext=f_ext[i, j]),
                "fk": forward_kinematics(case.model, q[i, j]),
                "jac": point_jacobian(case.model, q[i, j], link, point),
                "ke": kinetic_energy(case.model, q[i, j], qd[i, j]),
                "pe": potential_energy(case.model, q[i, j]),
            }
            for key, value in single.items():
                assert_close(out[key][i, j], value, f"{case.name} {key} batch element ({i}, {j})")
            assert_close(out["crba"][i, j], case.ref.mass_matrix(case.to_np(q[i, j])), f"{case.name} crba batch ({i}, {j}) vs pinocchio")


# ------------------------------------------------------------------------------------- fixtures' own checks
def test_panda_flange_at_zero() -> None:
    """Known Panda geometry: at q = 0 the flange (link8) is at (0.088, 0, 0.926), z axis down."""
    model = load_robot("panda")
    assert model.joint_names == [f"joint{i}" for i in range(1, 8)]
    T = forward_kinematics(model, torch.zeros(7, dtype=torch.float64))[model.link_index("link8")]
    expect = torch.tensor([[1.0, 0, 0, 0.088], [0, -1, 0, 0], [0, 0, -1, 0.926], [0, 0, 0, 1]], dtype=torch.float64)
    assert_close(T, expect, "panda flange pose at q = 0")
    assert_close(model.mass.sum(), 4.970684 + 0.646926 + 3.228604 + 3.587895 + 1.225946 + 1.666555 + 0.735522, "panda moving mass")


@pytest.mark.parametrize("seed", TREE_SEEDS)
def test_factory_trees_have_required_features(seed: int, tmp_path: Path) -> None:
    urdf = yourdfpy.URDF.load(str(write_random_urdf(tmp_path, seed, 9)), load_meshes=False, build_scene_graph=False)
    joints = urdf.robot.joints
    types = {j.type for j in joints}
    assert {"revolute", "continuous", "prismatic", "fixed"} <= types
    n_children: dict[str, int] = {}
    for j in joints:
        n_children[j.parent] = n_children.get(j.parent, 0) + 1
    assert max(n_children.values()) >= 2, "tree must branch"
    fixed_children = {j.child for j in joints if j.type == "fixed"}
    assert any(j.parent in fixed_children and j.type != "fixed" for j in joints), "moving joint under a fixed link"
    assert any(c not in n_children for c in fixed_children), "fixed leaf"
    for link in urdf.robot.links:
        assert link.inertial is not None and link.inertial.mass > 0
        eig = np.linalg.eigvalsh(link.inertial.inertia)
        assert eig[0] > 0 and eig[0] + eig[1] > eig[2]
    for j in joints:
        if j.type != "fixed":
            assert np.min(np.abs(j.axis)) > 0.05, f"axis {j.axis} is nearly axis-aligned"
    assert random_urdf(seed, 9) == random_urdf(seed, 9)


# -------------------------------------------------------------------------------- compiled
@pytest.mark.parametrize("name", [pytest.param("panda", marks=pytest.mark.slow), "tree2"])
def test_compiled_dynamics_match_pinocchio(name: str, tmp_path: Path) -> None:
    """The compiled kernels (torchvm.rigid.compiled) against Pinocchio, on a batch of 11 states
    (not a multiple of the SIMD width) with a (11,) batch and an (11, 1) batch."""
    from torchvm.rigid.compiled import CompiledDynamics

    urdf = PANDA_URDF if name == "panda" else write_random_urdf(tmp_path, 2, n_links=9)
    model = load_robot(urdf)
    ref = PinRef(urdf, joint_order=model.joint_names)
    gen = torch.Generator().manual_seed(7)
    q, qd, x = (torch.randn(11, model.nq, generator=gen, dtype=torch.float64) for _ in range(3))
    compiled = CompiledDynamics(model)
    qdd, tau, M = compiled.forward_dynamics(q, qd, x), compiled.rnea(q, qd, x), compiled.crba(q)
    for s in range(11):
        qs, qds, xs = (t[s].numpy() for t in (q, qd, x))
        assert_close(qdd[s], ref.aba(qs, qds, xs), f"{name} compiled aba state {s}")
        assert_close(tau[s], ref.rnea(qs, qds, xs), f"{name} compiled rnea state {s}")
        assert_close(M[s], ref.mass_matrix(qs), f"{name} compiled crba state {s}")
    assert compiled.rnea(q[:, None], qd[:, None], x[:, None]).shape == (11, 1, model.nq)
