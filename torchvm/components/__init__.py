"""Virtual elements of a virtual mechanism: springs, dampers, inerters, their positive parameters, and
learned elements (a convex learned potential, a learned damping matrix) with their network weights.

Sign convention shared by all elements: for a coordinate ``z`` (e.g. ``z = z1 - z2``), the
element's ``force`` returns the force ``F`` it carries (``F = dV/dz`` for a spring); the
generalized force it applies to the mechanism along ``z`` is ``-F``, realised on a robot by
``u = -J_z(q)^T F``.
"""

from .dampers import Damper, LinearDamper, LocalisedDamper, TanhDamper
from .end_stops import EndStopDamper, EndStopSpring
from .inerters import Inerter, LinearInerter
from .learned import (
    LearnedDamper,
    LearnedOptions,
    LearnedSpring,
    sigmoid_difference,
    softplus,
    softplus_bregman,
    softplus_difference,
)
from .positive import (
    DAMPING_SCALE,
    INERTANCE_SCALE,
    SATURATION_SCALE,
    STIFFNESS_SCALE,
    PositiveParameter,
    as_positive_parameter,
    physical_parameters,
    positive,
    require_scalar,
)
from .springs import (
    ContactSpring,
    LinearSpring,
    PowerSpring,
    Spring,
    TanhSpring,
    log_cosh,
    log_cosh_sqrt,
    saturating_linear,
    tanh_ratio,
)
from .weights import WeightParameter, is_weight, weight_entries

__all__ = [
    "ContactSpring",
    "PositiveParameter",
    "positive",
    "as_positive_parameter",
    "physical_parameters",
    "require_scalar",
    "STIFFNESS_SCALE",
    "DAMPING_SCALE",
    "INERTANCE_SCALE",
    "SATURATION_SCALE",
    "Spring",
    "LinearSpring",
    "TanhSpring",
    "PowerSpring",
    "Damper",
    "LinearDamper",
    "TanhDamper",
    "LocalisedDamper",
    "EndStopSpring",
    "EndStopDamper",
    "Inerter",
    "LinearInerter",
    "tanh_ratio",
    "log_cosh",
    "log_cosh_sqrt",
    "saturating_linear",
    "LearnedSpring",
    "LearnedDamper",
    "LearnedOptions",
    "softplus",
    "softplus_bregman",
    "softplus_difference",
    "sigmoid_difference",
    "WeightParameter",
    "is_weight",
    "weight_entries",
]
