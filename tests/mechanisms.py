"""Random virtual mechanisms on random robots, for passivity and coordinate tests."""

from __future__ import annotations

import math

import torch

from torchvm.closed_loop import Channel, ClosedLoop, Output
from torchvm.components import (
    Damper,
    EndStopDamper,
    EndStopSpring,
    LinearDamper,
    LinearInerter,
    LinearSpring,
    LocalisedDamper,
    PowerSpring,
    TanhDamper,
    TanhSpring,
)
from torchvm.controller import Controller
from torchvm.coordinates import (
    Difference,
    Reference,
    RobotJoints,
    RobotPoint,
    StructureJoints,
    StructurePoint,
    WorldPoint,
)
from torchvm.rigid import load_robot
from torchvm.structures import Body, rigid_tree
from urdf_factory import write_random_urdf


def random_structure(g: torch.Generator):
    """A 3-body virtual structure: revolute, prismatic, revolute with random axes and inertias."""
    def vec():
        return tuple(float(v) for v in torch.randn(3, generator=g))

    def unit():
        v = torch.randn(3, generator=g)
        return tuple(float(x) for x in v / v.norm())

    bodies = [
        Body("v1", "revolute", unit(), xyz=vec(), mass=1.0, com=vec(), inertia=0.1),
        Body("v2", "prismatic", unit(), parent="v1", xyz=vec(), mass=0.5, inertia=0.05),
        Body("v3", "revolute", unit(), parent="v2", rpy=vec(), mass=0.2, com=vec(), inertia=0.02),
    ]
    return rigid_tree(bodies, name="random structure")


def random_closed_loop(tmp_path, seed: int, dampers: bool = True, inputs: bool = True, end_stops: bool = True) -> ClosedLoop:
    g = torch.Generator().manual_seed(seed)
    robot = load_robot(write_random_urdf(tmp_path, seed, 6))
    structure = random_structure(g)

    def pt():
        return torch.randn(3, generator=g) * 0.1

    link = lambda: robot.body_names[int(torch.randint(robot.nq, (1,), generator=g))]
    rp1, rp2 = RobotPoint(link(), pt()), RobotPoint(link(), pt())
    sp1, sp2 = StructurePoint("v3", pt()), StructurePoint("v2", pt())
    ref = Reference(torch.randn(3, generator=g) * 0.2)
    stops = RobotJoints([1, robot.nq - 2])  # a narrow safe range: the end stops act from the start
    comps = {
        "s_stop": (stops, EndStopSpring([-0.1, -0.05], [0.1, 0.05], [15.0, 25.0])),
        "s_robot_vs": (Difference(rp1, sp1), LinearSpring(20.0)),
        "s_robot_ref": (Difference(rp2, ref), TanhSpring(30.0, 3.0)),
        "s_vs_world": (Difference(sp2, WorldPoint(pt())), PowerSpring(10.0, 1.5)),
        "s_joints": (RobotJoints([0, robot.nq - 1]), LinearSpring([5.0, 7.0])),
        "s_vs_joint": (StructureJoints(["v2"]), LinearSpring(3.0)),
        "inerter": (StructurePoint("v1", pt()), LinearInerter(0.7)),
    }
    if not end_stops:
        del comps["s_stop"]
    if dampers:
        comps |= {
            "d_robot_vs": (Difference(rp1, sp1), LinearDamper(2.0)),
            "d_robot_ref": (Difference(rp2, ref), TanhDamper(1.5, 2.0)),
            "d_local": (Difference(sp2, WorldPoint(pt())), LocalisedDamper(1.0, lambda z: torch.exp(-(z * z).sum(-1)))),
            "d_joints": (RobotJoints(list(range(robot.nq))), LinearDamper(0.3)),
            **({"d_stop": (stops, EndStopDamper([-0.1, -0.05], [0.1, 0.05], 0.1, 1.5))} if end_stops else {}),
        }
    controller = Controller(robot, comps, structure=structure)
    channels = None
    if inputs:
        channels = {
            "f": Channel("force", 2.0, at=RobotPoint(link(), pt())),
            "nq": Channel("q_noise", 0.01),
            "nqd": Channel("qd_noise", 0.05),
            "r": Channel("reference", 0.05),
        }
    q0 = 0.3 * torch.randn(robot.nq, generator=g)
    qd0 = 0.5 * torch.randn(robot.nq, generator=g)
    return ClosedLoop(controller, q0, channels, {"e": Output(Difference(rp2, ref))}, qd0=qd0,
                      qc0=0.2 * torch.randn(3, generator=g), qcd0=0.3 * torch.randn(3, generator=g))


def without_dampers(cl: ClosedLoop, keep_inputs: bool = False) -> ClosedLoop:
    """The same closed loop with its dampers removed (and, unless asked, its inputs)."""
    c = cl.controller
    comps = {n: (c.coordinates[n], c.components[n]) for n in c.components if not isinstance(c.components[n], Damper)}
    controller = Controller(c.robot, comps, structure=c.structure)
    return ClosedLoop(controller, cl.q0, cl.channel_specs if keep_inputs else None, cl.output_specs,
                      qd0=cl.qd0, qc0=cl.qc0, qcd0=cl.qcd0)


class Sines:
    """w(t) = a sin(Ω t + φ) per input element, with its exact derivative."""

    def __init__(self, n: int, seed: int = 0, batch: int = 1):
        g = torch.Generator().manual_seed(seed)
        self.a = torch.rand(batch, n, generator=g)
        self.omega = 1.0 + 10.0 * torch.rand(batch, n, generator=g)
        self.phi = 2 * math.pi * torch.rand(batch, n, generator=g)

    def __call__(self, t):
        return self.a * torch.sin(self.omega * t + self.phi)

    def rate(self, t):
        return self.a * self.omega * torch.cos(self.omega * t + self.phi)
