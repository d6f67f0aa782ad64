"""Loading robot models from URDF.

The file is first checked element by element in our own lxml pass, with the file, the line and
the element in every message. Three outcomes:

* **refused** (:class:`UrdfError`): what leaves the model or its dynamics undefined: malformed
  XML, missing or dangling names, unsupported joints, non-numeric or non-finite numbers, negative
  masses, and (in :meth:`UrdfTree.build`) a joint that moves no mass, i.e. a singular
  joint-space inertia matrix at q = 0, unless ``allow_singular=True``;
* **warned** (:class:`UrdfWarning`, the model loads): a link inertia that no rigid body can have
  (the principal moments violate the triangle inequality, negative moments included), once per
  link, naming the link and the fix; incomplete ``<visual>``/``<collision>``/``<material>``
  elements, at most once per file (they never affect the dynamics);
* with ``strict=True`` every warning is a :class:`UrdfError` instead.

Only the dynamics reach the parsers the project builds on: a copy of the file holding the links'
inertials and the joints is read, so visual and collision elements (meshes, ``package://`` paths,
textures) can never block loading. The kinematic tree and the order of ``q`` come from a
pytorch-kinematics chain, the numbers (joint origins and inertials, float64) from yourdfpy, matched
by name; pytorch-kinematics' own joint offsets are float32 and are not used. Whatever these
libraries might still raise is re-raised as a :class:`UrdfError` naming the file. Mimic joints are
loaded as independent joints (Pinocchio's default).
"""

from __future__ import annotations

import io
import math
import warnings
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Callable, TypeVar

import numpy as np
import torch
from lxml import etree

from .dynamics import crba
from .model import MOVING_JOINTS, Inertial, Joint, RigidBodyModel, build_model

__all__ = [
    "load_robot", "read_urdf", "UrdfTree", "UrdfError", "UrdfWarning", "bundled_urdf", "BUNDLED", "SINGULAR_RTOL",
    "INERTIA_RTOL",
]

BUNDLED = {"panda": "panda.urdf"}
_UNSUPPORTED = {"floating", "planar"}
_LIMITED = ("revolute", "prismatic")
_INERTIA_KEYS = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
#: Optional sub-elements of a joint: their numeric attributes, and whether each is required.
_JOINT_EXTRAS = {
    "dynamics": {"damping": False, "friction": False},
    "calibration": {"rising": False, "falling": False},
    "safety_controller": {"k_velocity": True, "k_position": False, "soft_lower_limit": False, "soft_upper_limit": False},
    "mimic": {"multiplier": False, "offset": False},
}
#: The shapes a ``<geometry>`` may hold, with their numeric attributes and how many numbers each.
_SHAPES = {"box": {"size": 3}, "cylinder": {"radius": 1, "length": 1}, "sphere": {"radius": 1}, "mesh": {}}
#: ``M(0)`` counts as singular when a diagonal entry or an eigenvalue is at most this times the
#: largest diagonal entry.
SINGULAR_RTOL = 1e-12
#: A link inertia violates the triangle inequality (or has a negative principal moment) when it
#: does so by more than this times its own largest principal moment (smaller: rounding).
INERTIA_RTOL = 1e-6
#: What the dynamics use of a ``<link>`` and a ``<joint>``, all that the parsers see: for each
#: element, its attributes and the sub-elements kept.
_DYNAMICS = {
    "link": (("name",), ("inertial",)),
    "inertial": ((), ("origin", "mass", "inertia")),
    "mass": (("value",), ()),
    "inertia": (_INERTIA_KEYS, ()),
    "joint": (("name", "type"), ("parent", "child", "origin", "axis", "limit")),
    "parent": (("link",), ()),
    "child": (("link",), ()),
    "origin": (("xyz", "rpy"), ()),
    "axis": (("xyz",), ()),
    "limit": (("lower", "upper", "effort", "velocity"), ()),
}

_T = TypeVar("_T")


class UrdfError(ValueError):
    """A malformed URDF file, or one whose model cannot be used. The message names the file and,
    where one element is the culprit, its line and the element
    (``robot.urdf:28: joint 'j1' <axis>: zero joint axis``)."""


