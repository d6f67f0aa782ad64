"""Every bad-input case of the URDF loader raises a ``UrdfError`` naming the file, the line and
the culprit."""

import re
from pathlib import Path

import pytest

import torchvm
from torchvm.rigid.urdf import UrdfError

GOOD = """<?xml version="1.0"?>
<robot name="two">
  <link name="base"/>
  <link name="a">
    <inertial><origin xyz="0 0 0.1" rpy="0 0 0"/><mass value="{mass}"/>
      <inertia ixx="{ixx}" ixy="{ixy}" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <link name="b">
    <inertial><mass value="1.0"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>
  </link>
  <joint name="j1" type="{jtype}">
    <parent link="base"/><child link="a"/><origin xyz="0 0 {z}" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  <joint name="j2" type="revolute">
    <parent link="{j2parent}"/><child link="b"/><origin xyz="0.1 0 0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
  {extra}
</robot>
"""
DEFAULTS = dict(mass="1.0", ixx="0.01", ixy="0", jtype="revolute", z="0.2", j2parent="a", extra="")


def write(tmp_path: Path, text: str | None = None, **changes) -> Path:
    path = tmp_path / "robot.urdf"
    path.write_text(text if text is not None else GOOD.format(**{**DEFAULTS, **changes}))
    return path


def test_good_file_loads(tmp_path):
    model = torchvm.load_robot(write(tmp_path))
    assert model.joint_names == ["j1", "j2"]
    assert model.link_names == ["base", "a", "b"]


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nowhere.urdf"):
        torchvm.load_robot(tmp_path / "nowhere.urdf")


def test_unknown_bundled_name_is_a_missing_file():
    with pytest.raises(FileNotFoundError, match="pandaa"):
        torchvm.load_robot("pandaa")


@pytest.mark.parametrize(
    "changes, pattern",
    [
        (dict(jtype="floating"), r"robot.urdf:\d+: joint 'j1': unsupported joint type 'floating'"),
        (dict(jtype="planar"), r"robot.urdf:\d+: joint 'j1': unsupported joint type 'planar'"),
        (dict(jtype="screw"), r"robot.urdf:\d+: joint 'j1': unknown joint type 'screw'"),
        (dict(mass="-1.0"), r"robot.urdf:\d+: link 'a' <mass>: negative mass -1.0"),
        (dict(ixx="-0.01"), r"link 'a' <inertia>: inertia is not positive semi-definite"),
        (dict(ixx="0.05"), r"link 'a' <inertia>: inertia violates the triangle inequality"),
        (dict(mass="nan"), r"link 'a'.*non-finite"),
        (dict(z="inf"), r"joint 'j1'.*attribute xyz='0 0 inf' has a non-finite number"),
        (dict(z="abc"), r"joint 'j1'.*is not a list of numbers"),
        (dict(j2parent="ghost"), r"robot.urdf:\d+: joint 'j2' <parent>: names unknown link 'ghost'"),
    ],
)
def test_bad_elements(tmp_path, changes, pattern):
    with pytest.raises(UrdfError, match=pattern):
        torchvm.load_robot(write(tmp_path, **changes))


def test_malformed_xml(tmp_path):
    path = write(tmp_path, text="<robot name='x'><link name='a'></robot>")
    with pytest.raises(UrdfError, match=r"robot.urdf:1: malformed XML"):
        torchvm.load_robot(path)


def test_several_roots(tmp_path):
    extra = '<link name="island"/>'
    with pytest.raises(UrdfError, match=r"robot.urdf:\d+: link 'island': several root links \['base', 'island'\]"):
        torchvm.load_robot(write(tmp_path, extra=extra))


def test_cycle(tmp_path):
    # a <- b closes the loop a -> b -> a; base stays the only root candidate... but a gets 2 parents,
    # so make the cycle among links without another parent: c -> d -> c.
    extra = """<link name="c"/><link name="d"/>
      <joint name="j3" type="fixed"><parent link="c"/><child link="d"/></joint>
      <joint name="j4" type="fixed"><parent link="d"/><child link="c"/></joint>"""
    with pytest.raises(UrdfError, match=r"robot.urdf:\d+: joint 'j\d': links \['c', 'd'\] form a cycle"):
        torchvm.load_robot(write(tmp_path, extra=extra))


