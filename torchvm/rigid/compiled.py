"""The rigid-body algorithms of one model compiled into C++ kernels, for large batches.

:class:`CompiledDynamics` traces :func:`~torchvm.rigid.dynamics.forward_dynamics`,
:func:`~torchvm.rigid.dynamics.rnea`, :func:`~torchvm.rigid.dynamics.crba` and
:func:`~torchvm.rigid.dynamics.gravity_torque` of a model for one state, with the model's
numbers folded in as constants (:mod:`torchvm.codegen`), and evaluates them on batches of
float64 CPU states in SIMD lanes. Each kernel is compiled on first use and cached on disk.
Forward evaluation only: use the eager functions where gradients are needed.

Example::

    fd = CompiledDynamics(load_robot("panda"))
    qdd = fd.forward_dynamics(q, qd, tau)   # (N, 7) each, equal to forward_dynamics(model, q, qd, tau)
"""

from __future__ import annotations

from torch import Tensor

from ..codegen.rows import RowKernel, compile_rows
from .dynamics import crba, forward_dynamics, gravity_torque, rnea
from .model import RigidBodyModel

__all__ = ["CompiledDynamics"]


class CompiledDynamics:
    """Compiled dynamics of ``model`` under ``gravity`` (3,) (default (0, 0, −9.81))."""

    def __init__(self, model: RigidBodyModel, gravity: Tensor | None = None):
        self.model, self.gravity = model, gravity
        self._kernels: dict[str, RowKernel] = {}

    def _kernel(self, name: str) -> RowKernel:
        kernel = self._kernels.get(name)
        if kernel is None:
            m, g, n = self.model, self.gravity, self.model.nq
            functions = {
                "forward_dynamics": (lambda q, qd, tau: forward_dynamics(m, q, qd, tau, gravity=g), (n, n, n)),
                "rnea": (lambda q, qd, qdd: rnea(m, q, qd, qdd, gravity=g), (n, n, n)),
                "crba": (lambda q: crba(m, q), (n,)),
                "gravity_torque": (lambda q: gravity_torque(m, q, gravity=g), (n,)),
            }
            fn, sizes = functions[name]
            kernel = self._kernels[name] = compile_rows(fn, sizes, f"{name} of {m.name or 'a model'}")
        return kernel

    def forward_dynamics(self, q: Tensor, qd: Tensor, tau: Tensor) -> Tensor:
        """q̈ (..., n) of ``forward_dynamics(model, q, qd, tau)``."""
        return self._kernel("forward_dynamics")(q, qd, tau)

    def rnea(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """τ (..., n) of ``rnea(model, q, qd, qdd)``."""
        return self._kernel("rnea")(q, qd, qdd)

    def crba(self, q: Tensor) -> Tensor:
        """M(q) (..., n, n) of ``crba(model, q)``."""
        return self._kernel("crba")(q)

    def gravity_torque(self, q: Tensor) -> Tensor:
        """g(q) (..., n) of ``gravity_torque(model, q)``."""
        return self._kernel("gravity_torque")(q)