class UrdfWarning(UserWarning):
    """A URDF that loads but holds something no physical robot has (an inertia violating the
    triangle inequality) or an incomplete visual element; the message names the file, the line,
    the element and the fix. ``strict=True`` turns each into a :class:`UrdfError`."""


def bundled_urdf(name: str) -> Path:
    """Path of a URDF bundled with torchvm (``"panda"``)."""
    if name not in BUNDLED:
        raise ValueError(f"unknown bundled robot {name!r}; bundled robots are {sorted(BUNDLED)}")
    return Path(str(resources.files("torchvm.rigid") / "data" / BUNDLED[name]))


@dataclass(frozen=True)
class UrdfTree:
    """What :func:`read_urdf` finds in a file: the root link, every joint, the link inertials,
    the order of the moving joints (pytorch-kinematics' chain order) and the line of each joint
    in the file (for error messages)."""

    path: Path
    name: str
    root: str
    joints: list[Joint]
    inertials: dict[str, Inertial]
    joint_order: list[str]
    joint_lines: dict[str, int] = field(default_factory=dict)

    def build(self, allow_singular: bool = False, floating_base: bool = False) -> RigidBodyModel:
        """Build the :class:`RigidBodyModel` (with ``floating_base``: the root link a free-flying
        base, joints in Pinocchio's order). Raises :class:`UrdfError` naming the joint (or the base)
        if the inertia matrix at the neutral configuration is not finite or, unless
        ``allow_singular``, not positive definite (some joint, or the base, moves no mass)."""
        order = None if floating_base else self.joint_order
        try:
            # Overflow (numbers near 1e300) makes M(0) non-finite, which is refused just below.
            with np.errstate(over="ignore", invalid="ignore"):
                model = build_model(self.root, self.joints, self.inertials, order, self.name, str(self.path),
                                    floating_base=floating_base)
        except ValueError as exc:
            raise UrdfError(str(exc)) from exc
        _check_mass_matrix(self, model, allow_singular)
        return model

    def where_joint(self, name: str) -> str:
        """``file:line: joint 'name'`` (without the line for a joint not read from the file)."""
        line = self.joint_lines.get(name)
        return f"{self.path}{'' if line is None else f':{line}'}: joint {name!r}"


def read_urdf(source: str | Path, *, strict: bool = False, balance_inertia: bool = False) -> UrdfTree:
    """Check and read a URDF (path or bundled name) without building the model; add joints or
    inertials to the result (e.g. a payload) and call ``.build()``. Errors, warnings and the
    options as :func:`load_robot` (the mass-matrix check happens in ``.build()``)."""
    if isinstance(source, str) and source in BUNDLED:
        path = bundled_urdf(source)
    else:
        path = Path(source)
    if not path.is_file():
        raise FileNotFoundError(f"URDF file not found: {path}")
    checked = _check_urdf(path)
    balanced = _report(path, checked, strict, balance_inertia)
    xml = _dynamics_only(checked.robot)
    joint_els, link_els = checked.joints, checked.links
    joints, inertials = _with_parser("yourdfpy", path, lambda: _read_numbers(xml, joint_els, link_els))
    for link, mean in balanced.items():
        inertials[link] = replace(inertials[link], inertia=mean * np.eye(3))
    # pytorch-kinematics cannot build a chain without joints; nothing then moves.
    order = _with_parser("pytorch-kinematics", path, lambda: _chain_joint_order(xml)) if joint_els else []
    moving = [j.name for j in joints if j.type != "fixed"]
    if sorted(order) != sorted(moving):
        raise UrdfError(f"{path}: pytorch-kinematics found joints {order}, the file has {moving}")
    lines = {el.get("name"): el.sourceline for el in joint_els}
    return UrdfTree(path, checked.name, checked.root, joints, inertials, order, lines)


