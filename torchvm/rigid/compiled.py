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

import torch
from torch import Tensor

from ..codegen.build import BuildError, notice
from ..codegen.expr import Unsupported
from ..codegen.rows import RowKernel, compile_rows
from .dynamics import crba, forward_dynamics, gravity_torque, rnea
from .model import RigidBodyModel

__all__ = ["CompiledDynamics"]


class CompiledDynamics:
    """Compiled dynamics of ``model`` under ``gravity`` (3,) (default (0, 0, −9.81)).

    Where no kernel can be built here (no C++ compiler, an unusable kernel cache) or the states are
    not on the CPU, the eager functions run instead (said once, in one line); the results are the
    same."""

    def __init__(self, model: RigidBodyModel, gravity: Tensor | None = None):
        if model.floating:
            raise ValueError(f"CompiledDynamics: model {model.name!r} has a floating base; it compiles fixed-base "
                             "models only (use the eager functions of torchvm.rigid)")
        self.model, self.gravity = model, gravity
        self._kernels: dict[str, RowKernel | None] = {}
        self._said: set[str] = set()
        m, g = model, gravity
        self._functions = {
            "forward_dynamics": lambda q, qd, tau: forward_dynamics(m, q, qd, tau, gravity=g),
            "rnea": lambda q, qd, qdd: rnea(m, q, qd, qdd, gravity=g),
            "crba": lambda q: crba(m, q),
            "gravity_torque": lambda q: gravity_torque(m, q, gravity=g),
        }

    def _say(self, message: str) -> None:
        if message not in self._said:
            self._said.add(message)
            notice(message)

    def _kernel(self, name: str) -> RowKernel | None:
        if name not in self._kernels:
            n = self.model.nq
            sizes = {"forward_dynamics": (n, n, n), "rnea": (n, n, n), "crba": (n,), "gravity_torque": (n,)}[name]
            try:
                self._kernels[name] = compile_rows(self._functions[name], sizes, f"{name} of {self.model.name or 'a model'}")
            except (BuildError, Unsupported) as exc:
                self._say(f"CompiledDynamics.{name} runs eagerly ({exc})")
                self._kernels[name] = None
        return self._kernels[name]

    def _run(self, name: str, *xs: Tensor) -> Tensor:
        off_cpu = next((x.device for x in xs if x.device.type != "cpu"), None)
        kernel = None
        if off_cpu is not None:
            self._say(f"CompiledDynamics.{name} runs eagerly for states on {off_cpu} (its kernels run on the CPU)")
        else:
            kernel = self._kernel(name)
        if kernel is None:
            with torch.no_grad():
                return self._functions[name](*xs)
        return kernel(*xs)

    def forward_dynamics(self, q: Tensor, qd: Tensor, tau: Tensor) -> Tensor:
        """q̈ (..., n) of ``forward_dynamics(model, q, qd, tau)``."""
        return self._run("forward_dynamics", q, qd, tau)

    def rnea(self, q: Tensor, qd: Tensor, qdd: Tensor) -> Tensor:
        """τ (..., n) of ``rnea(model, q, qd, qdd)``."""
        return self._run("rnea", q, qd, qdd)

    def crba(self, q: Tensor) -> Tensor:
        """M(q) (..., n, n) of ``crba(model, q)``."""
        return self._run("crba", q)

    def gravity_torque(self, q: Tensor) -> Tensor:
        """g(q) (..., n) of ``gravity_torque(model, q)``."""
        return self._run("gravity_torque", q)
