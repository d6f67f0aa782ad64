"""Coordinates: ż = J_r q̇ + J_c q̇_c + z_t against finite differences; geometric meaning of the
RCM error and of the nearest axis point; controller construction errors."""

import pytest
import torch

from mechanisms import random_structure
from torchvm.components import LinearDamper, LinearInerter, LinearSpring
from torchvm.controller import Controller
from torchvm.closed_loop import Channel, ClosedLoop
from torchvm.coordinates import (
    AxisPointNearest,
    Difference,
    RCMError,
    Reference,
    RobotJoints,
    RobotPoint,
    StructureJoints,
    StructurePoint,
    WorldPoint,
    mechanism_state,
    Projection,
)
from torchvm.rigid import load_robot
from torchvm.rigid.kinematics import link_pose
from torchvm.structures import Body, rigid_tree



@pytest.fixture(scope="module")
def models():
    return load_robot("panda"), random_structure(torch.Generator().manual_seed(0))


def ref_signal(t):
    return torch.stack((torch.sin(2 * t), torch.cos(3 * t), t * t)), torch.stack((2 * torch.cos(2 * t), -3 * torch.sin(3 * t), 2 * t))


COORDS = {
    "robot point": lambda: RobotPoint("link6", (0.1, -0.2, 0.05)),
    "structure point": lambda: StructurePoint("v3", (0.3, 0.1, -0.2)),
    "world point": lambda: WorldPoint((0.1, 0.2, 0.3)),
    "reference": lambda: Reference((0.5, 0.0, 0.2)),
    "difference": lambda: Difference(RobotPoint("link8", (0.0, 0.0, 0.1)), StructurePoint("v2")),
    "robot joints": lambda: RobotJoints([0, "joint4"]),
    "structure joints": lambda: StructureJoints(["v2", 2]),
    "projection": lambda: Projection(Difference(RobotPoint("link5", (0.0, 0.1, 0.0)), Reference((0.2, 0.1, 0.3))), (1.0, -2.0, 0.5), 0.1),
    "rcm error": lambda: RCMError("link8", (0.45, 0.1, 0.4), torch.eye(3), torch.tensor([0.1, 0.0, 0.0])),
}


@pytest.mark.parametrize("name", list(COORDS))
def test_velocity_matches_finite_differences(models, name):
    robot, structure = models
    coord = COORDS[name]()
    coord.check(robot, structure)
    g = torch.Generator().manual_seed(1)
    q, qd = torch.randn(7, generator=g), torch.randn(7, generator=g)
    qc, qcd = torch.randn(3, generator=g), torch.randn(3, generator=g)
    t = torch.tensor(0.4)

    def state(eps):
        r, rd = ref_signal(t + eps)
        return mechanism_state(robot, q + eps * qd, qd, structure, qc + eps * qcd, qcd, r, rd)

    v = coord.evaluate(state(0.0))
    h = 1e-6
    fd = (coord.evaluate(state(h)).z - coord.evaluate(state(-h)).z) / (2 * h)
    assert v.z.shape == (coord.dim,) and v.J_r.shape == (coord.dim, 7) and v.J_c.shape == (coord.dim, 3)
    assert torch.allclose(v.zd, fd, rtol=1e-7, atol=1e-8), (v.zd, fd)


def test_rcm_error_is_distance_to_axis(models):
    robot, _ = models
    rcm = torch.tensor([0.45, 0.1, 0.4])
    coord = RCMError("link8", rcm)
    q = torch.randn(7, generator=torch.Generator().manual_seed(2))
    e = coord.evaluate(mechanism_state(robot, q, torch.zeros(7))).z
    R, p = link_pose(robot, q, "link8")
    axis = R[:, 2]
    d = rcm - p
    distance = (d - (d @ axis) * axis).norm()
    assert torch.allclose(e.norm(), distance, rtol=1e-12)


