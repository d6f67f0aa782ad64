"""Random valid URDF kinematic *trees* for cross-checking rigid-body dynamics.

``random_urdf(seed, n_links)`` returns the XML text of a robot with ``n_links`` links
(``link0`` is the root) connected by ``n_links - 1`` joints. The generated trees contain:

- branching (the root always has at least two children; further branches at random),
- revolute, continuous, prismatic and fixed joints, each moving type at least once when
  ``n_links >= 6``,
- several fixed joints, among them a fixed link that has a moving child joint (so a moving
  joint hangs below a fixed-merged link) and a fixed leaf link,
- unit joint axes in random (not axis-aligned) directions,
- random joint origins (xyz and rpy),
- a random ``<inertial>`` on every link: positive mass, com offset, a random inertial-frame
  rotation (rpy), and an inertia tensor ``R diag(p) R^T`` whose principal moments satisfy the
  triangle inequality strictly (``p = (b+c, a+c, a+b)``, ``a, b, c > 0``).

Numbers are written with ``repr`` (full float64 precision). The ``<joint>`` elements are written
in shuffled order (valid URDF: the tree is defined by parent/child names, not file order), which
exercises parsers and joint-order bookkeeping.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["random_urdf", "write_random_urdf"]


def _fmt(values: np.ndarray | list[float]) -> str:
    """Space-separated full-precision float64 text."""
    return " ".join(repr(float(v)) for v in values)


def _random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation matrix (3, 3) from a random unit quaternion."""
    w, x, y, z = rng.normal(size=4) / 1.0
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def _random_axis(rng: np.random.Generator) -> np.ndarray:
    """Random unit 3-vector that is clearly not aligned with a coordinate axis."""
    while True:
        a = rng.normal(size=3)
        a /= np.linalg.norm(a)
        if np.min(np.abs(a)) > 0.1:
            return a


def _random_inertial(rng: np.random.Generator) -> str:
    """An ``<inertial>`` element: mass, com origin (xyz, rpy) and a valid inertia tensor."""
    mass = rng.uniform(0.2, 3.0)
    com = rng.uniform(-0.1, 0.1, size=3)
    rpy = [rng.uniform(-math.pi, math.pi), rng.uniform(-1.4, 1.4), rng.uniform(-math.pi, math.pi)]
    # Second moments of a positive mass distribution along principal axes.
    a, b, c = mass * rng.uniform(0.002, 0.05, size=3)
    principal = np.array([b + c, a + c, a + b])
    rot = _random_rotation(rng)
    inertia = rot @ np.diag(principal) @ rot.T
    return (
        "    <inertial>\n"
        f'      <origin xyz="{_fmt(com)}" rpy="{_fmt(rpy)}"/>\n'
        f'      <mass value="{float(mass)!r}"/>\n'
        f'      <inertia ixx="{float(inertia[0, 0])!r}" ixy="{float(inertia[0, 1])!r}" '
        f'ixz="{float(inertia[0, 2])!r}" iyy="{float(inertia[1, 1])!r}" '
        f'iyz="{float(inertia[1, 2])!r}" izz="{float(inertia[2, 2])!r}"/>\n'
        "    </inertial>\n"
    )


def _random_parents(rng: np.random.Generator, n_links: int) -> list[int]:
    """Parent index of each link (index 0 is the root, parent -1); a branching tree."""
    parents = [-1]
    for i in range(1, n_links):
        if i <= 2:
            parents.append(0)  # root has two children: guaranteed branching
        else:
            parents.append(int(rng.integers(max(0, i - 3), i)))
    return parents


