"""Property-based fuzzing of the URDF loader.

The bundled Panda URDF is mutated at random with lxml (an element or an attribute dropped, a
number made non-numeric, NaN, infinite, huge or negative, a link renamed so that references
dangle, a parent or child pointed at another link, a name duplicated, a bad joint type, a link's
``<inertial>`` removed, a mass set to zero, a ``<visual>``, ``<collision>`` or ``<material>``
added, complete or not, an inertia made near-singular or impossible at any scale, ...), one or
two mutations per file. Loading each file must end in one of two ways:

* it loads, every buffer of the model is finite (joint limits may be ±inf) and the joint-space
  inertia matrix at q = 0 is finite and positive definite; its only warnings are
  :class:`~torchvm.rigid.urdf.UrdfWarning`, at most one per link and one for visual elements,
  and ``strict=True`` refuses the file exactly when it warned; or
* it raises :class:`~torchvm.rigid.urdf.UrdfError` whose message names the file and a line
  (``path:NNN:``).

Any other exception (``KeyError``, ``AttributeError``, a parser's own error, ...) fails the test.
"""

from __future__ import annotations

import copy
import math
import re
import tempfile
import warnings
from pathlib import Path

import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lxml import etree

from torchvm.rigid import crba, load_robot
from torchvm.rigid.urdf import UrdfError, UrdfWarning, bundled_urdf

PANDA = etree.parse(str(bundled_urdf("panda")))

#: Attributes holding numbers (one or several, space separated).
NUMERIC = {
    "xyz", "rpy", "value", "ixx", "ixy", "ixz", "iyy", "iyz", "izz",
    "lower", "upper", "effort", "velocity", "size", "radius", "length", "scale", "rgba",
}
NOT_NUMBERS = ["abc", "", "1 2", "1 2 3 4", "1,0,0", "--1", "1e", "0x10", "1_0"]
BAD_JOINT_TYPES = ["", "screw", "ball", "floating", "planar", "Revolute", "fixed "]
MUTATIONS = [
    "drop_element", "drop_attribute", "not_a_number", "nan", "inf", "huge", "negative",
    "zero", "rename_link", "retarget_link", "duplicate_name", "bad_joint_type",
    "drop_inertial", "swap_limits", "add_visual", "near_singular_inertia",
]
#: Shapes of an added ``<geometry>`` (with their attributes), valid and not.
SHAPES = {"box": {"size": "0.1 0.2 0.3"}, "cylinder": {"radius": "0.05", "length": "0.2"}, "sphere": {"radius": "0.1"},
          "mesh": {"filename": "package://nowhere/meshes/link.dae", "scale": "1 1 1"}, "capsule": {"radius": "0.1"}}
#: Principal moments (times a scale) of near-singular and impossible inertias: rods, disks,
#: points, the triangle inequality's edge and beyond, small and large negative moments.
MOMENTS = [(0.0, 0.0, 1.0), (1e-12, 1e-12, 1.0), (0.5, 0.5, 1.0), (0.5, 0.5 - 1e-9, 1.0), (0.4, 0.5, 1.0),
           (1.0, 1.0, -1e-9), (1.0, 1.0, -1e-3), (0.0, 0.0, 0.0), (1e-300, 1e-300, 1e-300), (1.0, 1.0, 1.0)]


def _elements(root: etree._Element, tag: str | None = None) -> list[etree._Element]:
    """Elements below ``root`` (XML comments excluded), optionally only those named ``tag``."""
    return [e for e in root.iter(tag) if isinstance(e.tag, str) and e is not root]


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _number_slots(root: etree._Element) -> list[tuple[etree._Element, str, int]]:
    """Every number in the file as (element, attribute, index in the space-separated list)."""
    return [
        (e, attr, k)
        for e in _elements(root)
        for attr in sorted(e.attrib)
        if attr in NUMERIC
        for k, text in enumerate(e.get(attr).split())
        if _is_number(text)
    ]


def _set_number(el: etree._Element, attr: str, k: int, text: str) -> None:
    """Replace the ``k``-th number of attribute ``attr`` (if still there) by ``text``."""
    parts = el.get(attr, "").split()
    if k < len(parts):
        parts[k] = text
        el.set(attr, " ".join(parts))


