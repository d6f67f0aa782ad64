"""Rigid-body trees and their batched algorithms (kinematics, RNEA, CRBA, forward dynamics)."""

from .dynamics import (
    DEFAULT_GRAVITY,
    crba,
    forward_dynamics,
    gravity_torque,
    kinetic_energy,
    potential_energy,
    rnea,
)
from .kinematics import (
    BodyKinematics,
    body_kinematics,
    forward_kinematics,
    link_pose,
    point_jacobian,
    point_position,
)
from .model import Inertial, Joint, RigidBodyModel, build_model, origin_matrix
from .urdf import UrdfTree, bundled_urdf, load_robot, read_urdf

__all__ = [
    "DEFAULT_GRAVITY",
    "BodyKinematics",
    "Inertial",
    "Joint",
    "RigidBodyModel",
    "body_kinematics",
    "build_model",
    "bundled_urdf",
    "crba",
    "forward_dynamics",
    "forward_kinematics",
    "gravity_torque",
    "kinetic_energy",
    "link_pose",
    "load_robot",
    "origin_matrix",
    "point_jacobian",
    "point_position",
    "potential_energy",
    "read_urdf",
    "rnea",
    "UrdfTree",
]
