"""Closed loops as a user writes them: directly against the ClosedLoopSystem protocol, with plain
Python settings, and factories for ``train.py system=custom system.factory=user_systems:...``.

- :class:`Oscillator`: a 1-DOF mass on a tuned spring and damper, pulled towards ``targets[0]`` (a
  plain list), scaled by ``gain`` (a plain tensor attribute, not a buffer), with a nested
  :class:`Saturation` module whose setting lives in a dict;
- :class:`MLPCart` (a learned force: 2 hidden layers of 64, tanh, on ``(q, q̇)``) — the learned
  components of a later issue will be built like this;
- factories: :func:`oscillator` (tensors made under the caller's default dtype),
  :func:`float32_oscillator` (float32 on purpose).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from torchvm.components import DAMPING_SCALE, STIFFNESS_SCALE, PositiveParameter
from torchvm.systems import PDCart


class Saturation(nn.Module):
    """``limit tanh(u / limit)`` with ``limit`` in a settings dict."""

    def __init__(self, limit: float):
        super().__init__()
        self.settings = {"limit": limit}

    def forward(self, u: Tensor) -> Tensor:
        limit = self.settings["limit"]
        return limit * torch.tanh(u / limit)


class Oscillator(nn.Module):
    """``m q̈ = sat(gain (-k (q - targets[0]) - b q̇)) + d``; ``w = (d,)``, ``y = (q, u)``."""

    n_w = 1
    n_y = 2
    channels = {"d": slice(0, 1)}
    uses_input_rate = False

    def __init__(self, k: float = 20.0, b: float = 2.0, target: float = 0.0, limit: float = 50.0, dtype=None):
        super().__init__()
        self.stiffness = PositiveParameter(torch.tensor(k, dtype=dtype), scale=STIFFNESS_SCALE, unit="N/m", name="k")
        self.damping = PositiveParameter(torch.tensor(b, dtype=dtype), scale=DAMPING_SCALE, unit="N*s/m", name="b")
        self.targets = [target]
        self.gain = torch.tensor(1.0, dtype=dtype)
        self.saturation = Saturation(limit)
        self.register_buffer("mass", torch.tensor(1.0, dtype=dtype))

    @property
    def tunable(self) -> dict[str, PositiveParameter]:
        return {"spring.stiffness": self.stiffness, "damper.damping": self.damping}

    def initial_state(self, batch: int) -> Tensor:
        return self.mass.new_zeros(batch, 2)

    def dynamics(self, t: Tensor, x: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        q, qd = x.unbind(-1)
        u = self.saturation(self.gain * (-self.stiffness.value * (q - self.targets[0]) - self.damping.value * qd))
        qdd = (u + w[:, 0]) / self.mass
        return torch.stack([qd, qdd], -1), torch.stack([q, u], -1)


def oscillator(k: float = 20.0, b: float = 2.0, target: float = 0.0) -> Oscillator:
    """A factory as users write one: its tensors take the default dtype of the caller."""
    return Oscillator(k, b, target)


def float32_oscillator(k: float = 20.0, b: float = 2.0) -> Oscillator:
    """A factory that builds in float32 on purpose (the fast path must say why it does not apply)."""
    return Oscillator(k, b, dtype=torch.float32)


class MLPCart(PDCart):
    """The PD cart of paper Sec. VI.A with a learned force ``u_nn = 10 MLP(q + n_q, q̇ + n_q')``
    (2 → 64 → 64 → 1, tanh): ``m q̈ = -k (q + n_q) - b (q̇ + n_q') + u_nn + d``, ``y = (100 q, u)``."""

    def __init__(self, k: float = 50.0, b: float = 5.0, hidden: int = 64, seed: int = 0):
        super().__init__(k, b)
        g = torch.Generator().manual_seed(seed)
        self.policy = nn.Sequential(nn.Linear(2, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 1))
        with torch.no_grad():
            for p in self.policy.parameters():
                p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) / p.shape[-1] ** 0.5)
        self.policy.to(self.input_weights.dtype)

    def dynamics(self, t: Tensor, x: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        n_q, n_qd, d = (w * self.input_weights).unbind(-1)
        q, qd = x.unbind(-1)
        learned = 10.0 * self.policy(torch.stack([q + n_q, qd + n_qd], -1))[:, 0]
        u = -self.stiffness.value * (q + n_q) - self.damping.value * (qd + n_qd) + learned
        return torch.stack([qd, (u + d) / self.mass], -1), torch.stack([q, u], -1) * self.output_weights


def mlp_cart(k: float = 50.0, b: float = 5.0, hidden: int = 64, seed: int = 0) -> MLPCart:
    return MLPCart(k, b, hidden, seed)


class ScalarLoop(nn.Module):
    """A one-state loop written against the protocol: ``ẋ = rhs(a, x, w, c)``, ``y = out(x, w)``,
    with one tuned positive parameter ``a`` (``tunable`` name ``name``) and optional per-scenario
    data ``c`` (B, 1) (as the laparoscopy loop has its RCMs; ``None``: none)."""

    uses_input_rate = False

    def __init__(self, a: float, rhs, out=lambda x, w: x, n_w: int = 1, n_y: int = 1, name: str = "a", rows=None):
        super().__init__()
        from torchvm.system import register_scenario_buffer

        self.n_w, self.n_y = n_w, n_y
        self.channels = {"w": slice(0, n_w)}
        self.tunable = nn.ModuleDict({name: PositiveParameter(a, name=name)})
        self.name, self.rhs, self.out = name, rhs, out
        if rows is not None:
            register_scenario_buffer(self, "c", torch.as_tensor(rows, dtype=torch.float64).reshape(-1, 1))

    def initial_state(self, batch: int) -> Tensor:
        return torch.zeros(batch, 1, dtype=torch.float64)

    def dynamics(self, t: Tensor, x: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        return self.rhs(self.tunable[self.name].value, x, w, getattr(self, "c", None)), self.out(x, w)


class TanhForceLoop(nn.Module):
    """A loop as a new user writes one around a network: a unit mass pulled by a tuned spring and
    damper and by a learned force ``f = MLP(q, q̇)`` (2 → 32 → 32 → 1, tanh; every weight tunable),
    ``q̈ = −k q − b q̇ + f + d``; ``w = (d,)``, ``y = (q, f)``."""

    n_w, n_y, channels, uses_input_rate = 1, 2, {"d": slice(0, 1)}, False

    def __init__(self, k: float = 40.0, b: float = 4.0, hidden: int = 32, seed: int = 0):
        super().__init__()
        self.stiffness = PositiveParameter(k, scale=STIFFNESS_SCALE, unit="N/m", name="k")
        self.damping = PositiveParameter(b, scale=DAMPING_SCALE, unit="N*s/m", name="b")
        g = torch.Generator().manual_seed(seed)
        self.force = nn.Sequential(nn.Linear(2, hidden), nn.Tanh(), nn.Linear(hidden, hidden), nn.Tanh(), nn.Linear(hidden, 1))
        with torch.no_grad():
            for p in self.force.parameters():
                p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) / p.shape[-1] ** 0.5)
        self.to(torch.float64)

    @property
    def tunable(self) -> dict[str, PositiveParameter]:
        return {"spring.stiffness": self.stiffness, "damper.damping": self.damping}

    def initial_state(self, batch: int) -> Tensor:
        return torch.zeros(batch, 2, dtype=torch.float64)

    def dynamics(self, t: Tensor, x: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
        q, qd = x.unbind(-1)
        f = self.force(x)[:, 0]
        qdd = -self.stiffness.value * q - self.damping.value * qd + f + w[:, 0]
        return torch.stack([qd, qdd], -1), torch.stack([q, f], -1)