def load_robot(
    source: str | Path,
    *,
    allow_singular: bool = False,
    strict: bool = False,
    balance_inertia: bool = False,
    floating_base: bool = False,
) -> RigidBodyModel:
    """Load a :class:`RigidBodyModel` from a URDF file path or a bundled name (``"panda"``), with
    a fixed base (the root link is the world), as ``pinocchio.buildModelFromUrdf`` does. A file
    without a moving joint gives a model with ``nq = 0``. Mimic joints are independent joints.

    ``floating_base=True``: the root link (with the links fixed to it) is a free-flying base, as
    ``pinocchio.buildModelFromUrdf(path, JointModelFreeFlyer())``: ``q = [p, quaternion (x, y, z,
    w), joints]``, ``v = [linear, angular (base axes), joints]``, the joints in Pinocchio's order
    (see :mod:`torchvm.rigid.model`).

    Raises ``FileNotFoundError`` for a missing file and :class:`UrdfError` (a ``ValueError``)
    naming the file, the line and the element for malformed XML, missing names, elements or
    attributes of links and joints, dangling or duplicate names, unsupported or unknown joint
    types (floating, planar), cycles or several roots, non-numeric or non-finite numbers, zero
    joint axes, lower > upper limits, negative masses, efforts or velocities, and for a model in
    which some joint moves no mass (the joint-space inertia matrix at q = 0 is singular; pass
    ``allow_singular=True`` to load such a model anyway).

    Warns (:class:`UrdfWarning`) and loads for a link inertia that no rigid body has (principal
    moments violating the triangle inequality, or negative, by more than ``INERTIA_RTOL`` of the
    link's largest moment), once per link, and for incomplete ``<visual>``, ``<collision>`` or
    ``<material>`` elements, once per file. ``strict=True`` refuses each of these instead.
    ``balance_inertia=True`` replaces such an inertia by the mean of its principal moments about
    every axis (MuJoCo's ``balanceinertia``), and says so.
    """
    tree = read_urdf(source, strict=strict, balance_inertia=balance_inertia)
    return tree.build(allow_singular=allow_singular, floating_base=floating_base)


def _report(path: Path, checked: "_Checked", strict: bool, balance_inertia: bool) -> dict[str, float]:
    """Warn about (or, with ``strict``, refuse) what the check found that leaves the dynamics
    defined. Returns the mean principal moment of each inertia to balance (``balance_inertia``)."""
    balanced = {}
    for link, (message, mean) in checked.bad_inertias.items():
        if strict:
            raise UrdfError(f"{message}; strict=True refuses it")
        if not balance_inertia:
            fix = "fix the <inertia>, or load with balance_inertia=True (every principal moment set to their mean)"
        elif mean < 0:
            raise UrdfError(f"{message}; balance_inertia=True cannot repair it: the mean principal moment {mean:.6g} is negative")
        else:
            fix = f"balance_inertia=True set every principal moment to their mean {mean:.6g}"
            balanced[link] = mean
        warnings.warn(f"{message}: no rigid body has these moments; {fix}", UrdfWarning, stacklevel=3)
    if checked.bad_visuals:
        first, more = checked.bad_visuals[0], len(checked.bad_visuals) - 1
        if strict:
            raise UrdfError(f"{first}; strict=True refuses incomplete visual, collision and material elements")
        warnings.warn(
            f"{path}: {len(checked.bad_visuals)} incomplete visual, collision or material element"
            f"{'s' if more else ''} ignored (they do not affect the dynamics); {first}"
            + (f"; and {more} more" if more else ""),
            UrdfWarning,
            stacklevel=3,
        )
    return balanced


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
    """Parse ``count`` finite numbers from attribute ``attr`` of ``el`` (inside ``owner``);
    ``default`` is used when the attribute is absent (``None``: the attribute is required)."""
    where = _where(path, owner, el)
    text = el.get(attr, default)
    if text is None:
        raise UrdfError(f"{where}: missing attribute {attr!r}")
    try:
        values = [float(t) for t in text.split()]
    except ValueError:
        raise UrdfError(f"{where}: attribute {attr}={text!r} is not a list of numbers") from None
    if len(values) != count:
        raise UrdfError(f"{where}: attribute {attr}={text!r} needs {count} number{'s' if count > 1 else ''}")
    if not all(math.isfinite(v) for v in values):
        raise UrdfError(f"{where}: attribute {attr}={text!r} has a non-finite number")
    return values


