"""Every bad-input case of the URDF loader raises an error naming the file and the culprit."""

from pathlib import Path

import pytest

import torchvm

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
        (dict(mass="-1.0"), r"robot.urdf:\d+: link 'a': negative mass -1.0"),
        (dict(ixx="-0.01"), r"link 'a': inertia is not positive semi-definite"),
        (dict(ixx="0.05"), r"link 'a': inertia violates the triangle inequality"),
        (dict(mass="nan"), r"link 'a'.*non-finite"),
        (dict(z="inf"), r"joint 'j1'.*attribute xyz='0 0 inf' has a non-finite number"),
        (dict(z="abc"), r"joint 'j1'.*is not a list of numbers"),
        (dict(j2parent="ghost"), r"joint 'j2': <parent> names unknown link 'ghost'"),
    ],
)
def test_bad_elements(tmp_path, changes, pattern):
    with pytest.raises(ValueError, match=pattern):
        torchvm.load_robot(write(tmp_path, **changes))


def test_malformed_xml(tmp_path):
    path = write(tmp_path, text="<robot name='x'><link name='a'></robot>")
    with pytest.raises(ValueError, match=r"robot.urdf: malformed XML"):
        torchvm.load_robot(path)


def test_several_roots(tmp_path):
    extra = '<link name="island"/>'
    with pytest.raises(ValueError, match=r"robot.urdf: several root links \['base', 'island'\]"):
        torchvm.load_robot(write(tmp_path, extra=extra))


def test_cycle(tmp_path):
    # a <- b closes the loop a -> b -> a; base stays the only root candidate... but a gets 2 parents,
    # so make the cycle among links without another parent: c -> d -> c.
    extra = """<link name="c"/><link name="d"/>
      <joint name="j3" type="fixed"><parent link="c"/><child link="d"/></joint>
      <joint name="j4" type="fixed"><parent link="d"/><child link="c"/></joint>"""
    with pytest.raises(ValueError, match=r"links \['c', 'd'\] form a cycle"):
        torchvm.load_robot(write(tmp_path, extra=extra))


def test_two_parents(tmp_path):
    extra = '<joint name="j3" type="fixed"><parent link="base"/><child link="b"/></joint>'
    with pytest.raises(ValueError, match=r"joint 'j3': link 'b' already has parent joint 'j2'"):
        torchvm.load_robot(write(tmp_path, extra=extra))


def test_zero_axis(tmp_path):
    text = GOOD.format(**DEFAULTS).replace('<axis xyz="0 1 0"/>', '<axis xyz="0 0 0"/>')
    with pytest.raises(ValueError, match=r"joint 'j2': zero joint axis"):
        torchvm.load_robot(write(tmp_path, text=text))


def test_shape_errors_name_the_model():
    import torch

    model = torchvm.load_robot("panda")
    with pytest.raises(ValueError, match=r"q must have shape \(\.\.\., 7\) for model 'panda'"):
        torchvm.crba(model, torch.zeros(6, dtype=torch.float64))
    with pytest.raises(KeyError, match="has no link 'hand'"):
        torchvm.point_jacobian(model, torch.zeros(7, dtype=torch.float64), "hand")
