"""An identified plant on disk: ``plant.json`` (every parameter with its standard error) and
``robot.urdf`` (the robot with the identified inertials), in one folder.

``plant.json``::

    {"format": "torchvm.identify.Plant/1", "robot": "<the file name of the URDF it was identified on>", "urdf": "robot.urdf",
     "flange": "link8", "friction": "coulomb",
     "bodies":  {link: {"m": {"value", "std", "identifiable"}, "h_x": ..., ...}},   (π of each moving body)
     "payload": {"m": {...}, ...} | null,                                          (in the flange frame)
     "joints":  {joint: {"viscous": {...}, "coulomb": ..., "smoothing", "offset", "armature", "lag", "delay"}},
     "sigmoid": {joint: [φ₁, φ₂, φ₃]} | null,
     "identifiability": {...}, "fit": {...}}

A standard error is ``null`` where the data could not identify the parameter on its own (its
value then comes from the prior: the nominal model). ``robot.urdf`` is the original file with every
moving body's identified inertia on its link (its fixed children's inertials removed, since they
are merged into it), the payload as a link ``payload`` fixed to the flange, and each moving joint's
viscous and Coulomb friction as ``<dynamics damping friction>`` (armature, offset, smoothing, lag
and delay are in ``plant.json`` only). Pinocchio loads it and computes the identified model's
inverse dynamics (the tests check it).

:func:`load_plant` reads a folder back (the kinematics from its ``robot.urdf``); it refuses, naming
the file and the key, a missing key, a value that is not finite or a body that is not physically
consistent. Writes are atomic.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
from torch import Tensor

from ..io import finite_or_null, write_atomic
from ..rigid.model import RigidBodyModel
from ..rigid.regressor import PARAMETER_NAMES, inertias_of
from ..rigid.urdf import load_robot
from ..plant import JOINT_FIELDS, Plant

__all__ = ["save_plant", "load_plant", "write_urdf", "PlantFileError", "PLANT_FILE", "FORMAT"]

PLANT_FILE = "plant.json"
URDF_FILE = "robot.urdf"
FORMAT = "torchvm.identify.Plant/1"


class PlantFileError(ValueError):
    """A ``plant.json`` that cannot be read: the message names the file and the key."""


def _entry(value: float, std: float | None, identifiable: bool | None = None) -> dict:
    out = {"value": float(value), "std": None if std is None or not math.isfinite(std) else float(std)}
    if identifiable is not None:
        out["identifiable"] = bool(identifiable)
    return out


def save_plant(folder: str | Path, plant: Plant, source_urdf: str | Path, std: dict | None = None,
               identifiable: dict | None = None, extra: dict | None = None) -> dict[str, Path]:
    """Write ``plant.json`` and ``robot.urdf`` into ``folder``; returns their paths.

    ``std``: standard errors ``{"arm": (n, 10), "payload": (10,), joint field: (n,)}`` (missing or
    nan: not identified); ``identifiable``: ``{"arm": (n, 10) bool, "payload": (10,) bool}``;
    ``extra``: more keys (identifiability, fit statistics)."""
    folder = Path(folder)
    std, identifiable = std or {}, identifiable or {}
    robot = plant.robot
    nan = lambda shape: torch.full(shape, math.nan)  # noqa: E731
    arm_std = std.get("arm", nan((plant.nq, 10)))
    arm_id = identifiable.get("arm", torch.isfinite(arm_std))
    bodies = {link: {p: _entry(plant.arm[i, k], float(arm_std[i, k]), bool(arm_id[i, k])) for k, p in enumerate(PARAMETER_NAMES)}
              for i, link in enumerate(robot.body_names)}
    payload = None
    if plant.payload is not None:
        p_std = std.get("payload", nan((10,)))
        p_id = identifiable.get("payload", torch.isfinite(p_std))
        payload = {p: _entry(plant.payload[k], float(p_std[k]), bool(p_id[k])) for k, p in enumerate(PARAMETER_NAMES)}
    joints = {}
    for j, name in enumerate(robot.joint_names):
        joints[name] = {f: _entry(getattr(plant, f)[j], float(std.get(f, nan((plant.nq,)))[j])) for f in JOINT_FIELDS}
    doc = {"format": FORMAT, "robot": Path(source_urdf).name, "urdf": URDF_FILE, "flange": plant.flange,
           "friction": plant.friction, "joint_order": list(robot.joint_names), "bodies": bodies, "payload": payload,
           "joints": joints,
           "sigmoid": None if plant.sigmoid is None else {n: plant.sigmoid[j].tolist() for j, n in enumerate(robot.joint_names)},
           **(extra or {})}
    text = json.dumps(finite_or_null(doc), indent=2, allow_nan=False) + "\n"
    urdf = write_urdf(plant, source_urdf)
    write_atomic(folder / URDF_FILE, urdf.encode())
    write_atomic(folder / PLANT_FILE, text.encode())
    return {"plant": folder / PLANT_FILE, "urdf": folder / URDF_FILE}


def write_urdf(plant: Plant, source_urdf: str | Path) -> str:
    """The text of ``source_urdf`` with the plant's inertials and friction (module docstring)."""
    from lxml import etree

    root = etree.parse(str(source_urdf)).getroot()
    robot = plant.robot
    links = {el.get("name"): el for el in root.findall("link")}
    inertias = inertias_of(plant.arm)
    carried = {robot.body_names[i]: i for i in range(robot.nq)}
    for name, index in ((n, robot.link_index(n)) for n in robot.link_names):
        body = robot.link_body[index]
        if body < 0 or name in carried:
            continue
        for old in links[name].findall("inertial"):  # merged into its body: the body's inertia holds it
            links[name].remove(old)
    for link, i in carried.items():
        _set_inertial(links[link], float(inertias.mass[i]), inertias.com[i], inertias.inertia[i])
    if plant.payload is not None:
        m, c, I = inertias_of(plant.payload[None])
        link = etree.SubElement(root, "link", name="payload")
        _set_inertial(link, float(m[0]), c[0], I[0])
        joint = etree.SubElement(root, "joint", name="payload_joint", type="fixed")
        etree.SubElement(joint, "parent", link=plant.flange)
        etree.SubElement(joint, "child", link="payload")
        etree.SubElement(joint, "origin", xyz="0 0 0", rpy="0 0 0")
    joints = {el.get("name"): el for el in root.findall("joint")}
    for j, name in enumerate(robot.joint_names):
        el = joints[name]
        for old in el.findall("dynamics"):
            el.remove(old)
        etree.SubElement(el, "dynamics", damping=repr(float(plant.viscous[j])), friction=repr(float(plant.coulomb[j])))
    etree.indent(root, space="  ")
    return etree.tostring(root, xml_declaration=True, encoding="utf-8", pretty_print=True).decode()


