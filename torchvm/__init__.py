"""torchvm: optimal virtual model control of robots in PyTorch.

The public API in one place; see the documentation site (docs/, its tutorials and API reference)
for worked examples, and docs/INTERFACES.md for the contracts between the layers.
"""

from .closed_loop import Channel, ClosedLoop, Output, Push
from .components import (
    ContactSpring,
    EndStopDamper,
    EndStopSpring,
    GroundContact,
    LearnedDamper,
    LearnedSpring,
    LinearDamper,
    LinearInerter,
    LinearSpring,
    LocalisedDamper,
    PositiveParameter,
    PowerSpring,
    TanhDamper,
    TanhSpring,
    WeightParameter,
)
from .controller import Controller, end_stops
from .coordinates import (
    AxisPointNearest,
    Difference,
    Distance,
    Projection,
    RCMError,
    Reference,
    RobotJoints,
    RobotPoint,
    Stack,
    Stance,
    StanceMapped,
    StructureJoints,
    StructurePoint,
    Tilt,
    WorldPoint,
    stance_map,
)
from .metrics import Metric
from .rigid import (
    DEFAULT_GRAVITY,
    BodyInertias,
    BodyKinematics,
    Inertial,
    Joint,
    RigidBodyModel,
    UrdfError,
    UrdfWarning,
    body_kinematics,
    build_model,
    configuration_rate,
    crba,
    difference,
    integrate,
    neutral,
    quaternion_rotation,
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
from .errors import CheckpointError, RunFileError, WeightFileError
from .ground import ground_contact
from .local_limits import local_maxima, local_rate
from .rollout import DivergenceError, Integrator, rollout_costs
from .signals import Sines
from .structures import Body, rigid_tree
from .system import ClosedLoopSystem, check_system

__version__ = "0.2.0"

__all__ = [
    "AxisPointNearest", "Body", "Distance", "GroundContact", "Push", "Stack", "Stance", "StanceMapped", "Tilt", "configuration_rate",
    "ground_contact", "stance_map", "BodyInertias", "BodyKinematics", "Channel", "ClosedLoop", "ClosedLoopSystem",
    "CheckpointError", "ContactSpring", "Controller", "DEFAULT_GRAVITY", "Difference", "DivergenceError",
    "EndStopDamper", "EndStopSpring", "Inertial", "Integrator",
    "Joint", "LearnedDamper", "LearnedSpring", "LinearDamper", "LinearInerter", "LinearSpring", "LocalisedDamper", "Metric",
    "Output", "PositiveParameter", "PowerSpring", "Projection", "RCMError", "Reference", "RigidBodyModel", "RobotJoints",
    "RobotPoint", "RunFileError", "Sines", "StructureJoints", "StructurePoint", "TanhDamper", "TanhSpring", "UrdfError",
    "UrdfWarning", "WeightFileError", "WeightParameter", "WorldPoint", "body_kinematics", "build_model", "check_system",
    "crba", "difference", "end_stops", "integrate", "neutral", "quaternion_rotation", "forward_dynamics",
    "forward_kinematics", "gravity_torque", "kinetic_energy", "link_pose", "load_robot", "local_maxima", "local_rate",
    "point_jacobian",
    "point_position", "potential_energy", "read_urdf", "rigid_tree", "rnea", "rollout_costs",
]