def _check_origin(path: Path, owner: etree._Element, el: etree._Element) -> None:
    """The optional ``<origin xyz rpy>`` of ``el``: three finite numbers each."""
    origin = el.find("origin")
    if origin is not None:
        _numbers(path, owner, origin, "xyz", 3, "0 0 0")
        _numbers(path, owner, origin, "rpy", 3, "0 0 0")


def _check_inertial(path: Path, link: etree._Element) -> tuple[str, float] | None:
    """The optional ``<inertial>`` of a link: origin, a non-negative mass and a finite inertia.
    Returns, for an inertia that no rigid body has (principal moments that are negative or
    violate the triangle inequality by more than ``INERTIA_RTOL`` of the largest one), what is
    wrong and the mean principal moment; else ``None``."""
    inertial = link.find("inertial")
    if inertial is None:
        return None
    _check_origin(path, link, inertial)
    mass_el = inertial.find("mass")
    if mass_el is None:
        raise UrdfError(f"{_where(path, link, inertial)}: <inertial> has no <mass>")
    (mass,) = _numbers(path, link, mass_el, "value", 1, None)
    if mass < 0:
        raise UrdfError(f"{_where(path, link, mass_el)}: negative mass {mass}")
    inertia_el = inertial.find("inertia")
    if inertia_el is None:
        raise UrdfError(f"{_where(path, link, inertial)}: <inertial> has no <inertia>")
    v = {k: _numbers(path, link, inertia_el, k, 1, None)[0] for k in _INERTIA_KEYS}
    I = np.array([[v["ixx"], v["ixy"], v["ixz"]], [v["ixy"], v["iyy"], v["iyz"]], [v["ixz"], v["iyz"], v["izz"]]])
    with np.errstate(all="ignore"):
        eig = np.linalg.eigvalsh(I)
    where = _where(path, link, inertia_el)
    if not np.isfinite(eig).all():
        raise UrdfError(f"{where}: inertia too large to use (eigenvalues {eig.tolist()})")
    tol = INERTIA_RTOL * float(np.abs(eig).max())
    moments = ", ".join(f"{e:.6g}" for e in eig)
    if eig[0] < -tol:
        return f"{where}: inertia is not positive semi-definite (principal moments {moments})", float(eig.mean())
    if eig[0] + eig[1] < eig[2] - tol:
        return (
            f"{where}: inertia violates the triangle inequality "
            f"(principal moments {moments}: {eig[0]:.6g} + {eig[1]:.6g} < {eig[2]:.6g})",
            float(eig.mean()),
        )
    return None


def _check_material(path: Path, owner: etree._Element, material: etree._Element) -> None:
    """A ``<material>``: a name, an optional ``<color rgba>`` and ``<texture filename>``."""
    if not material.get("name"):
        raise UrdfError(f"{_where(path, owner, material)}: material without a name")
    color, texture = material.find("color"), material.find("texture")
    if color is not None:
        _numbers(path, owner, color, "rgba", 4, None)
    if texture is not None and not texture.get("filename"):
        raise UrdfError(f"{_where(path, owner, texture)}: missing attribute 'filename'")


def _check_shape(path: Path, link: etree._Element, el: etree._Element) -> None:
    """A ``<visual>`` or ``<collision>``: origin, one shape in ``<geometry>``, a material."""
    _check_origin(path, link, el)
    geometry = el.find("geometry")
    if geometry is None:
        raise UrdfError(f"{_where(path, link, el)}: missing <geometry>")
    shapes = [s for s in geometry if isinstance(s.tag, str)]
    if len(shapes) != 1 or shapes[0].tag not in _SHAPES:
        raise UrdfError(
            f"{_where(path, link, geometry)}: needs one of <{'>, <'.join(_SHAPES)}>, has {[s.tag for s in shapes]}"
        )
    shape = shapes[0]
    for attr, count in _SHAPES[shape.tag].items():
        _numbers(path, link, shape, attr, count, None)
    if shape.tag == "mesh":
        if not shape.get("filename"):
            raise UrdfError(f"{_where(path, link, shape)}: missing attribute 'filename'")
        if shape.get("scale") is not None:
            _numbers(path, link, shape, "scale", 3, None)
    material = el.find("material")
    if material is not None:
        _check_material(path, link, material)