def test_two_parents(tmp_path):
    extra = '<joint name="j3" type="fixed"><parent link="base"/><child link="b"/></joint>'
    with pytest.raises(UrdfError, match=r"robot.urdf:\d+: joint 'j3': link 'b' already has parent joint 'j2'"):
        torchvm.load_robot(write(tmp_path, extra=extra))


def test_zero_axis(tmp_path):
    text = GOOD.format(**DEFAULTS).replace('<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>')
    with pytest.raises(UrdfError, match=r"robot.urdf:\d+: joint 'j2' <axis>: zero joint axis"):
        torchvm.load_robot(write(tmp_path, text=text))


def test_shape_errors_name_the_model():
    import torch

    model = torchvm.load_robot("panda")
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 7\) for model 'panda'"):
        torchvm.crba(model, torch.zeros(6, dtype=torch.float64))
    with pytest.raises(KeyError, match="has no link 'hand'"):
        torchvm.point_jacobian(model, torch.zeros(7, dtype=torch.float64), "hand")


def test_urdf_error_is_a_value_error():
    assert issubclass(UrdfError, ValueError)


@pytest.mark.parametrize(
    "old, new, pattern",
    [
        ('<robot name="two">', "<robot>", r"robot.urdf:2: robot: missing attribute 'name'"),
        ('<joint name="j2" type="revolute">', '<joint type="revolute">', r"robot.urdf:\d+: joint: joint without a name"),
        ('<joint name="j2"', '<joint name="j1"', r"robot.urdf:\d+: joint 'j1': duplicate joint name"),
        ('<link name="b">', '<link name="a">', r"robot.urdf:\d+: link 'a': duplicate link name"),
        ('<parent link="a"/>', "", r"robot.urdf:\d+: joint 'j2': missing <parent>"),
        ('<child link="b"/>', "<child/>", r"robot.urdf:\d+: joint 'j2' <child>: missing attribute 'link'"),
        ('<axis xyz="0 1 0"/>', "<axis/>", r"robot.urdf:\d+: joint 'j2' <axis>: missing attribute 'xyz'"),
        ('<axis xyz="0 1 0"/>', '<axis xyz="0 1"/>', r"joint 'j2' <axis>: attribute xyz='0 1' needs 3 numbers"),
        ('effort="1" ', "", r"robot.urdf:\d+: joint 'j1' <limit>: missing attribute 'effort'"),
        ('velocity="1"', 'velocity="-1"', r"robot.urdf:\d+: joint 'j1' <limit>: negative velocity -1.0"),
        ('lower="-1" upper="1"', 'lower="1" upper="-1"', r"joint 'j1' <limit>: lower limit 1.0 > upper limit -1.0"),
        ('<limit lower="-1" upper="1" effort="1" velocity="1"/>', "", r"joint 'j1': a revolute joint needs a <limit>"),
        ('ixy="0" ', "", r"robot.urdf:\d+: link 'a' <inertia>: missing attribute 'ixy'"),
        ('<mass value="1.0"/>', "", r"robot.urdf:\d+: link 'a' <inertial>: <inertial> has no <mass>"),
        ('<mass value="1.0"/>', '<mass value="heavy"/>', r"link 'a' <mass>: attribute value='heavy' is not a list"),
        (
            '<link name="base"/>',
            '<link name="base"><visual><origin xyz="0 0 0"/></visual></link>',
            r"robot.urdf:\d+: link 'base' <visual>: missing <geometry>",
        ),
        (
            '<link name="base"/>',
            '<link name="base"><collision><geometry><box size="1 2"/></geometry></collision></link>',
            r"robot.urdf:\d+: link 'base' <box>: attribute size='1 2' needs 3 numbers",
        ),
        (
            '<link name="base"/>',
            '<link name="base"><visual><geometry><sphere radius="1"/></geometry><material/></visual></link>',
            r"robot.urdf:\d+: link 'base' <material>: material without a name",
        ),
    ],
)
def test_bad_text(tmp_path, old, new, pattern):
    """Malformed files are refused by our own check, before yourdfpy or pytorch-kinematics see them."""
    text = GOOD.format(**DEFAULTS)
    assert old in text
    with pytest.raises(UrdfError, match=pattern):
        torchvm.load_robot(write(tmp_path, text=text.replace(old, new, 1)))