def _joint_types(rng: np.random.Generator, parents: list[int]) -> list[str | None]:
    """Joint type of the joint whose child is link i (None for the root)."""
    n = len(parents)
    children: list[list[int]] = [[] for _ in range(n)]
    for i in range(1, n):
        children[parents[i]].append(i)
    types: list[str | None] = [None]
    for _ in range(1, n):
        r = rng.uniform()
        types.append("revolute" if r < 0.4 else "continuous" if r < 0.6 else "prismatic" if r < 0.85 else "fixed")
    inner = [i for i in range(1, n) if children[i]]
    leaves = [i for i in range(1, n) if not children[i]]
    fixed_inner = None
    if inner:
        fixed_inner = int(rng.choice(inner))
        types[fixed_inner] = "fixed"
        first_child = children[fixed_inner][0]
        if types[first_child] == "fixed":
            types[first_child] = "revolute"
    if leaves:
        candidates = [i for i in leaves if parents[i] != fixed_inner] or leaves
        types[int(rng.choice(candidates))] = "fixed"
    # Make sure each moving type appears (where enough free joints exist).
    protected = {fixed_inner} | ({children[fixed_inner][0]} if fixed_inner is not None else set())
    free = [i for i in range(1, n) if types[i] != "fixed" and i not in protected]
    for wanted in ("revolute", "continuous", "prismatic"):
        if wanted not in types and free:
            types[free.pop(int(rng.integers(len(free))))] = wanted
    if all(t in (None, "fixed") for t in types):
        types[1] = "revolute"
    return types


def random_urdf(seed: int, n_links: int = 8) -> str:
    """Return the XML text of a random valid URDF tree with ``n_links`` links (``n_links >= 3``).

    Links are named ``link0`` (root) ... ``link{n_links-1}``; the joint whose child is ``link{i}``
    is named ``joint{i}`` (type revolute, continuous, prismatic or fixed). Deterministic in
    ``seed``. See the module docstring for the guaranteed features.
    """
    if n_links < 3:
        raise ValueError(f"n_links must be >= 3 for a branching tree, got {n_links}")
    rng = np.random.default_rng(seed)
    parents = _random_parents(rng, n_links)
    types = _joint_types(rng, parents)

    links = []
    for i in range(n_links):
        links.append(f'  <link name="link{i}">\n{_random_inertial(rng)}  </link>\n')

    joints = []
    for i in range(1, n_links):
        jtype = types[i]
        xyz = rng.uniform(-0.3, 0.3, size=3)
        rpy = [rng.uniform(-math.pi, math.pi), rng.uniform(-1.4, 1.4), rng.uniform(-math.pi, math.pi)]
        body = (
            f'  <joint name="joint{i}" type="{jtype}">\n'
            f'    <parent link="link{parents[i]}"/>\n'
            f'    <child link="link{i}"/>\n'
            f'    <origin xyz="{_fmt(xyz)}" rpy="{_fmt(rpy)}"/>\n'
        )
        if jtype != "fixed":
            body += f'    <axis xyz="{_fmt(_random_axis(rng))}"/>\n'
        if jtype == "revolute":
            body += '    <limit lower="-2.5" upper="2.5" effort="50.0" velocity="3.0"/>\n'
        elif jtype == "prismatic":
            body += '    <limit lower="-0.5" upper="0.5" effort="100.0" velocity="1.0"/>\n'
        elif jtype == "continuous":
            body += '    <limit effort="50.0" velocity="3.0"/>\n'
        body += "  </joint>\n"
        joints.append(body)
    order = rng.permutation(len(joints))
    joints = [joints[k] for k in order]

    return (
        '<?xml version="1.0"?>\n'
        f'<robot name="random_tree_{seed}">\n' + "".join(links) + "".join(joints) + "</robot>\n"
    )


def write_random_urdf(tmp_path: Path | str, seed: int, n_links: int = 8) -> Path:
    """Write ``random_urdf(seed, n_links)`` to ``tmp_path/random_{seed}_{n_links}.urdf``; return the path."""
    path = Path(tmp_path) / f"random_{seed}_{n_links}.urdf"
    path.write_text(random_urdf(seed, n_links))
    return path