def test_axis_point_nearest_is_on_axis_and_uses_the_material_point(models):
    robot, _ = models
    target = torch.tensor([0.45, 0.1, 0.4])
    coord = AxisPointNearest("link8", target)
    g = torch.Generator().manual_seed(3)
    q, qd = torch.randn(7, generator=g), torch.randn(7, generator=g)
    v = coord.evaluate(mechanism_state(robot, q, qd))
    R, p = link_pose(robot, q, "link8")
    axis = R[:, 2]
    assert abs(float(torch.linalg.cross(v.z - p, axis).norm())) < 1e-12  # on the axis
    assert abs(float((target - v.z) @ axis)) < 1e-12  # nearest to the target
    local = R.T @ (v.z - p)  # the material point there moves with the link
    h = 1e-6
    moved = lambda e: link_pose(robot, q + e * qd, "link8")
    (Rp, pp), (Rm, pm) = moved(h), moved(-h)
    fd = ((pp + Rp @ local) - (pm + Rm @ local)) / (2 * h)
    assert torch.allclose(v.zd, fd, rtol=1e-7, atol=1e-8)


def test_construction_errors(models):
    robot, structure = models
    with pytest.raises(ValueError, match=r"component 'k': RobotPoint: the robot has no link 'hand'"):
        Controller(robot, {"k": (RobotPoint("hand"), LinearSpring(10.0))})
    with pytest.raises(ValueError, match=r"component 'k': StructurePoint\('v1'\): the controller has no virtual structure"):
        Controller(robot, {"k": (StructurePoint("v1"), LinearSpring(10.0))})
    with pytest.raises(ValueError, match=r"'stiffness' \[N/m\]: value must be positive and finite, got -5.0"):
        LinearSpring(-5.0)
    with pytest.raises(ValueError, match=r"inerter 'm' is attached to the robot"):
        Controller(robot, {"m": (RobotPoint("link8"), LinearInerter(1.0))}, structure=structure)
    with pytest.raises(ValueError, match=r"component 'k': per-axis stiffness has 2 values but its coordinate RobotPoint has size 3"):
        Controller(robot, {"k": (RobotPoint("link8"), LinearSpring([1.0, 2.0]))})
    with pytest.raises(ValueError, match=r"RobotJoints: the robot has no joint 'joint9'"):
        Controller(robot, {"c": (RobotJoints(["joint9"]), LinearDamper(1.0))})
    with pytest.raises(ValueError, match=r"Difference: coordinates of different sizes 3 and 2"):
        Difference(RobotPoint("link8"), RobotJoints([0, 1]))
    with pytest.raises(TypeError, match=r"component 'k': Linear is not a Spring, Damper or Inerter"):
        Controller(robot, {"k": (RobotPoint("link8"), torch.nn.Linear(3, 3))})
    massless = rigid_tree([Body("b", "prismatic", (1.0, 0.0, 0.0))])
    with pytest.raises(ValueError, match=r"inertia matrix at q_c = 0 is singular"):
        Controller(robot, {"k": (Difference(RobotPoint("link8"), StructurePoint("b")), LinearSpring(1.0))}, structure=massless)
    # ... and an inerter to ground makes the same structure valid
    Controller(robot, {"m": (StructurePoint("b"), LinearInerter(1.0))}, structure=massless)
    with pytest.raises(ValueError, match=r"body 'b': unknown parent 'a'"):
        rigid_tree([Body("b", "revolute", (0.0, 0.0, 1.0), parent="a")])
    with pytest.raises(ValueError, match=r"body 'b': joint must be 'revolute' or 'prismatic', got 'fixed'"):
        rigid_tree([Body("b", "fixed", (0.0, 0.0, 1.0))])


def test_closed_loop_errors(models):
    robot, _ = models
    c = Controller(robot, {"k": (RobotPoint("link8"), LinearSpring(10.0))})
    with pytest.raises(ValueError, match=r"channel 'x': unknown kind 'torque'"):
        ClosedLoop(c, torch.zeros(7), {"x": Channel("torque")})
    with pytest.raises(ValueError, match=r"channel 'f': a force channel needs `at`"):
        ClosedLoop(c, torch.zeros(7), {"f": Channel("force", 1.0)})
    with pytest.raises(ValueError, match=r"channel 'n': weight must be a scalar or have 7 entries"):
        ClosedLoop(c, torch.zeros(7), {"n": Channel("q_noise", [1.0, 2.0])})
    with pytest.raises(ValueError, match=r"q0 must have shape \(7,\)"):
        ClosedLoop(c, torch.zeros(6))
    cl = ClosedLoop(c, torch.zeros(7), {"n": Channel("q_noise", 0.1)})
    with pytest.raises(ValueError, match=r"w must have shape \(\.\.\., 7\)"):
        cl.dynamics(torch.tensor(0.0), cl.initial_state(1), torch.zeros(1, 3))