def _check_links(path: Path, robot: etree._Element) -> tuple[list[etree._Element], dict[str, tuple[str, float]], list[str]]:
    """Every ``<link>``: a unique name, its inertial, visuals and collisions. Returns the links,
    the inertias no rigid body has (link -> what is wrong, mean principal moment) and what is
    wrong with incomplete visuals and collisions."""
    links, seen = robot.findall("link"), set()
    if not links:
        raise UrdfError(f"{_where(path, robot)}: the robot has no <link>")
    bad_inertias, bad_visuals = {}, []
    for link in links:
        name = link.get("name")
        if not name:
            raise UrdfError(f"{_where(path, link)}: link without a name")
        if name in seen:
            raise UrdfError(f"{_where(path, link)}: duplicate link name")
        seen.add(name)
        bad = _check_inertial(path, link)
        if bad is not None:
            bad_inertias[name] = bad
        for el in link.findall("visual") + link.findall("collision"):
            bad_visuals += _visual_problem(_check_shape, path, link, el)
    return links, bad_inertias, bad_visuals


def _visual_problem(check: Callable[..., None], *args) -> list[str]:
    """What ``check(*args)`` of a visual-only element refuses (``[]`` if nothing)."""
    try:
        check(*args)
    except UrdfError as exc:
        return [str(exc)]
    return []


def _check_joint(path: Path, j: etree._Element, link_names: set[str]) -> None:
    """One ``<joint>``: its type, parent and child links, origin, axis, limits and the numbers
    of its optional sub-elements."""
    jtype = j.get("type")
    if jtype in _UNSUPPORTED:
        raise UrdfError(
            f"{_where(path, j)}: unsupported joint type {jtype!r} (supported: revolute, continuous, prismatic, fixed)"
        )
    if jtype not in MOVING_JOINTS + ("fixed",):
        raise UrdfError(f"{_where(path, j)}: unknown joint type {jtype!r}")
    for tag in ("parent", "child"):
        el = j.find(tag)
        if el is None:
            raise UrdfError(f"{_where(path, j)}: missing <{tag}>")
        if el.get("link") is None:
            raise UrdfError(f"{_where(path, j, el)}: missing attribute 'link'")
        if el.get("link") not in link_names:
            raise UrdfError(f"{_where(path, j, el)}: names unknown link {el.get('link')!r}")
    _check_origin(path, j, j)
    axis = j.find("axis")
    if axis is not None:
        a = _numbers(path, j, axis, "xyz", 3, None)
        if jtype != "fixed" and math.hypot(*a) < 1e-12:
            raise UrdfError(f"{_where(path, j, axis)}: zero joint axis")
    limit = j.find("limit")
    if limit is None and jtype in _LIMITED:
        raise UrdfError(f"{_where(path, j)}: a {jtype} joint needs a <limit>")
    if limit is not None:
        (lower,), (upper,) = (_numbers(path, j, limit, attr, 1, "0") for attr in ("lower", "upper"))
        for attr in ("effort", "velocity"):
            (value,) = _numbers(path, j, limit, attr, 1, None)
            if value < 0:
                raise UrdfError(f"{_where(path, j, limit)}: negative {attr} {value}")
        if jtype in _LIMITED and lower > upper:
            raise UrdfError(f"{_where(path, j, limit)}: lower limit {lower} > upper limit {upper}")
    for tag, attrs in _JOINT_EXTRAS.items():
        el = j.find(tag)
        for attr, required in attrs.items() if el is not None else ():
            _numbers(path, j, el, attr, 1, None if required else "0")
    mimic = j.find("mimic")
    if mimic is not None and not mimic.get("joint"):
        raise UrdfError(f"{_where(path, j, mimic)}: missing attribute 'joint'")


