"""PD control of a cart (paper Sec. VI.A), as a closed-loop system for the tuner.

    m q'' = u + d,      u = -k (q + n_q) - b (q' + n_q')

Raw performance input ``w = (w1, w2, w3)`` with ``n_q = 0.01 w1``, ``n_q' = 0.1 w2``, ``d = 5 w3``;
performance output ``y = (100 q, u)``. State ``x = (q, q')`` [m, m/s], starting at rest.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchvm.components import DAMPING_SCALE, STIFFNESS_SCALE, PositiveParameter

__all__ = ["PDCart"]


class PDCart(nn.Module):
    """Closed-loop PD-controlled cart (closed-loop system protocol, see ``docs/INTERFACES.md``).

    Args:
        k: initial stiffness [N/m] (``theta = ln k``).
        b: initial damping [N s/m] (``theta = ln(100 b)``).
        mass: cart mass [kg] (not tuned).

    Attributes:
        tunable: ``{"spring.stiffness": k, "damper.damping": b}`` (:class:`PositiveParameter`; the
            names of the framework-built cart, :func:`~torchvm.systems.cart.pd_cart_closed_loop`).
        input_weights: ``(3,)`` diagonal of ``W_w`` mapping ``w`` to ``(n_q, n_q', d)``.
        output_weights: ``(2,)`` diagonal of ``W_y`` on ``(q, u)``.
        channels: ``{"n_q": w[0:1], "n_qd": w[1:2], "d": w[2:3]}``.
    """

    n_w = 3
    n_y = 2
    channels = {"n_q": slice(0, 1), "n_qd": slice(1, 2), "d": slice(2, 3)}
    uses_input_rate = False

    def __init__(self, k: float = 50.0, b: float = 5.0, mass: float = 1.0):
        super().__init__()
        if not mass > 0:
            raise ValueError(f"mass: must be > 0, got {mass}")
        self.mass = float(mass)
        self.stiffness = PositiveParameter(k, scale=STIFFNESS_SCALE, unit="N/m", name="k")
        self.damping = PositiveParameter(b, scale=DAMPING_SCALE, unit="N*s/m", name="b")
        dtype = self.stiffness.theta.dtype
        self.register_buffer("input_weights", torch.tensor([0.01, 0.1, 5.0], dtype=dtype))
        self.register_buffer("output_weights", torch.tensor([100.0, 1.0], dtype=dtype))

    @property
    def tunable(self) -> dict[str, PositiveParameter]:
        return {"spring.stiffness": self.stiffness, "damper.damping": self.damping}

    def initial_state(self, batch: int) -> Tensor:
        """Cart at rest at the origin, ``(batch, 2)``."""
        return self.input_weights.new_zeros(batch, 2)

    def dynamics(self, t: Tensor, x: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        """``x (B, 2)``, ``w (B, 3)`` -> ``(xdot (B, 2), y (B, 2))``.

        ``k``/``b`` may be scalars or ``(B,)`` (a batch of parameter sets).
        """
        k, b = self.stiffness.value, self.damping.value
        n_q, n_qd, d = (w * self.input_weights).unbind(-1)
        q, qd = x.unbind(-1)
        u = -k * (q + n_q) - b * (qd + n_qd)
        xdot = torch.stack([qd, (u + d) / self.mass], -1)
        y = torch.stack([q, u], -1) * self.output_weights
        return xdot, y
