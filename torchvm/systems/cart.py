"""The PD cart of paper Sec. VI.A built with the framework: a 1-DOF prismatic robot (a 1 kg
body on a rail, no gravity), a virtual spring ``k`` and damper ``b`` on its joint coordinate.

    m q̈ = u + d,   u = −k (q + n_q) − b (q̇ + n_q̇)

Channels: ``n_q = 0.01 w₁`` (position noise), ``n_qd = 0.1 w₂`` (velocity noise), ``d = 5 w₃``
(force on the cart). Output ``y = (100 q, u)``. Tuned parameters ``spring.stiffness`` = k
(θ = ln k) and ``damper.damping`` = b (θ = ln 100 b). :class:`~torchvm.systems.pd_cart.PDCart` is the same system written out by
hand, vectorised over parameter sets (used for cost landscapes); a test checks they agree.
"""

from __future__ import annotations

from ..closed_loop import Channel, ClosedLoop, Output
from collections.abc import Mapping

from ..components import DAMPING_SCALE, STIFFNESS_SCALE, LearnedOptions, LinearDamper, LinearSpring, PositiveParameter
from ..controller import Controller
from ..coordinates import RobotJoints
from ..structures import Body, rigid_tree

__all__ = ["pd_cart_closed_loop", "INPUT_WEIGHTS", "OUTPUT_WEIGHTS"]

INPUT_WEIGHTS = {"n_q": 0.01, "n_qd": 0.1, "d": 5.0}
OUTPUT_WEIGHTS = {"q": 100.0, "u": 1.0}


def pd_cart_closed_loop(k: float = 50.0, b: float = 5.0, mass: float = 1.0, learned: Mapping | None = None) -> ClosedLoop:
    """The PD cart as a :class:`ClosedLoop` (state ``x = (q, q̇)``, at rest at 0).

    ``learned``: ``{"spring": options, "damper": options}`` puts a learned spring (a convex learned
    potential on q with linear part k) or a learned damper (a learned damping law with linear part b)
    in place of the linear one (:class:`~torchvm.components.LearnedOptions`; their networks are the
    tunable ``spring.network`` / ``damper.network``)."""
    if not mass > 0:
        raise ValueError(f"mass: must be > 0, got {mass}")
    learned = dict(learned or {})
    unknown = sorted(set(learned) - {"spring", "damper"})
    if unknown:
        raise ValueError(f"learned.{unknown[0]}: unknown component (components: spring, damper)")
    cart = rigid_tree([Body("cart", "prismatic", (1.0, 0.0, 0.0), mass=float(mass))], name="cart")
    position = RobotJoints(["cart"])
    stiffness = PositiveParameter(k, STIFFNESS_SCALE, "N/m", "k")
    damping = PositiveParameter(b, DAMPING_SCALE, "N*s/m", "b")
    spring = (LearnedOptions.parse("learned.spring", learned["spring"]).spring(stiffness, 1, "spring network")
              if "spring" in learned else LinearSpring(stiffness))
    damper = (LearnedOptions.parse("learned.damper", learned["damper"]).damper(damping, 1, "damper network")
              if "damper" in learned else LinearDamper(damping))
    controller = Controller(cart, {"spring": (position, spring), "damper": (position, damper)}, gravity_compensation=False)
    channels = {
        "n_q": Channel("q_noise", INPUT_WEIGHTS["n_q"]),
        "n_qd": Channel("qd_noise", INPUT_WEIGHTS["n_qd"]),
        "d": Channel("force", INPUT_WEIGHTS["d"], at=position),
    }
    outputs = {"q": Output(position, OUTPUT_WEIGHTS["q"]), "u": Output("control", OUTPUT_WEIGHTS["u"])}
    return ClosedLoop(controller, [0.0], channels, outputs)
