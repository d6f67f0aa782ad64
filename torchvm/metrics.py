"""Cost states and the aggregate input/output cost (paper Sec. V.C).

The performance signals are split as ``w = (w1, w2)``, ``y = (y1, y2)`` by index lists.

- L2 part: ``dc_w1/dt = w1^T w1``, ``dc_y1/dt = y1^T y1``; cost ``sqrt(c_y1(T) / (eps + c_w1(T)))``.
- L-infinity part: ``tau dc/dt = max(c, |s|) - c`` for ``s = w2, y2`` (``|.|`` Euclidean norm), so
  that ``c(T)`` tends to ``sup_t |s(t)|`` as ``tau -> 0``; cost ``c_y2(T) / (eps + c_w2(T))``.
- Aggregate: ``L = L2 part + L-infinity part`` (a part with no signals is absent).

The cost states are extra components of the ODE state, ordered
``[c_w1, c_y1]`` (if L2 is used) then ``[c_w2, c_y2]`` (if L-infinity is used), all starting at 0.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["Metric"]


def _select(s: Tensor, index: tuple[int, ...] | None) -> Tensor:
    return s if index is None else s[:, list(index)]


def _safe_sqrt(r: Tensor) -> Tensor:
    """``sqrt(r)`` for ``r >= 0`` with a zero (instead of infinite) gradient at ``r = 0``."""
    pos = r > 0
    return torch.where(pos, torch.sqrt(torch.where(pos, r, torch.ones_like(r))), torch.zeros_like(r))


def _norm(s: Tensor) -> Tensor:
    """Euclidean norm over the last axis, with a zero (sub)gradient at 0."""
    return torch.linalg.vector_norm(s, dim=-1)


@dataclass(frozen=True)
class Metric:
    """Which inputs/outputs enter which part of the cost, and its settings.

    Attributes:
        l2_inputs, l2_outputs: indices of ``w`` and ``y`` in the L2 part (``None``: all, ``()``: none).
        linf_inputs, linf_outputs: same for the L-infinity part.
        eps: regularisation of the denominators (paper: 1e-6).
        tau: time constant [s] of the L-infinity peak trackers.
    """

    l2_inputs: tuple[int, ...] | None = None
    l2_outputs: tuple[int, ...] | None = None
    linf_inputs: tuple[int, ...] | None = ()
    linf_outputs: tuple[int, ...] | None = ()
    eps: float = 1e-6
    tau: float = 0.01

    def __post_init__(self) -> None:
        if not self.eps > 0:
            raise ValueError(f"metric.eps: must be > 0, got {self.eps}")
        if not self.tau > 0:
            raise ValueError(f"metric.tau: must be > 0, got {self.tau}")
        for part in ("l2", "linf"):
            i, o = getattr(self, f"{part}_inputs"), getattr(self, f"{part}_outputs")
            if (i == ()) != (o == ()):
                raise ValueError(f"metric.{part}: inputs and outputs must be both empty or both non-empty")
        if not (self.uses_l2 or self.uses_linf):
            raise ValueError("metric: both the L2 and the L-infinity parts are empty")

    @property
    def uses_l2(self) -> bool:
        return self.l2_inputs != ()

    @property
    def uses_linf(self) -> bool:
        return self.linf_inputs != ()

    @property
    def n_states(self) -> int:
        """Number of cost states."""
        return 2 * int(self.uses_l2) + 2 * int(self.uses_linf)

    def check_sizes(self, n_w: int, n_y: int) -> None:
        """Raise ``ValueError`` if an index is out of range for a system with sizes ``n_w``, ``n_y``."""
        for field, n in (("l2_inputs", n_w), ("l2_outputs", n_y), ("linf_inputs", n_w), ("linf_outputs", n_y)):
            idx = getattr(self, field)
            for i in idx or ():
                if not 0 <= i < n:
                    raise ValueError(f"metric.{field}: index {i} out of range for size {n}")

    def initial(self, batch: int, like: Tensor) -> Tensor:
        """Zero cost states, shape ``(batch, n_states)``, dtype/device of ``like``."""
        return like.new_zeros(batch, self.n_states)

    def derivative(self, c: Tensor, w: Tensor, y: Tensor) -> Tensor:
        """Time derivative of the cost states.

        Args:
            c: ``(B, n_states)`` cost states.
            w: ``(B, n_w)`` raw performance inputs; y: ``(B, n_y)`` performance outputs.

        Returns:
            ``(B, n_states)``.
        """
        cols = []
        if self.uses_l2:
            w1, y1 = _select(w, self.l2_inputs), _select(y, self.l2_outputs)
            cols.append(torch.stack([torch.linalg.vecdot(w1, w1), torch.linalg.vecdot(y1, y1)], -1))
        if self.uses_linf:
            k = 2 * int(self.uses_l2)
            peaks = torch.stack([_norm(_select(w, self.linf_inputs)), _norm(_select(y, self.linf_outputs))], -1)
            c2 = c[:, k : k + 2]
            cols.append((torch.maximum(c2, peaks) - c2) / self.tau)
        return cols[0] if len(cols) == 1 else torch.cat(cols, -1)

    def parts(self, c: Tensor) -> dict[str, Tensor]:
        """The L2 and L-infinity parts of the cost from final cost states ``(B, n_states)``, each ``(B,)``."""
        out = {}
        k = 0
        if self.uses_l2:
            out["l2"] = _safe_sqrt(c[:, 1] / (self.eps + c[:, 0]))
            k = 2
        if self.uses_linf:
            out["linf"] = c[:, k + 1] / (self.eps + c[:, k])
        return out

    def cost(self, c: Tensor) -> Tensor:
        """Aggregate cost ``L = L2 part + L-infinity part``, shape ``(B,)``."""
        return sum(self.parts(c).values())

    @staticmethod
    def from_names(
        channels: dict[str, slice],
        n_w: int,
        n_y: int,
        l2_inputs: Sequence[str] | str = "all",
        l2_outputs: Sequence[int] | str = "all",
        linf_inputs: Sequence[str] | str = (),
        linf_outputs: Sequence[int] | str = (),
        eps: float = 1e-6,
        tau: float = 0.01,
    ) -> Metric:
        """Build from channel names (inputs) and output indices; ``"all"`` selects everything.

        Raises ``ValueError`` naming the field for an unknown channel or an out-of-range output.
        """

        def inputs(field: str, names) -> tuple[int, ...] | None:
            if names == "all":
                return None
            idx: list[int] = []
            for name in names:
                if name not in channels:
                    raise ValueError(f"metric.{field}: unknown channel {name!r} (channels: {', '.join(channels)})")
                idx += list(range(n_w))[channels[name]]
            return tuple(idx)

        def outputs(field: str, ids) -> tuple[int, ...] | None:
            if ids == "all":
                return None
            return tuple(int(i) for i in ids)

        m = Metric(
            inputs("l2_inputs", l2_inputs),
            outputs("l2_outputs", l2_outputs),
            inputs("linf_inputs", linf_inputs),
            outputs("linf_outputs", linf_outputs),
            eps,
            tau,
        )
        m.check_sizes(n_w, n_y)
        return m