def _check_tree(path: Path, robot: etree._Element, links: list[etree._Element], joints: list[etree._Element]) -> str:
    """The links and joints form one tree: one parent per link, one root, no cycle. Returns the
    root link's name."""
    child_of: dict[str, etree._Element] = {}
    for j in joints:
        child = j.find("child").get("link")
        if child in child_of:
            raise UrdfError(f"{_where(path, j)}: link {child!r} already has parent joint {child_of[child].get('name')!r}")
        child_of[child] = j
    roots = [link for link in links if link.get("name") not in child_of]
    if not roots:
        raise UrdfError(f"{_where(path, robot)}: no root link: every link is the child of a joint (a cycle)")
    if len(roots) > 1:
        names = [r.get("name") for r in roots]
        raise UrdfError(f"{_where(path, roots[1])}: several root links {names}; a robot must be one tree")
    # With one root and one parent per link, a link unreachable from the root lies on a cycle.
    root = roots[0].get("name")
    kids: dict[str, list[str]] = {}
    for child, j in child_of.items():
        kids.setdefault(j.find("parent").get("link"), []).append(child)
    reach, stack = {root}, [root]
    while stack:
        for child in kids.get(stack.pop(), []):
            reach.add(child)
            stack.append(child)
    cycle = [link.get("name") for link in links if link.get("name") not in reach]
    if cycle:
        raise UrdfError(
            f"{_where(path, child_of[cycle[0]])}: links {sorted(cycle)} form a cycle (not reachable from the root {root!r})"
        )
    return root


@dataclass(frozen=True)
class _Checked:
    """What :func:`_check_urdf` finds: the ``<robot>``, its name and root link, the ``<link>``
    and ``<joint>`` elements; the inertias no rigid body has (link -> what is wrong, mean
    principal moment) and what is wrong with incomplete visual elements, in file order."""

    robot: etree._Element
    name: str
    root: str
    links: list[etree._Element]
    joints: list[etree._Element]
    bad_inertias: dict[str, tuple[str, float]]
    bad_visuals: list[str]


def _check_urdf(path: Path) -> _Checked:
    """Check the whole file before any parser sees it; raises :class:`UrdfError` for the first
    problem that leaves the model undefined."""
    try:
        robot = etree.parse(str(path)).getroot()
    except etree.XMLSyntaxError as e:
        raise UrdfError(f"{path}:{e.lineno}: malformed XML: {e.msg}") from None
    if robot.tag != "robot":
        raise UrdfError(f"{_where(path, robot)}: the root element must be <robot>")
    if robot.get("name") is None:
        raise UrdfError(f"{_where(path, robot)}: missing attribute 'name'")
    links, bad_inertias, bad_visuals = _check_links(path, robot)
    link_names = {link.get("name") for link in links}
    joints, seen = robot.findall("joint"), set()
    for j in joints:
        if not j.get("name"):
            raise UrdfError(f"{_where(path, j)}: joint without a name")
        if j.get("name") in seen:
            raise UrdfError(f"{_where(path, j)}: duplicate joint name")
        seen.add(j.get("name"))
        _check_joint(path, j, link_names)
    for material in robot.findall("material"):
        bad_visuals += _visual_problem(_check_material, path, material, material)
    root = _check_tree(path, robot, links, joints)
    return _Checked(robot, robot.get("name") or path.stem, root, links, joints, bad_inertias, bad_visuals)


def _dynamics_only(robot: etree._Element) -> bytes:
    """The part of the file the dynamics use, for the parsers (``_DYNAMICS``: the links'
    inertials, the joints' links, origins, axes and limits), in file order; visual and collision
    elements, transmissions, gazebo tags and unknown attributes are left out."""

    def copy(el: etree._Element, parent: etree._Element) -> None:
        attrs, children = _DYNAMICS[el.tag]
        out = etree.SubElement(parent, el.tag, {k: el.get(k) for k in attrs if el.get(k) is not None})
        for child in el:
            if child.tag in children:
                copy(child, out)

    out = etree.Element("robot", name=robot.get("name"))
    for el in robot:
        if el.tag in ("link", "joint"):
            copy(el, out)
    return etree.tostring(out, xml_declaration=True, encoding="utf-8")


