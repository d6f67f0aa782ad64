"""torchvm: optimal virtual model control of robots in PyTorch.

The public API in one place; see README.md for a worked example.
"""

from .closed_loop import Channel, ClosedLoop, Output
from .components import (
    ContactSpring,
    LinearDamper,
    LinearInerter,
    LinearSpring,
    LocalisedDamper,
    PositiveParameter,
    PowerSpring,
    TanhDamper,
    TanhSpring,
)
from .controller import Controller
from .coordinates import (
    AxisPointNearest,
    Difference,
    Projection,
    RCMError,
    Reference,
    RobotJoints,
    RobotPoint,
    StructureJoints,
    StructurePoint,
    WorldPoint,
)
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
    read_urdf,
    rnea,
)
from .structures import Body, rigid_tree

__version__ = "0.1.0"
