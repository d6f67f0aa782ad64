"""The fast path: closed-loop rollouts compiled from the framework's own code.

A system's augmented right-hand side is traced once (``make_fx``) into a straight-line scalar
program (:mod:`torchvm.codegen`), differentiated symbolically, and emitted as one C++ kernel that
integrates every scenario over the whole horizon with torchdiffeq's fixed-step schemes, with the
discrete adjoint or the forward sensitivities for the gradients (:mod:`torchvm.fast.kernel`).
:func:`torchvm.rollout.final_state` uses it by default where it applies
(:mod:`torchvm.fast.rollout`); the eager torchdiffeq path stays the reference it is tested against.
"""

from .program import Unavailable

__all__ = ["Unavailable"]