@st.composite
def mutate_once(draw, root: etree._Element) -> str:
    """Apply one random mutation to ``root`` in place; return a description of it."""

    def pick(items: list):
        """One of ``items`` (None if there are none)."""
        return draw(st.sampled_from(items)) if items else None

    kind = draw(st.sampled_from(MUTATIONS))
    if kind == "drop_element":
        el = pick(_elements(root))
        if el is not None:
            el.getparent().remove(el)
            return f"drop <{el.tag}> (line {el.sourceline})"
    elif kind == "drop_attribute":
        el, attr = pick([(e, a) for e in [root, *_elements(root)] for a in sorted(e.attrib)]) or (None, None)
        if el is not None:
            del el.attrib[attr]
            return f"drop {attr!r} of <{el.tag}> (line {el.sourceline})"
    elif kind in ("not_a_number", "nan", "inf", "huge", "negative", "zero"):
        slot = pick(_number_slots(root))
        if slot is not None:
            el, attr, k = slot
            if kind == "not_a_number":
                el.set(attr, draw(st.sampled_from(NOT_NUMBERS)))
            else:
                old = float(el.get(attr).split()[k])
                text = {
                    "nan": draw(st.sampled_from(["nan", "NaN", "-nan"])),
                    "inf": draw(st.sampled_from(["inf", "-inf", "Infinity", "1e999"])),
                    "huge": draw(st.sampled_from(["1e300", "-1e300", "1.7e308"])),
                    "negative": repr(-abs(old) - draw(st.floats(1e-6, 1e3))),
                    "zero": "0",
                }[kind]
                _set_number(el, attr, k, text)
            return f"{kind}: {attr}={el.get(attr)!r} of <{el.tag}> (line {el.sourceline})"
    elif kind == "rename_link":
        el = pick(_elements(root, "link"))
        if el is not None:
            el.set("name", draw(st.sampled_from(["ghost", "link1", ""])))
            return f"rename link (line {el.sourceline}) to {el.get('name')!r}"
    elif kind == "retarget_link":
        el = pick(_elements(root, "parent") + _elements(root, "child"))
        names = [l.get("name") for l in _elements(root, "link") if l.get("name")]
        if el is not None and names:
            el.set("link", pick(names))
            return f"<{el.tag}> (line {el.sourceline}) -> {el.get('link')!r}"
    elif kind == "duplicate_name":
        tag = draw(st.sampled_from(["joint", "link"]))
        named = [e for e in _elements(root, tag) if e.get("name")]
        if len(named) >= 2:
            a, b = pick(named), pick(named)
            a.set("name", b.get("name"))
            return f"{tag} (line {a.sourceline}) renamed to {b.get('name')!r}"
    elif kind == "bad_joint_type":
        el = pick(_elements(root, "joint"))
        if el is not None:
            el.set("type", draw(st.sampled_from(BAD_JOINT_TYPES)))
            return f"joint (line {el.sourceline}) type {el.get('type')!r}"
    elif kind == "drop_inertial":
        el = pick(_elements(root, "inertial"))
        if el is not None:
            el.getparent().remove(el)
            return f"drop <inertial> (line {el.sourceline})"
    elif kind == "swap_limits":
        el = pick(_elements(root, "limit"))
        if el is not None and el.get("lower") is not None and el.get("upper") is not None:
            lower, upper = el.get("lower"), el.get("upper")
            el.set("lower", upper)
            el.set("upper", lower)
            return f"swap limits (line {el.sourceline})"
    elif kind == "add_visual":
        link = pick(_elements(root, "link"))
        if link is not None:
            return _add_visual(draw, root, link)
    elif kind == "near_singular_inertia":
        el = pick(_elements(root, "inertia"))
        if el is not None:
            moments = draw(st.sampled_from(MOMENTS))
            scale = 10.0 ** draw(st.integers(-12, 3))
            R = _rotation(draw(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4)))
            I = R @ torch.diag(torch.tensor(moments, dtype=torch.float64) * scale) @ R.T
            for (i, j), key in zip(((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)), ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")):
                el.set(key, repr(float(I[i, j])))
            return f"inertia (line {el.sourceline}) with moments {moments} x {scale:g}"
    return f"{kind}: nothing to mutate"


def _rotation(v: list[float]) -> torch.Tensor:
    """The rotation of the quaternion ``v`` (normalised; the identity for a zero one)."""
    w, x, y, z = (torch.tensor(v, dtype=torch.float64) / max(math.hypot(*v), 1e-12)).tolist()
    if math.hypot(w, x, y, z) == 0.0:
        return torch.eye(3, dtype=torch.float64)
    return torch.tensor([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ], dtype=torch.float64)


def _add_visual(draw, root: etree._Element, link: etree._Element) -> str:
    """Add a ``<visual>`` or ``<collision>`` to ``link`` (or a ``<material>`` to the robot), each
    part present or not: geometry, shape, its attributes, material name, colour, texture file."""
    maybe = lambda: draw(st.booleans())  # noqa: E731
    tag = draw(st.sampled_from(["visual", "collision", "material"]))
    el = etree.SubElement(root if tag == "material" else link, tag)
    if tag != "material":
        if maybe():
            etree.SubElement(el, "origin", xyz="0 0 0.1", rpy="0 0 0")
        if maybe():
            geometry = etree.SubElement(el, "geometry")
            for _ in range(draw(st.integers(0, 2))):
                shape = draw(st.sampled_from(sorted(SHAPES)))
                attrs = {k: v for k, v in SHAPES[shape].items() if maybe()}
                etree.SubElement(geometry, shape, attrs)
    material = el if tag == "material" else (etree.SubElement(el, "material") if maybe() else None)
    if material is not None:
        if maybe():
            material.set("name", draw(st.sampled_from(["", "grey"])))
        if maybe():
            etree.SubElement(material, "color", rgba=draw(st.sampled_from(["0.5 0.5 0.5 1", "1 0 0", "red"])))
        if maybe():
            texture = etree.SubElement(material, "texture")
            if maybe():
                texture.set("filename", "package://nowhere/t.png")
    return f"add <{tag}> to {('robot' if tag == 'material' else repr(link.get('name')))}: {etree.tostring(el).decode()}"


class Mutant:
    """A mutated Panda URDF: its XML and what was done to it (only that shows in reports)."""

    def __init__(self, xml: bytes, mutations: tuple[str, ...]):
        self.xml, self.mutations = xml, mutations

    def __repr__(self) -> str:
        return f"Mutant(mutations={list(self.mutations)})"


@st.composite
def mutated_panda(draw) -> Mutant:
    """The Panda URDF with one or two random mutations."""
    root = copy.deepcopy(PANDA.getroot())
    done = tuple(draw(mutate_once(root)) for _ in range(draw(st.integers(1, 2))))
    return Mutant(etree.tostring(root, xml_declaration=True, encoding="utf-8"), done)


def check_load(path: Path) -> None:
    """The property: a finite model with M(0) positive definite, or a located ``UrdfError``; the
    only warnings are UrdfWarnings (one per link at most, one for visual elements) and
    ``strict=True`` refuses exactly the files that warn."""
    try:
        with warnings.catch_warnings(record=True) as record:
            warnings.simplefilter("always")
            model = load_robot(path)
    except UrdfError as exc:
        assert re.search(re.escape(str(path)) + r":\d+:", str(exc)), f"no file:line in {exc}"
        return
    assert all(issubclass(w.category, UrdfWarning) for w in record), [str(w.message) for w in record]
    messages = [str(w.message) for w in record]
    links = [re.search(r":\d+: link '([^']*)' <inertia>", m).group(1) for m in messages if "<inertia>" in m]
    assert len(links) == len(set(links)), f"a link warned twice: {messages}"
    assert len(messages) - len(links) <= 1, f"more than one warning for visual elements: {messages}"
    if messages:
        try:
            load_robot(path, strict=True)
        except UrdfError as exc:
            assert "strict=True refuses" in str(exc) and re.search(re.escape(str(path)) + r":\d+:", str(exc)), str(exc)
        else:
            raise AssertionError(f"strict=True loads a file that warns: {messages}")
    for name, buf in model.named_buffers():
        if name not in ("lower", "upper"):
            assert torch.isfinite(buf).all(), f"buffer {name} is not finite"
    assert not torch.isnan(model.lower).any() and not torch.isnan(model.upper).any()
    assert bool((model.lower <= model.upper).all()), f"lower > upper limits: {model.lower} {model.upper}"
    if model.nq:
        M = crba(model, torch.zeros(model.nq, dtype=torch.float64))
        assert torch.isfinite(M).all()
        assert float(torch.linalg.eigvalsh(M).min()) > 0.0, "M(0) is not positive definite"


@settings(
    max_examples=300,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(mutated_panda())
def test_mutated_panda_loads_or_raises_urdf_error(mutant):
    # A fresh directory per example (pytest's tmp_path is shared by all examples of one test).
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "mutated.urdf"
        path.write_bytes(mutant.xml)
        check_load(path)


def test_unmutated_panda_loads(tmp_path):
    """The serialisation round trip alone changes nothing: the unmutated file loads."""
    path = tmp_path / "panda.urdf"
    path.write_bytes(etree.tostring(PANDA, xml_declaration=True, encoding="utf-8"))
    check_load(path)
    assert load_robot(path).nq == 7