def test_no_links(tmp_path):
    with pytest.raises(UrdfError, match=r"robot.urdf:1: robot 'x': the robot has no <link>"):
        torchvm.load_robot(write(tmp_path, text='<robot name="x"/>'))


def _massless_b(tmp_path: Path) -> tuple[Path, int]:
    """The two-joint robot with link b's inertial removed (so joint j2 moves no mass); the file and
    the line of joint j2."""
    text = GOOD.format(**DEFAULTS)
    text = re.sub(r'(<link name="b">)\s*<inertial>.*?</inertial>', r"\1", text, flags=re.S)
    line = next(i for i, l in enumerate(text.splitlines(), 1) if '<joint name="j2"' in l)
    return write(tmp_path, text=text), line


def test_joint_moving_no_mass_is_refused(tmp_path):
    path, line = _massless_b(tmp_path)
    with pytest.raises(UrdfError, match=rf"robot.urdf:{line}: joint 'j2': moves no mass") as info:
        torchvm.load_robot(path)
    assert str(path) in str(info.value) and "allow_singular=True" in str(info.value)
    with pytest.raises(UrdfError, match=rf"robot.urdf:{line}: joint 'j2': moves no mass"):
        torchvm.read_urdf(path).build()


def test_joint_moving_no_mass_loads_when_allowed(tmp_path):
    import torch

    path, _ = _massless_b(tmp_path)
    for model in (torchvm.load_robot(path, allow_singular=True), torchvm.read_urdf(path).build(allow_singular=True)):
        M = torchvm.crba(model, torch.zeros(2, dtype=torch.float64))
        assert float(M[1, 1]) == 0.0


def test_singular_mass_matrix_is_refused(tmp_path):
    """Each joint moves mass, but M(0) is singular: link a is massless and j2 turns about the same
    axis as j1 (both through b's centre of mass), so j1 and j2 turning in opposition moves nothing."""
    text = GOOD.format(**DEFAULTS).replace('<axis xyz="0 1 0"/>', '<axis xyz="0 0 1"/>')
    text = text.replace('<origin xyz="0.1 0 0" rpy="0 0 0"/>', '<origin xyz="0 0 0" rpy="0 0 0"/>')
    text = re.sub(r'(<link name="a">)\s*<inertial>.*?</inertial>', r"\1", text, flags=re.S)
    path = write(tmp_path, text=text)
    pattern = r"robot.urdf:\d+: joint 'j\d': the joint-space inertia matrix at q = 0 is not positive definite"
    with pytest.raises(UrdfError, match=pattern):
        torchvm.load_robot(path)
    assert torchvm.load_robot(path, allow_singular=True).nq == 2


def test_parser_errors_are_wrapped(tmp_path, monkeypatch):
    """Defensive: whatever yourdfpy or pytorch-kinematics still raise becomes a UrdfError naming
    the file, with the original exception as its cause."""
    import torchvm.rigid.urdf as urdf

    def broken(path):
        raise KeyError("name")

    monkeypatch.setattr(urdf, "_chain_joint_order", broken)
    path = write(tmp_path)
    with pytest.raises(UrdfError, match=r"robot.urdf: pytorch-kinematics could not read the file: KeyError") as info:
        torchvm.load_robot(path)
    assert isinstance(info.value.__cause__, KeyError)


def test_bundled_panda_and_random_trees_load(tmp_path):
    import torch
    from urdf_factory import write_random_urdf

    models = [torchvm.load_robot("panda")] + [torchvm.load_robot(write_random_urdf(tmp_path, s, n)) for s in range(5) for n in (3, 6, 9)]
    for model in models:
        M = torchvm.crba(model, torch.zeros(model.nq, dtype=torch.float64))
        assert float(torch.linalg.eigvalsh(M).min()) > 0.0
