"""The immutable rigid-body tree: topology, joint geometry and inertias.

A :class:`RigidBodyModel` is built once (from a URDF by :func:`torchvm.load_robot`, or in code by
:func:`build_model` for virtual structures) and never mutated by the algorithms, which are pure
functions ``f(model, tensors)``. Numbers live in buffers, so ``model.to(dtype/device)`` works.

Frames and conventions
----------------------
* One *body* per moving joint (revolute, continuous or prismatic, one degree of freedom each),
  in the order of ``q`` (``model.joint_names``); the body frame is the child-link frame of that
  joint, i.e. the joint frame displaced by the joint motion.
* Links attached by fixed joints are merged into the body they hang from: their inertia is added
  to it and their frame is kept as a fixed offset (``model.link_names`` lists every link).
* Links fixed to the root (and the root itself) do not move; their inertia is ignored.
* Revolute joints rotate by ``q`` about their axis (right-hand rule); prismatic joints translate by
  ``q`` along it. Axes are given in the joint frame and normalised at build time.

Floating base (``build_model(..., floating_base=True)``, ``load_robot(path, floating_base=True)``)
---------------------------------------------------------------------------------------------------
The root link (with the links fixed to it) is a free body, the *base*, as in Pinocchio's
``buildModelFromUrdf(path, JointModelFreeFlyer())``: ``q = [p (3), quaternion (x, y, z, w),
joint positions (n)]`` (``nq = n + 7``) with ``p`` the base origin in the world and the quaternion
its orientation; ``v = [linear (3), angular (3), joint velocities (n)]`` (``nv = n + 6``) with the
base's linear velocity (of its origin) and angular velocity in *base* axes. The per-joint buffers
keep their meaning (one body per joint, ``parents`` −1 for a body hung on the base, ``link_body``
−1 for a link of the base); the base's own mass properties are the buffers ``base_mass`` (),
``base_com`` (3,) and ``base_inertia`` (3, 3) (root frame). The moving joints are ordered as
Pinocchio orders them (depth first, the children of a link by the names of their joints), so a
floating model's ``q`` and ``v`` are Pinocchio's vectors entry for entry.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
import torch
from torch import Tensor, nn

__all__ = ["Joint", "Inertial", "RigidBodyModel", "build_model", "origin_matrix", "MOVING_JOINTS"]

MOVING_JOINTS = ("revolute", "continuous", "prismatic")
SUPPORTED_JOINTS = MOVING_JOINTS + ("fixed",)


def origin_matrix(xyz: Sequence[float] = (0.0, 0.0, 0.0), rpy: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """4×4 float64 homogeneous transform of a URDF ``<origin xyz rpy>`` (``R = Rz Ry Rx``)."""
    r, p, y = (float(a) for a in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    T = np.eye(4)
    T[:3, :3] = [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
    T[:3, 3] = [float(a) for a in xyz]
    return T


@dataclass(frozen=True)
class Joint:
    """A joint of the tree, as in URDF.

    ``origin`` is the 4×4 transform from the parent-link frame to the joint frame (at q = 0);
    ``axis`` is expressed in the joint frame. ``type`` is one of revolute, continuous, prismatic,
    fixed. ``lower``/``upper`` are the position limits and ``effort`` the largest torque/force.
    """

    name: str
    type: str
    parent: str
    child: str
    origin: np.ndarray = field(default_factory=lambda: np.eye(4))
    axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    lower: float = -math.inf
    upper: float = math.inf
    effort: float = math.inf


@dataclass(frozen=True)
class Inertial:
    """Mass properties of a link: mass (kg), centre of mass ``com`` (m, link frame) and the
    rotational inertia ``inertia`` (kg·m², 3×3) about the centre of mass, in link-frame axes."""

    mass: float
    com: tuple[float, float, float] = (0.0, 0.0, 0.0)
    inertia: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))


class RigidBodyModel(nn.Module):
    """Topology, joint geometry and inertias of a tree of rigid bodies. Build with
    :func:`build_model` or :func:`torchvm.load_robot`; treat as immutable.

    Attributes (python, static): ``name``, ``joint_names`` (order of ``q``), ``joint_types``,
    ``body_names`` (child link of each moving joint), ``parents`` (parent body index per body,
    -1 for the root), ``link_names`` (every link), ``link_body`` (body index carrying each link,
    -1 for links fixed to the root). ``nq`` = number of joints.

    Buffers (per body i, n = nq): ``axis`` (n,3) unit joint axis in the joint frame;
    ``revolute`` (n,) 1 for revolute/continuous, 0 for prismatic; ``mass`` (n,), ``com`` (n,3)
    (body frame), ``inertia`` (n,3,3) about the com in body axes, fixed children merged;
    ``link_R`` (L,3,3), ``link_p`` (L,3) pose of every link frame in its body frame;
    ``ancestors`` (n,n) with ``ancestors[i, j] = 1`` iff body j is body i or one of its ancestors;
    ``lower``/``upper`` (n,) joint limits (±inf when absent); ``effort`` (n,) the largest joint
    torque/force (inf when absent).

    ``floating``: the root is a free-flying base (see the module docstring); then ``nq = n + 7``,
    ``nv = n + 6`` and the base's mass properties are ``base_mass``, ``base_com``, ``base_inertia``.
    ``nj`` = n, the number of moving joints, in both cases; ``nv = nq = nj`` for a fixed base.

    Precomputed for the batched kinematics: the local transform of body i in its parent body,
    as a 4×4 homogeneous matrix, is ``joint_T0 + sin(q) joint_Tsin + (1 − cos(q)) joint_Tvers
    + q joint_Tlin`` (n,4,4 each; Rodrigues' formula for revolute joints, a slide for prismatic
    ones).
    """

    def __init__(
        self,
        *,
        name: str,
        joint_names: Sequence[str],
        joint_types: Sequence[str],
        body_names: Sequence[str],
        parents: Sequence[int],
        link_names: Sequence[str],
        link_body: Sequence[int],
        arrays: Mapping[str, np.ndarray | Tensor],
        floating: bool = False,
    ):
        super().__init__()
        self.name = name
        self.floating = bool(floating)
        self.joint_names = list(joint_names)
        self.joint_types = list(joint_types)
        self.body_names = list(body_names)
        self.parents = tuple(int(p) for p in parents)
        self.link_names = list(link_names)
        self.link_body = tuple(int(b) for b in link_body)
        self._link_index = {n: i for i, n in enumerate(self.link_names)}
        # Processing order for the kinematic recursion: parents before children.
        order, seen = [], set()
        while len(order) < len(self.parents):
            for i, p in enumerate(self.parents):
                if i not in seen and (p < 0 or p in seen):
                    order.append(i)
                    seen.add(i)
        self.order = tuple(order)
        for key, value in arrays.items():
            self.register_buffer(key, value if isinstance(value, Tensor) else torch.as_tensor(np.asarray(value, dtype=np.float64)))

    @property
    def nj(self) -> int:
        """Number of moving joints (= bodies moved by a joint)."""
        return len(self.joint_names)

    @property
    def nq(self) -> int:
        """Size of the configuration ``q``: ``nj``, plus 7 (position, quaternion) for a floating base."""
        return len(self.joint_names) + (7 if self.floating else 0)

    @property
    def nv(self) -> int:
        """Size of the velocity ``v``: ``nj``, plus 6 (linear, angular) for a floating base."""
        return len(self.joint_names) + (6 if self.floating else 0)

    def link_index(self, link: str) -> int:
        """Index of ``link`` in ``link_names``; raises a ``KeyError`` naming the known links."""
        try:
            return self._link_index[link]
        except KeyError:
            raise KeyError(
                f"model {self.name!r} has no link {link!r}; links are {self.link_names}"
            ) from None

    def with_inertials(
        self, mass: Tensor | None = None, com: Tensor | None = None, inertia: Tensor | None = None
    ) -> "RigidBodyModel":
        """A new model with the per-body mass (n,), com (n,3) (body frame) and inertia about the
        com (n,3,3) replaced (e.g. a perturbed plant); for a floating base n = nj + 1, the base
        first. Differentiable: the tensors are used as given. Raises ``ValueError`` for a wrong
        shape or a negative mass."""
        arrays = dict(self._buffers)
        n = self.nj + self.floating
        for key, value, shape in (("mass", mass, (n,)), ("com", com, (n, 3)), ("inertia", inertia, (n, 3, 3))):
            if value is None:
                continue
            if tuple(value.shape) != shape:
                raise ValueError(f"with_inertials: {key} must have shape {shape}, got {tuple(value.shape)}")
            if key == "mass" and bool((value < 0).any()):
                raise ValueError(f"with_inertials: mass must be non-negative, got {value.tolist()}")
            if self.floating:
                arrays[f"base_{key}"], value = value[0], value[1:]
            arrays[key] = value
        return RigidBodyModel(
            name=self.name, joint_names=self.joint_names, joint_types=self.joint_types, body_names=self.body_names,
            parents=self.parents, link_names=self.link_names, link_body=self.link_body, arrays=arrays,
            floating=self.floating,
        )

    def extra_repr(self) -> str:
        base = ", floating base" if self.floating else ""
        return f"name={self.name!r}, nq={self.nq}{base}, joints={self.joint_names}"


def _merge_inertia(
    parts: list[tuple[float, np.ndarray, np.ndarray]],
) -> tuple[float, np.ndarray, np.ndarray]:
    """Combine (mass, com, inertia about com) triples given in one frame into one triple."""
    m = sum(p[0] for p in parts)
    if m == 0.0:
        return 0.0, np.zeros(3), sum((p[2] for p in parts), np.zeros((3, 3)))
    c = sum(p[0] * p[1] for p in parts) / m
    I = np.zeros((3, 3))
    for mk, ck, Ik in parts:
        d = ck - c
        I += Ik + mk * (d @ d * np.eye(3) - np.outer(d, d))
    return m, c, I


def build_model(
    root: str,
    joints: Sequence[Joint],
    inertials: Mapping[str, Inertial],
    joint_order: Sequence[str] | None = None,
    name: str = "",
    source: str = "model",
    floating_base: bool = False,
) -> RigidBodyModel:
    """Build a :class:`RigidBodyModel` from joints and link inertials.

    ``root`` is the root link; ``joints`` every joint (moving and fixed); ``inertials`` maps link
    names to :class:`Inertial` (links without an entry are massless); ``joint_order`` the order
    of the moving joints in ``q`` (default: depth-first from the root, in the order given; with
    ``floating_base``: Pinocchio's order, depth first with the children of a link by joint name).
    ``floating_base``: the root link is a free-flying base (module docstring) whose mass
    properties are those of the root link and the links fixed to it.
    ``source`` names the origin of the data (a file) in error messages.
    Raises ``ValueError`` naming the culprit for unsupported joint types, several parents, cycles,
    unknown links and zero axes.
    """
    children: dict[str, list[Joint]] = {}
    parent_of: dict[str, Joint] = {}
    for j in joints:
        if j.type not in SUPPORTED_JOINTS:
            raise ValueError(
                f"{source}: joint {j.name!r} has unsupported type {j.type!r} (supported: {', '.join(SUPPORTED_JOINTS)})"
            )
        if j.child in parent_of:
            raise ValueError(
                f"{source}: link {j.child!r} has several parents (joints {parent_of[j.child].name!r} and {j.name!r})"
            )
        if j.child == root:
            raise ValueError(f"{source}: joint {j.name!r} makes the root link {root!r} a child (a cycle)")
        parent_of[j.child] = j
        children.setdefault(j.parent, []).append(j)
    for link in inertials:
        if link != root and link not in parent_of:
            raise ValueError(f"{source}: link {link!r} is not connected to the root {root!r}")

    # Depth-first walk from the root: link frames as (body, R, p) offsets.
    links: dict[str, tuple[int, np.ndarray, np.ndarray]] = {root: (-1, np.eye(3), np.zeros(3))}
    walk: list[Joint] = []
    stack = list(reversed(children.get(root, [])))
    while stack:
        j = stack.pop()
        walk.append(j)
        stack.extend(reversed(children.get(j.child, [])))
    if len(walk) != len(joints):
        missing = sorted(set(j.name for j in joints) - set(j.name for j in walk))
        raise ValueError(f"{source}: joints {missing} are not connected to the root {root!r} (a cycle or a second root)")

    moving = [j for j in walk if j.type != "fixed"]
    if joint_order is None:
        joint_order = [j.name for j in (_pinocchio_walk(root, children) if floating_base else moving) if j.type != "fixed"]
    by_name = {j.name: j for j in moving}
    if sorted(joint_order) != sorted(by_name):
        raise ValueError(f"{source}: joint_order {list(joint_order)} does not list the moving joints {sorted(by_name)}")
    index = {n: i for i, n in enumerate(joint_order)}
    n = len(joint_order)

    tree_R, tree_p = np.zeros((n, 3, 3)), np.zeros((n, 3))
    axis = np.zeros((n, 3))
    parents = [-1] * n
    lower, upper, effort = np.full(n, -np.inf), np.full(n, np.inf), np.full(n, np.inf)
    for j in walk:
        b, Rb, pb = links[j.parent]
        Rj, pj = np.asarray(j.origin, dtype=float)[:3, :3], np.asarray(j.origin, dtype=float)[:3, 3]
        R, p = Rb @ Rj, pb + Rb @ pj
        if j.type == "fixed":
            links[j.child] = (b, R, p)
            continue
        i = index[j.name]
        a = np.asarray(j.axis, dtype=float)
        if not np.all(np.isfinite(a)) or np.linalg.norm(a) < 1e-12:
            raise ValueError(f"{source}: joint {j.name!r} has an invalid axis {list(j.axis)}")
        tree_R[i], tree_p[i], axis[i], parents[i] = R, p, a / np.linalg.norm(a), b
        if j.type != "continuous":
            lower[i], upper[i] = j.lower, j.upper
        effort[i] = j.effort
        links[j.child] = (i, np.eye(3), np.zeros(3))

    parts: list[list[tuple[float, np.ndarray, np.ndarray]]] = [[] for _ in range(n + 1)]  # the root's last
    for link, inertial in inertials.items():
        b, R, p = links[link]
        Ic = np.asarray(inertial.inertia, dtype=float)
        parts[b].append((float(inertial.mass), p + R @ np.asarray(inertial.com, dtype=float), R @ Ic @ R.T))
    mass, com, inertia = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3, 3))
    for i in range(n):
        mass[i], com[i], inertia[i] = _merge_inertia(parts[i])
    base = {}
    if floating_base:  # the root with its fixed links is the base; for a fixed base it does not move
        base = dict(zip(("base_mass", "base_com", "base_inertia"), _merge_inertia(parts[n])))
        base["base_mass"] = np.array(base["base_mass"])

    anc = np.zeros((n, n))
    for i in range(n):
        k = i
        while k >= 0:
            anc[i, k] = 1.0
            k = parents[k]

    K = np.stack([_skew(a) for a in axis]) if n else np.zeros((0, 3, 3))
    link_names = [root] + [j.child for j in walk]
    revolute = np.array([0.0 if by_name[jn].type == "prismatic" else 1.0 for jn in joint_order])
    T0, Tsin, Tvers, Tlin = (np.zeros((n, 4, 4)) for _ in range(4))
    T0[:, :3, :3], T0[:, :3, 3], T0[:, 3, 3] = tree_R, tree_p, 1.0
    Tsin[:, :3, :3] = revolute[:, None, None] * (tree_R @ K)
    Tvers[:, :3, :3] = revolute[:, None, None] * (tree_R @ K @ K)
    Tlin[:, :3, 3] = (1.0 - revolute)[:, None] * np.einsum("nij,nj->ni", tree_R, axis)
    arrays = dict(
        axis=axis,
        revolute=revolute,
        joint_T0=T0,
        joint_Tsin=Tsin,
        joint_Tvers=Tvers,
        joint_Tlin=Tlin,
        mass=mass,
        com=com,
        inertia=inertia,
        link_R=np.stack([links[l][1] for l in link_names]),
        link_p=np.stack([links[l][2] for l in link_names]),
        ancestors=anc,
        lower=lower,
        upper=upper,
        effort=effort,
        **base,
    )
    return RigidBodyModel(
        name=name,
        joint_names=list(joint_order),
        joint_types=[by_name[jn].type for jn in joint_order],
        body_names=[by_name[jn].child for jn in joint_order],
        parents=parents,
        link_names=link_names,
        link_body=[links[l][0] for l in link_names],
        arrays=arrays,
        floating=floating_base,
    )


def _pinocchio_walk(root: str, children: Mapping[str, list[Joint]]) -> list[Joint]:
    """The joints depth first from ``root``, the children of each link in the order of their joint
    names: the order in which Pinocchio's URDF parser (through urdfdom's name-sorted maps) adds them."""
    out: list[Joint] = []
    stack = sorted(children.get(root, []), key=lambda j: j.name, reverse=True)
    while stack:
        j = stack.pop()
        out.append(j)
        stack.extend(sorted(children.get(j.child, []), key=lambda c: c.name, reverse=True))
    return out


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
