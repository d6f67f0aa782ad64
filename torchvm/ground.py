"""The ground under a legged robot: one compliant point contact per named foot point, as the
``environment`` of a :class:`~torchvm.closed_loop.ClosedLoop`.

:func:`ground_contact` builds that environment — a :class:`~torchvm.controller.Controller` without
gravity compensation whose components are :class:`~torchvm.components.GroundContact` elements on
:class:`~torchvm.coordinates.RobotPoint` coordinates — so the loop counts the contacts' stored
energy and dissipation in its energy audit like any other passive element.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import torch
from torch import Tensor

from .components import GroundContact, PositiveParameter
from .controller import Controller
from .coordinates import RobotPoint
from .rigid.model import RigidBodyModel

__all__ = ["ground_contact"]


def ground_contact(
    robot: RigidBodyModel,
    feet: Mapping[str, tuple[str, Sequence[float] | Tensor]],
    stiffness: float = 2.0e5,
    damping: float = 2.0e3,
    friction: float = 0.8,
    exponent: float = 1.5,
    slip_velocity: float = 0.01,
    heights: Mapping[str, float | Tensor] | None = None,
) -> Controller:
    """The ground as an environment: ``{foot: (link, point in the link frame)}`` each against the
    plane ``z = heights[foot]`` (default 0; a float or one per scenario (B,)), with the
    Hunt–Crossley normal force ``max(0, k δⁿ + λ δⁿ δ̇)`` and regularised Coulomb friction of
    :class:`~torchvm.components.GroundContact` (``stiffness`` k [N/mⁿ], ``damping`` λ [N·s/mⁿ⁺¹],
    ``friction`` μ, ``exponent`` n, ``slip_velocity`` ε [m/s]); the parameters are shared by the
    feet. Raises ``ValueError`` naming the foot for a link the robot does not have or a height
    given for an unknown foot."""
    if not feet:
        raise ValueError("ground_contact: no feet given")
    heights = dict(heights or {})
    unknown = sorted(set(heights) - set(feet))
    if unknown:
        raise ValueError(f"ground_contact: heights given for unknown feet {unknown} (feet: {', '.join(feet)})")
    for name, (link, _) in feet.items():
        if link not in robot.link_names:
            raise ValueError(f"ground_contact: foot {name!r} is on link {link!r}, which robot {robot.name!r} does not "
                             f"have; links are {robot.link_names}")
    k = PositiveParameter(stiffness, 1.0, f"N/m^{exponent:g}", "contact stiffness")
    lam = PositiveParameter(damping, 1.0, f"N·s/m^{exponent + 1:g}", "contact damping")
    mu = PositiveParameter(friction, 1.0, "", "friction coefficient")
    components = {
        name: (RobotPoint(link, point), GroundContact(k, lam, mu, exponent, slip_velocity, heights.get(name, 0.0)))
        for name, (link, point) in feet.items()
    }
    return Controller(robot, components, gravity_compensation=False)
