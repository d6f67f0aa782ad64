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


# ------------------------------------------------------------------------------------------
# What loads with a warning: inertias no rigid body has, incomplete visual elements

VISUAL_PROBLEMS = [
    ('<link name="base"/>', '<link name="base"><visual><origin xyz="0 0 0"/></visual></link>', "<visual>: missing <geometry>"),
    (
        '<link name="base"/>',
        '<link name="base"><collision><geometry><box size="1 2"/></geometry></collision></link>',
        "<box>: attribute size='1 2' needs 3 numbers",
    ),
    (
        '<link name="base"/>',
        '<link name="base"><visual><geometry><sphere radius="1"/></geometry><material/></visual></link>',
        "<material>: material without a name",
    ),
    (
        '<link name="b">',
        '<link name="b"><visual><geometry><mesh filename="package://nowhere/b.dae"/></geometry>'
        '<material name="m"><texture/></material></visual>',
        "<texture>: missing attribute 'filename'",
    ),
    ("</robot>", '<material><color rgba="1 0 0"/></material></robot>', "material without a name"),
]


def _urdf_warnings(record) -> list[str]:
    return [str(w.message) for w in record if issubclass(w.category, torchvm.UrdfWarning)]


@pytest.mark.parametrize("old, new, what", VISUAL_PROBLEMS)
def test_an_incomplete_visual_element_warns_and_loads(tmp_path, old, new, what):
    import torch

    good = torchvm.load_robot(write(tmp_path))
    text = GOOD.format(**DEFAULTS)
    path = write(tmp_path, text=text.replace(old, new, 1))
    with pytest.warns(torchvm.UrdfWarning) as record:
        model = torchvm.load_robot(path)
    (message,) = _urdf_warnings(record)
    assert re.search(rf"robot.urdf: 1 incomplete .*ignored \(they do not affect the dynamics\); .*robot.urdf:\d+: .*{re.escape(what)}", message)
    q = torch.tensor([0.3, -0.7])
    torch.testing.assert_close(torchvm.crba(model, q), torchvm.crba(good, q), rtol=0, atol=0)
    with pytest.raises(UrdfError, match=rf"robot.urdf:\d+: .*{re.escape(what)}; strict=True refuses"):
        torchvm.load_robot(path, strict=True)


def test_incomplete_visual_elements_warn_once_per_file(tmp_path):
    text = GOOD.format(**DEFAULTS)
    for old, new, _ in VISUAL_PROBLEMS[2:]:  # three elements in three places (the first two share one)
        text = text.replace(old, new, 1)
    with pytest.warns(torchvm.UrdfWarning) as record:
        torchvm.load_robot(write(tmp_path, text=text))
    (message,) = _urdf_warnings(record)
    assert "3 incomplete visual, collision or material elements ignored" in message and "and 2 more" in message


def _inertia_urdf(tmp_path: Path, name: str, ixx: str, iyy: str, izz: str, ixy: str = "0") -> Path:
    """The two-joint robot with link a's inertia (about its centre of mass) replaced; j1 turns
    about x so that every moment of a shows in the dynamics."""
    text = GOOD.format(**DEFAULTS).replace('<axis xyz="0 0 1"/>', '<axis xyz="1 0 0"/>', 1)
    text = text.replace(
        '<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>\n  </link>\n  <link name="b">',
        f'<inertia ixx="{ixx}" ixy="{ixy}" ixz="0" iyy="{iyy}" iyz="0" izz="{izz}"/></inertial>\n  </link>\n  <link name="b">',
        1,
    )
    path = tmp_path / f"{name}.urdf"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "moments, what",
    [
        (("0.05", "0.01", "0.01"), r"inertia violates the triangle inequality \(principal moments 0.01, 0.01, 0.05: 0.01 \+ 0.01 < 0.05\)"),
        (("-0.01", "0.01", "0.01"), r"inertia is not positive semi-definite \(principal moments -0.01, 0.01, 0.01\)"),
    ],
)
def test_an_impossible_inertia_warns_once_naming_the_link_and_the_fix(tmp_path, moments, what):
    path = _inertia_urdf(tmp_path, "bad", *moments)
    with pytest.warns(torchvm.UrdfWarning) as record:
        model = torchvm.load_robot(path)
    (message,) = _urdf_warnings(record)
    assert re.search(rf"bad.urdf:\d+: link 'a' <inertia>: {what}: no rigid body has these moments; fix the <inertia>, or "
                     r"load with balance_inertia=True", message), message
    assert model.nq == 2
    with pytest.raises(UrdfError, match=rf"bad.urdf:\d+: link 'a' <inertia>: {what}; strict=True refuses it"):
        torchvm.load_robot(path, strict=True)


def test_rounding_level_inertia_violations_are_silent(tmp_path, recwarn):
    """Violations below INERTIA_RTOL of the link's own largest moment are rounding, at any scale;
    a real violation of a tiny inertia is not."""
    torchvm.load_robot(_inertia_urdf(tmp_path, "thin_rod", "2e-9", "1e-9", "0.9999999999e-9"))
    torchvm.load_robot(_inertia_urdf(tmp_path, "flat", "1", "1", "-1e-8"))
    assert not _urdf_warnings(recwarn)
    with pytest.warns(torchvm.UrdfWarning, match="link 'a'.*triangle inequality"):
        torchvm.load_robot(_inertia_urdf(tmp_path, "tiny", "3e-9", "1e-9", "1e-9"))


