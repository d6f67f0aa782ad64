"""Loading robot models from URDF.

The file is checked element by element first (with line numbers in every message), then read
with the libraries the project builds on: the kinematic tree and the order of ``q`` come from a
pytorch-kinematics chain, the numbers (joint origins and inertials, float64) from yourdfpy,
matched by name. pytorch-kinematics' own joint offsets are float32 and are not used.
"""

from __future__ import annotations

import math
from importlib import resources
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from lxml import etree

from .model import MOVING_JOINTS, Inertial, Joint, RigidBodyModel, build_model

__all__ = ["load_robot", "read_urdf", "UrdfTree", "bundled_urdf", "BUNDLED"]

BUNDLED = {"panda": "panda.urdf"}
_UNSUPPORTED = {"floating", "planar"}


def bundled_urdf(name: str) -> Path:
    """Path of a URDF bundled with torchvm (``"panda"``)."""
    if name not in BUNDLED:
        raise ValueError(f"unknown bundled robot {name!r}; bundled robots are {sorted(BUNDLED)}")
    return Path(str(resources.files("torchvm.rigid") / "data" / BUNDLED[name]))


@dataclass(frozen=True)
class UrdfTree:
    """What :func:`read_urdf` finds in a file: the root link, every joint, the link inertials
    and the order of the moving joints (pytorch-kinematics' chain order)."""

    path: Path
    name: str
    root: str
    joints: list[Joint]
    inertials: dict[str, Inertial]
    joint_order: list[str]

    def build(self) -> RigidBodyModel:
        return build_model(self.root, self.joints, self.inertials, self.joint_order, self.name, str(self.path))


def read_urdf(source: str | Path) -> UrdfTree:
    """Check and read a URDF (path or bundled name) without building the model; add joints or
    inertials to the result (e.g. a payload) and call ``.build()``. Errors as :func:`load_robot`."""
    if isinstance(source, str) and source in BUNDLED:
        path = bundled_urdf(source)
    else:
        path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    root, joint_els, link_els, name = _check_urdf(path)
    joints, inertials = _read_numbers(path, joint_els, link_els)
    order = _chain_joint_order(path)
    moving = [j.name for j in joints if j.type != "fixed"]
    if sorted(order) != sorted(moving):
        raise ValueError(f"{path}: pytorch-kinematics found joints {order}, the file has {moving}")
    return UrdfTree(path, name, root, joints, inertials, order)


def load_robot(source: str | Path) -> RigidBodyModel:
    """Load a :class:`RigidBodyModel` from a URDF file path or a bundled name (``"panda"``).

    Raises ``FileNotFoundError`` for a missing file and ``ValueError`` naming the file, the
    element and its line for malformed XML, unsupported or unknown joint types (floating,
    planar), cycles or several roots, negative masses, inertias that are not positive
    semi-definite or violate the triangle inequality, and non-finite numbers.
    """
    return read_urdf(source).build()


# --------------------------------------------------------------------------------------------
# Checking the file


def _where(path: Path, owner: etree._Element, el: etree._Element | None = None) -> str:
    """``file:line: joint 'name'`` (and ``<tag>`` of a sub-element) for error messages."""
    what = owner.tag + (f" {owner.get('name')!r}" if owner.get("name") is not None else "")
    if el is not None and el is not owner:
        what += f" <{el.tag}>"
    return f"{path}:{(el if el is not None else owner).sourceline}: {what}"


def _numbers(
    path: Path, owner: etree._Element, el: etree._Element, attr: str, count: int, default: str | None
) -> list[float]:
    """Parse ``count`` finite numbers from attribute ``attr`` of ``el`` (inside ``owner``)."""
    where = _where(path, owner, el)
    text = el.get(attr, default)
    if text is None:
        raise ValueError(f"{where}: missing attribute {attr!r}")
    try:
        values = [float(t) for t in text.split()]
    except ValueError:
        raise ValueError(f"{where}: attribute {attr}={text!r} is not a list of numbers") from None
    if len(values) != count:
        raise ValueError(f"{where}: attribute {attr}={text!r} needs {count} numbers")
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"{where}: attribute {attr}={text!r} has a non-finite number")
    return values