def _check_mass_matrix(tree: UrdfTree, model: RigidBodyModel, allow_singular: bool) -> None:
    """Refuse a model whose joint-space inertia matrix M at q = 0 is not finite, or (unless
    ``allow_singular``) not positive definite: a diagonal entry or an eigenvalue at most
    ``SINGULAR_RTOL`` times the largest diagonal entry. Names the joint that moves no mass (for an
    eigenvalue, the joint with the largest share of its eigenvector)."""
    if model.nq == 0:
        return
    q = torch.zeros(model.nq, dtype=torch.float64)
    if model.floating:
        q[6] = 1.0  # the identity orientation
    M = crba(model, q)
    names = (["the floating base"] * 6 if model.floating else []) + model.joint_names

    def where_row(i: int) -> str:
        return f"{tree.path}: {names[i]}" if model.floating and i < 6 else tree.where_joint(names[i])

    bad_rows = (~torch.isfinite(M).all(dim=1)).nonzero()
    if len(bad_rows):
        where = where_row(int(bad_rows[0]))
        raise UrdfError(f"{where}: the joint-space inertia matrix at q = 0 is not finite (numbers too large?)")
    if allow_singular:
        return
    hint = "give the links it moves an <inertial> with mass, or load with allow_singular=True"
    diag = M.diagonal()
    tol = SINGULAR_RTOL * float(diag.max())
    i = int(diag.argmin())
    if not float(diag[i]) > tol:
        raise UrdfError(
            f"{where_row(i)}: moves no mass: M[{i},{i}] = {float(diag[i]):.3g} at q = 0 "
            f"(the joint-space inertia matrix is singular); {hint}"
        )
    eigval, eigvec = torch.linalg.eigh(M)
    if not float(eigval[0]) > tol:
        i = int(eigvec[:, 0].abs().argmax())
        raise UrdfError(
            f"{where_row(i)}: the joint-space inertia matrix at q = 0 is not positive "
            f"definite (smallest eigenvalue {float(eigval[0]):.3g}, largest diagonal entry {float(diag.max()):.3g}): "
            f"a motion mostly of this joint moves no mass; {hint}"
        )


# --------------------------------------------------------------------------------------------
# Reading the numbers


def _with_parser(library: str, path: Path, read: Callable[[], _T]) -> _T:
    """``read()``, with anything it raises re-raised as a :class:`UrdfError` naming the file
    (defensive: the checks above should leave nothing for the parsers to refuse)."""
    try:
        return read()
    except Exception as exc:
        raise UrdfError(f"{path}: {library} could not read the file: {type(exc).__name__}: {exc}") from exc


def _read_numbers(xml: bytes, joint_els, link_els) -> tuple[list[Joint], dict[str, Inertial]]:
    """Joints and link inertials (float64) as yourdfpy reads them from the dynamics-only ``xml``,
    in file order."""
    import yourdfpy

    urdf = yourdfpy.URDF.load(io.BytesIO(xml), build_scene_graph=False, load_meshes=False)
    joints = []
    for el in joint_els:
        j = urdf.joint_map[el.get("name")]
        origin = np.eye(4) if j.origin is None else np.asarray(j.origin, dtype=float)
        axis = np.array([1.0, 0.0, 0.0]) if j.axis is None else np.asarray(j.axis, dtype=float)
        if np.abs(axis).max() > 0:  # scaled so that normalising it cannot overflow
            axis = axis / np.abs(axis).max()
        lower, upper, effort = -math.inf, math.inf, math.inf
        if j.limit is not None:  # URDF: an absent lower or upper limit is 0
            lower, upper = float(j.limit.lower or 0.0), float(j.limit.upper or 0.0)
            effort = float(j.limit.effort) if j.limit.effort is not None else math.inf
        joints.append(
            Joint(
                name=j.name,
                type=j.type,
                parent=j.parent,
                child=j.child,
                origin=origin,
                axis=tuple(float(a) for a in axis),
                lower=lower,
                upper=upper,
                effort=effort,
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


def _chain_joint_order(xml: bytes) -> list[str]:
    """Order of the moving joints in pytorch-kinematics' chain (depth-first) of ``xml``."""
    import pytorch_kinematics as pk

    chain = pk.build_chain_from_urdf(xml)
    return list(chain.get_joint_parameter_names())