def test_balance_inertia_against_a_hand_made_file(tmp_path):
    """Link a's inertia, diag(0.05, 0.01, 0.01) turned by 45° about z (ixx = iyy = 0.03,
    ixy = 0.02), violates the triangle inequality; balanced, it is 0.07/3 about every axis, as in
    the file written by hand. Both load to the same model, and Pinocchio agrees on the hand-made one."""
    import torch

    bad = _inertia_urdf(tmp_path, "bad", "0.03", "0.03", "0.01", ixy="0.02")
    hand = _inertia_urdf(tmp_path, "hand", "0.023333333333333333", "0.023333333333333333", "0.023333333333333333")
    with pytest.warns(torchvm.UrdfWarning, match=r"link 'a'.*balance_inertia=True set every principal moment to their mean 0.0233333"):
        balanced = torchvm.load_robot(bad, balance_inertia=True)
    expected = torchvm.load_robot(hand)
    gen = torch.Generator().manual_seed(0)
    q, qd, qdd = (torch.randn(5, 2, generator=gen) for _ in range(3))
    torch.testing.assert_close(balanced.inertia, expected.inertia, rtol=1e-15, atol=1e-17)
    torch.testing.assert_close(torchvm.crba(balanced, q), torchvm.crba(expected, q), rtol=1e-14, atol=0)
    torch.testing.assert_close(torchvm.rnea(balanced, q, qd, qdd), torchvm.rnea(expected, q, qd, qdd), rtol=1e-14, atol=1e-15)
    with pytest.warns(torchvm.UrdfWarning):
        assert not torch.allclose(torchvm.crba(torchvm.load_robot(bad), q), torchvm.crba(expected, q))
    pytest.importorskip("pinocchio")
    from pinocchio_ref import PinRef

    ref = PinRef(hand, joint_order=balanced.joint_names)
    for s in range(5):
        M = torch.as_tensor(ref.mass_matrix(q[s].numpy()))
        torch.testing.assert_close(torchvm.crba(balanced, q[s]), M, rtol=0, atol=1e-13 * float(M.abs().max()))


def test_an_inertia_that_cannot_be_balanced_is_refused(tmp_path):
    path = _inertia_urdf(tmp_path, "negative", "-0.05", "-0.01", "0.01")
    with pytest.raises(UrdfError, match=r"negative.urdf:\d+: link 'a' <inertia>: .*balance_inertia=True cannot repair it"):
        torchvm.load_robot(path, balance_inertia=True)


# ------------------------------------------------------------------------------------------
# Models without a moving joint; mimic joints


STILL_LINK = '<link name="a"><inertial><mass value="1"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>'


@pytest.mark.parametrize(
    "body",
    [STILL_LINK, f'<link name="base"/>{STILL_LINK}<joint name="f" type="fixed"><parent link="base"/><child link="a"/></joint>'],
    ids=["one link", "fixed joint"],
)
def test_a_model_without_moving_joints_has_no_degrees_of_freedom(tmp_path, body):
    import torch

    model = torchvm.load_robot(write(tmp_path, text=f'<robot name="still">{body}</robot>'))
    assert model.nq == 0 and model.joint_names == []
    for batch in ((), (3,), (40,)):  # 40: the unrolled Cholesky of larger batches
        q = torch.zeros(*batch, 0)
        f = torch.zeros(*batch, 0, 6)
        assert torchvm.crba(model, q).shape == (*batch, 0, 0)
        assert torchvm.rnea(model, q, q, q, f_ext=f).shape == (*batch, 0)
        assert torchvm.forward_dynamics(model, q, q, q).shape == (*batch, 0)
        assert torchvm.gravity_torque(model, q).shape == (*batch, 0)
        assert torchvm.kinetic_energy(model, q, q).shape == batch
        assert torchvm.potential_energy(model, q).shape == batch
        assert torchvm.point_jacobian(model, q, "a").shape == (*batch, 6, 0)
        assert torchvm.forward_kinematics(model, q).shape == (*batch, len(model.link_names), 4, 4)


def test_mimic_joints_are_independent(tmp_path):
    """A mimic joint keeps its own coordinate (Pinocchio's default), so j2 still moves freely."""
    import torch

    mimic = GOOD.format(**DEFAULTS).replace('<axis xyz="0 1 0"/>', '<axis xyz="0 1 0"/><mimic joint="j1" multiplier="2"/>')
    plain = torchvm.load_robot(write(tmp_path))
    path = write(tmp_path, text=mimic)
    model = torchvm.load_robot(path)
    assert model.joint_names == ["j1", "j2"]
    q = torch.tensor([0.4, -1.1])
    M = torchvm.crba(model, q)
    torch.testing.assert_close(M, torchvm.crba(plain, q), rtol=0, atol=0)
    pytest.importorskip("pinocchio")
    from pinocchio_ref import PinRef

    ref = PinRef(path, joint_order=model.joint_names)  # pinocchio.buildModelFromUrdf, mimic=False by default
    torch.testing.assert_close(M, torch.as_tensor(ref.mass_matrix(q.numpy())), rtol=1e-12, atol=1e-15)
