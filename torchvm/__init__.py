"""torchvm: optimal virtual model control of robots in PyTorch."""

from .rigid import (
    DEFAULT_GRAVITY,
    Inertial,
    Joint,
    RigidBodyModel,
    build_model,
    crba,
    forward_dynamics,
    forward_kinematics,
    gravity_torque,
    kinetic_energy,
    link_pose,
    load_robot,
    point_jacobian,
    point_position,
    potential_energy,
    rnea,
)

__version__ = "0.1.0"
