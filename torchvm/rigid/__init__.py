"""Rigid-body trees and their batched algorithms.

Pipeline stages (Pinocchio's Model/Data split): a :class:`RigidBodyModel` is the immutable model;
:func:`body_kinematics` computes the :class:`BodyKinematics` of a batch of configurations once;
the stages :func:`link_pose`, :func:`point_position`, :func:`point_jacobian`,
:func:`forward_kinematics`, :func:`rnea`, :func:`crba`, :func:`forward_dynamics`,
:func:`gravity_torque`, :func:`kinetic_energy` and :func:`potential_energy` take that object (or
``q`` itself, as a convenience). A floating-base model (``load_robot(path, floating_base=True)``)
runs through the same stages, with Pinocchio's free-flyer conventions; :func:`integrate` and
:func:`difference` move on its configuration space.
"""

from .configuration import check_quaternion, configuration_rate, difference, integrate, neutral, quaternion_rotation
from .dynamics import (
    DEFAULT_GRAVITY,
    BodyInertias,
    crba,
    forward_dynamics,
    gravity_torque,
    kinetic_energy,
    model_inertias,
    potential_energy,
    rnea,
)
from .kinematics import (
    BodyKinematics,
    body_kinematics,
    forward_kinematics,
    kinematics_of,
    link_pose,
    point_jacobian,
    point_position,
)
from .model import Inertial, Joint, RigidBodyModel, build_model, origin_matrix
from .urdf import UrdfError, UrdfTree, UrdfWarning, bundled_urdf, load_robot, read_urdf

__all__ = [
    "DEFAULT_GRAVITY",
    "BodyInertias",
    "BodyKinematics",
    "Inertial",
    "Joint",
    "RigidBodyModel",
    "body_kinematics",
    "build_model",
    "bundled_urdf",
    "check_quaternion",
    "configuration_rate",
    "difference",
    "integrate",
    "neutral",
    "quaternion_rotation",
    "crba",
    "forward_dynamics",
    "forward_kinematics",
    "gravity_torque",
    "kinematics_of",
    "kinetic_energy",
    "link_pose",
    "load_robot",
    "model_inertias",
    "origin_matrix",
    "point_jacobian",
    "point_position",
    "potential_energy",
    "read_urdf",
    "rnea",
    "UrdfError",
    "UrdfTree",
    "UrdfWarning",
]
