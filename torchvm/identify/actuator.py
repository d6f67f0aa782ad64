"""The applied torque of a logged command sequence: zero-order hold, transport delay and a
first-order lag, in closed form.

A controller sends ``u[k]`` at ``t_k = t_0 + k h`` and holds it; the actuator of joint ``j``
receives it ``d_j`` later (transport delay) and follows it with the lag ``T_j``
(``T τ̇_a = u − τ_a``). Between the switching times ``s_k = t_k + d`` the input is constant, so the
lag has the exact solution::

    τ_a(s_{k+1}) = a τ_a(s_k) + (1 − a) u[k],            a = e^{−h/T}
    τ_a(t)       = e^{−(t − s_k)/T} τ_a(s_k) + (1 − e^{−(t − s_k)/T}) u[k],   s_k <= t < s_{k+1}

Before the log (``t < s_0``) the actuator is at rest at ``u[0]``. The recursion is evaluated as a
convolution with the kernel ``(1 − a) a^i`` cut where it is below ``e^{−40}`` of its first entry,
so the result is differentiable in the lag, the delay and the commands (the tests compare its
gradients with finite differences). ``T = 0`` is the delayed zero-order hold itself.

The closed-loop tuning model uses a continuous approximation of the same actuator (a Padé delay
in series with the lag, :class:`torchvm.closed_loop.ClosedLoop`'s ``plant``); this exact form is the
one a sampled log is replayed with.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = ["applied_torque", "switch_values"]

#: The kernel of the lag recursion is cut where ``a^i < e^{−KERNEL_DECAY}``.
KERNEL_DECAY = 40.0


def switch_values(u: Tensor, period: float, lag: Tensor) -> Tensor:
    """``τ_a(s_k)`` (N, n) at the switching times, for commands ``u`` (N, n) held for ``period``
    and per-joint lags ``lag`` (n,) (module docstring; a joint with ``lag = 0`` gives ``u[k − 1]``)."""
    N, n = u.shape
    lag = lag.to(u)
    positive = lag > 0
    safe = torch.where(positive, lag, torch.ones_like(lag))
    a = torch.where(positive, torch.exp(-period / safe), torch.zeros_like(lag))  # (n,)
    longest = float((lag.detach().max() if n else torch.tensor(0.0)))
    K = max(2, math.ceil(KERNEL_DECAY * longest / period) + 2) if longest > 0 else 2
    powers = torch.arange(K, dtype=u.dtype, device=u.device)
    kernel = (1 - a)[:, None] * a[:, None] ** powers  # (n, K): weight of u[k - 1 - i]
    # y_k = Σ_i kernel_i u[k - 1 - i] with u[j] = u[0] for j < 0 (at rest before the log)
    padded = torch.cat((u[:1].expand(K, n), u), 0).T[None]  # (1, n, K + N)
    y = torch.nn.functional.conv1d(padded, kernel.flip(-1)[:, None, :], groups=n)[0].T  # (N + 1, n)
    return y[:N]


def applied_torque(u: Tensor, period: float, lag: Tensor, delay: Tensor, times: Tensor) -> Tensor:
    """``τ_a`` (..., n) at ``times`` (...,) [s after the first command] for commands ``u`` (N, n)
    held for ``period``, lags ``lag`` (n,) and delays ``delay`` (n,) [s] (module docstring)."""
    N, n = u.shape
    lag, delay = lag.to(u), delay.to(u)
    y = switch_values(u, period, lag)  # (N, n)
    t = times.to(u)[..., None]  # (..., 1)
    since = t - delay  # time since the first switch
    k = torch.floor(since.detach() / period).clamp(-1, N - 1)  # the last switch before t
    before = k < 0
    idx = k.clamp(min=0).long()
    cols = torch.arange(n, device=u.device).expand_as(idx)
    y_k, u_k = y[idx, cols], u[idx, cols]
    elapsed = since - idx.to(u) * period
    positive = lag > 0
    safe = torch.where(positive, lag, torch.ones_like(lag))
    decay = torch.where(positive, torch.exp(-elapsed / safe), torch.zeros_like(elapsed))
    tau = decay * y_k + (1 - decay) * u_k
    return torch.where(before, u[0].expand_as(tau), tau)