def _set_inertial(link, mass: float, com: Tensor, inertia: Tensor) -> None:
    from lxml import etree

    for old in link.findall("inertial"):
        link.remove(old)
    el = etree.Element("inertial")
    etree.SubElement(el, "origin", xyz=" ".join(repr(float(x)) for x in com), rpy="0 0 0")
    etree.SubElement(el, "mass", value=repr(mass))
    I = inertia
    etree.SubElement(el, "inertia", ixx=repr(float(I[0, 0])), ixy=repr(float(I[0, 1])), ixz=repr(float(I[0, 2])),
                     iyy=repr(float(I[1, 1])), iyz=repr(float(I[1, 2])), izz=repr(float(I[2, 2])))
    link.insert(0, el)


def _number(file: Path, key: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise PlantFileError(f"{file}: key {key!r}: must be a finite number, got {value!r:.60}")
    return float(value)


def _value(file: Path, key: str, entry) -> float:
    if not isinstance(entry, dict) or "value" not in entry:
        raise PlantFileError(f"{file}: key {key!r}: missing (an object with 'value' and 'std')")
    return _number(file, f"{key}.value", entry["value"])


def load_plant(folder: str | Path, robot: RigidBodyModel | None = None) -> tuple[Plant, dict]:
    """``(plant, document)`` of an identified plant folder (or its ``plant.json``). ``robot``: the
    kinematic model to put it on (default: the folder's ``robot.urdf``); it must have the file's
    joints and bodies. Raises ``FileNotFoundError`` or :class:`PlantFileError`."""
    folder = Path(folder)
    file = folder / PLANT_FILE if folder.is_dir() else folder
    if not file.is_file():
        raise FileNotFoundError(f"{file}: no such file (an identified plant folder or its {PLANT_FILE})")
    try:
        doc = json.loads(file.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise PlantFileError(f"{file}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise PlantFileError(f"{file}: key 'format': expected {FORMAT!r}, got {doc.get('format') if isinstance(doc, dict) else doc!r:.60}")
    if robot is None:
        urdf = file.with_name(doc.get("urdf") or URDF_FILE)
        robot = load_robot(urdf)
    for key in ("bodies", "joints"):
        if not isinstance(doc.get(key), dict):
            raise PlantFileError(f"{file}: key {key!r}: missing (an object)")
    arm = torch.zeros(robot.nq, 10, dtype=torch.float64)
    for i, link in enumerate(robot.body_names):
        entry = doc["bodies"].get(link)
        if not isinstance(entry, dict):
            raise PlantFileError(f"{file}: key 'bodies.{link}': missing (the robot's body {link!r})")
        for k, p in enumerate(PARAMETER_NAMES):
            arm[i, k] = _value(file, f"bodies.{link}.{p}", entry.get(p))
    payload = None
    if doc.get("payload") is not None:
        if not isinstance(doc["payload"], dict):
            raise PlantFileError(f"{file}: key 'payload': must be an object or null")
        payload = torch.tensor([_value(file, f"payload.{p}", doc["payload"].get(p)) for p in PARAMETER_NAMES],
                               dtype=torch.float64)
    values = {f: torch.zeros(robot.nq, dtype=torch.float64) for f in JOINT_FIELDS}
    for j, name in enumerate(robot.joint_names):
        entry = doc["joints"].get(name)
        if not isinstance(entry, dict):
            raise PlantFileError(f"{file}: key 'joints.{name}': missing (the robot's joint {name!r})")
        for f in JOINT_FIELDS:
            values[f][j] = _value(file, f"joints.{name}.{f}", entry.get(f))
    sigmoid = None
    if doc.get("sigmoid") is not None:
        try:
            sigmoid = torch.tensor([doc["sigmoid"][n] for n in robot.joint_names], dtype=torch.float64)
        except (KeyError, TypeError, ValueError) as exc:
            raise PlantFileError(f"{file}: key 'sigmoid': one [φ₁, φ₂, φ₃] per joint ({exc})") from None
    flange = doc.get("flange") if payload is not None else None
    try:
        plant = Plant(robot, arm, payload, flange, friction=doc.get("friction", "coulomb"), sigmoid=sigmoid, **values)
    except (ValueError, KeyError) as exc:
        raise PlantFileError(f"{file}: {exc}") from None
    return plant, doc