def _check_inertial(path: Path, link: etree._Element) -> None:
    inertial = link.find("inertial")
    if inertial is None:
        return
    owner = link
    origin = inertial.find("origin")
    if origin is not None:
        _numbers(path, owner, origin, "xyz", 3, "0 0 0")
        _numbers(path, owner, origin, "rpy", 3, "0 0 0")
    mass_el = inertial.find("mass")
    if mass_el is None:
        raise ValueError(f"{_where(path, link)}: <inertial> has no <mass>")
    (mass,) = _numbers(path, link, mass_el, "value", 1, None)
    if mass < 0:
        raise ValueError(f"{_where(path, link)}: negative mass {mass}")
    inertia_el = inertial.find("inertia")
    if inertia_el is None:
        raise ValueError(f"{_where(path, link)}: <inertial> has no <inertia>")
    v = {k: _numbers(path, link, inertia_el, k, 1, "0")[0] for k in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")}
    I = np.array([[v["ixx"], v["ixy"], v["ixz"]], [v["ixy"], v["iyy"], v["iyz"]], [v["ixz"], v["iyz"], v["izz"]]])
    eig = np.linalg.eigvalsh(I)
    tol = 1e-9 * max(1.0, float(np.abs(eig).max()))
    if eig[0] < -tol:
        raise ValueError(
            f"{_where(path, link)}: inertia is not positive semi-definite (eigenvalues {eig.tolist()})"
        )
    if eig[0] + eig[1] < eig[2] - tol:
        raise ValueError(
            f"{_where(path, link)}: inertia violates the triangle inequality "
            f"(principal moments {eig.tolist()}: {eig[0]:.6g} + {eig[1]:.6g} < {eig[2]:.6g})"
        )


def _check_urdf(path: Path) -> tuple[str, list[etree._Element], list[etree._Element], str]:
    try:
        tree = etree.parse(str(path))
    except etree.XMLSyntaxError as e:
        raise ValueError(f"{path}: malformed XML: {e}") from None
    robot = tree.getroot()
    if robot.tag != "robot":
        raise ValueError(f"{_where(path, robot)}: the root element must be <robot>")
    links = robot.findall("link")
    names = [l.get("name") for l in links]
    for l in links:
        if not l.get("name"):
            raise ValueError(f"{_where(path, l)}: link without a name")
        if names.count(l.get("name")) > 1:
            raise ValueError(f"{_where(path, l)}: duplicate link name")
        _check_inertial(path, l)
    joints = robot.findall("joint")
    child_of: dict[str, etree._Element] = {}
    for j in joints:
        jtype = j.get("type")
        if jtype in _UNSUPPORTED:
            raise ValueError(f"{_where(path, j)}: unsupported joint type {jtype!r} (supported: revolute, continuous, prismatic, fixed)")
        if jtype not in MOVING_JOINTS + ("fixed",):
            raise ValueError(f"{_where(path, j)}: unknown joint type {jtype!r}")
        for tag in ("parent", "child"):
            el = j.find(tag)
            if el is None or el.get("link") not in names:
                raise ValueError(
                    f"{_where(path, j)}: <{tag}> names unknown link {None if el is None else el.get('link')!r}"
                )
        child = j.find("child").get("link")
        if child in child_of:
            raise ValueError(f"{_where(path, j)}: link {child!r} already has parent joint {child_of[child].get('name')!r}")
        child_of[child] = j
        origin, owner = j.find("origin"), j
        if origin is not None:
            _numbers(path, owner, origin, "xyz", 3, "0 0 0")
            _numbers(path, owner, origin, "rpy", 3, "0 0 0")
        axis = j.find("axis")
        if axis is not None and jtype != "fixed":
            a = _numbers(path, j, axis, "xyz", 3, "1 0 0")
            if math.hypot(*a) < 1e-12:
                raise ValueError(f"{_where(path, j)}: zero joint axis")
        limit = j.find("limit")
        if limit is not None and jtype in ("revolute", "prismatic"):
            for attr in ("lower", "upper"):
                _numbers(path, j, limit, attr, 1, "0")
    roots = [n for n in names if n not in child_of]
    if len(roots) != 1:
        if not roots:
            raise ValueError(f"{path}: no root link: every link is a child (a cycle)")
        raise ValueError(f"{path}: several root links {roots}; a robot must be one tree")
    # With one root and one parent per link, a link unreachable from the root lies on a cycle.
    reach, stack = {roots[0]}, [roots[0]]
    kids: dict[str, list[str]] = {}
    for c, j in child_of.items():
        kids.setdefault(j.find("parent").get("link"), []).append(c)
    while stack:
        for c in kids.get(stack.pop(), []):
            reach.add(c)
            stack.append(c)
    if len(reach) != len(names):
        cyc = sorted(set(names) - reach)
        raise ValueError(f"{path}: links {cyc} form a cycle (not reachable from the root {roots[0]!r})")
    return roots[0], joints, links, robot.get("name", path.stem)


# --------------------------------------------------------------------------------------------
# Reading the numbers


def _read_numbers(path: Path, joint_els, link_els) -> tuple[list[Joint], dict[str, Inertial]]:
    import yourdfpy

    urdf = yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False)
    joints = []
    for el in joint_els:
        j = urdf.joint_map[el.get("name")]
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
        axis = (1.0, 0.0, 0.0) if j.axis is None else tuple(float(a) for a in j.axis)
        lower = upper = None
        if j.limit is not None:
            lower, upper = j.limit.lower, j.limit.upper
        joints.append(
            Joint(
                name=j.name,
                type=j.type,
                parent=j.parent,
                child=j.child,
                origin=origin,
                axis=axis,
                lower=-math.inf if lower is None else float(lower),
                upper=math.inf if upper is None else float(upper),
            )
        )
    inertials = {}
    for el in link_els:
        link = urdf.link_map[el.get("name")]
        if link.inertial is None:
            continue
        T = np.eye(4) if link.inertial.origin is None else np.asarray(link.inertial.origin, dtype=float)
        R = T[:3, :3]
        I = np.asarray(link.inertial.inertia, dtype=float)
        inertials[link.name] = Inertial(
            mass=float(link.inertial.mass or 0.0), com=tuple(T[:3, 3]), inertia=R @ I @ R.T
        )
    return joints, inertials


def _chain_joint_order(path: Path) -> list[str]:
    """Order of the moving joints in pytorch-kinematics' chain (depth-first)."""
    import pytorch_kinematics as pk

    chain = pk.build_chain_from_urdf(path.read_bytes())
    return list(chain.get_joint_parameter_names())
