"""Thin float64 wrappers around Pinocchio, the independent reference for torchvm's dynamics tests.

Conventions (chosen to match torchvm, see docs/INTERFACES.md):

- Joint order: every vector/matrix in and out of :class:`PinRef` uses ``self.joint_names``.
  By default that is Pinocchio's own order (depth-first over the tree, which can differ from the
  URDF file order and from pytorch-kinematics' order); pass ``joint_order=model.joint_names`` to
  work directly in torchvm's order, or reorder with :meth:`PinRef.perm_to`.
- Coordinates: one coordinate per moving joint (angle for revolute/continuous, displacement for
  prismatic). Pinocchio represents a continuous joint with ``(cos θ, sin θ)``; the conversion is
  done here.
- Body frames: the frame of a moving body is the child-link frame of its joint (= Pinocchio's
  joint frame). Fixed joints become Pinocchio frames; their links' inertia is merged into the
  moving parent body (or into the fixed root, where it has no dynamic effect).
- External wrenches ``fext``: shape ``(n, 6)``, one per moving body in ``joint_names`` order,
  ``[force; torque]`` in world axes, torque about the body-frame origin, acting ON the body.
- Jacobian rows: ``[v; ω]`` in world axes, ``v`` the velocity of the given point.
- Gravity: a 3-vector in the root (world) frame, default ``(0, 0, -9.81)``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np
import pinocchio as pin

__all__ = ["PinRef", "DEFAULT_GRAVITY"]

DEFAULT_GRAVITY = np.array([0.0, 0.0, -9.81])


def _skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) cross-product matrix: skew(a) @ b = a × b."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


class PinRef:
    """Pinocchio reference model built from a URDF (fixed base, float64 numpy).

    Args:
        urdf_path: path of the URDF file.
        joint_order: names of the moving joints in the order used for all inputs/outputs;
            default: Pinocchio's order.
        gravity: (3,) gravity in the world frame; default (0, 0, -9.81).
    """

    def __init__(
        self,
        urdf_path: str | Path,
        joint_order: Sequence[str] | None = None,
        gravity: Sequence[float] | np.ndarray | None = None,
    ) -> None:
        self.model: pin.Model = pin.buildModelFromUrdf(str(urdf_path))
        self.data: pin.Data = self.model.createData()
        m = self.model
        self.pin_joint_names: list[str] = [m.names[j] for j in range(1, m.njoints)]
        for j in range(1, m.njoints):
            if m.joints[j].nv != 1:
                raise ValueError(f"joint {m.names[j]!r} has nv={m.joints[j].nv}; only 1-DoF joints are supported")
        self.n: int = m.nv
        self.joint_names: list[str] = list(joint_order) if joint_order is not None else list(self.pin_joint_names)
        if sorted(self.joint_names) != sorted(self.pin_joint_names):
            raise ValueError(f"joint_order {self.joint_names} is not a permutation of {self.pin_joint_names}")
        # self._p[k] = Pinocchio v-index of self.joint_names[k]
        self._p = self.perm_to(self.joint_names)
        self.set_gravity(DEFAULT_GRAVITY if gravity is None else gravity)

    # ---------------------------------------------------------------- ordering / conversions
    def perm_to(self, joint_names: Sequence[str]) -> np.ndarray:
        """Integer array ``p`` (n,) with ``p[k]`` = Pinocchio v-index of ``joint_names[k]``.

        So ``x_in_names = x_pin[p]`` for vectors and ``M_names = M_pin[np.ix_(p, p)]``.
        """
        missing = [name for name in joint_names if not self.model.existJointName(name)]
        if missing:
            raise ValueError(f"unknown joint names {missing}")
        return np.array([self.model.joints[self.model.getJointId(name)].idx_v for name in joint_names], dtype=int)

    def _to_pin_v(self, x: np.ndarray) -> np.ndarray:
        """(n,) in ``joint_names`` order -> (nv,) in Pinocchio order."""
        x = np.asarray(x, dtype=np.float64).reshape(self.n)
        out = np.empty(self.n)
        out[self._p] = x
        return out

    def _from_pin_v(self, x: np.ndarray) -> np.ndarray:
        """(nv,) in Pinocchio order -> (n,) in ``joint_names`` order."""
        return np.asarray(x)[self._p]

    def _to_pin_q(self, q: np.ndarray) -> np.ndarray:
        """(n,) one coordinate per joint (``joint_names`` order) -> Pinocchio configuration (nq,)."""
        qv = self._to_pin_v(q)
        m = self.model
        qp = np.empty(m.nq)
        for j in range(1, m.njoints):
            jm = m.joints[j]
            if jm.nq == 1:
                qp[jm.idx_q] = qv[jm.idx_v]
            elif jm.nq == 2:  # continuous (unbounded) revolute: (cos, sin)
                qp[jm.idx_q] = np.cos(qv[jm.idx_v])
                qp[jm.idx_q + 1] = np.sin(qv[jm.idx_v])
            else:
                raise ValueError(f"unsupported joint {m.names[j]!r} with nq={jm.nq}")
        return qp

    def _fext_to_pin(self, qp: np.ndarray, fext: np.ndarray) -> list:
        """(n, 6) world-axes wrenches [f; τ about body origin] -> Pinocchio local joint forces."""
        fext = np.asarray(fext, dtype=np.float64).reshape(self.n, 6)
        m, d = self.model, self.data
        pin.forwardKinematics(m, d, qp)
        forces = pin.StdVec_Force()
        for _ in range(m.njoints):
            forces.append(pin.Force.Zero())
        for k, name in enumerate(self.joint_names):
            jid = m.getJointId(name)
            rot = d.oMi[jid].rotation  # joint (= body) frame axes in world
            forces[jid] = pin.Force(rot.T @ fext[k, :3], rot.T @ fext[k, 3:])
        return forces

    def set_gravity(self, gravity: Sequence[float] | np.ndarray) -> None:
        """Set the (3,) world-frame gravity vector."""
        g = np.asarray(gravity, dtype=np.float64).reshape(3)
        self.model.gravity = pin.Motion(g, np.zeros(3))

    def frame_id(self, link_name: str) -> int:
        """Pinocchio frame id of a URDF link (root, moving or fixed-merged)."""
        if not self.model.existFrame(link_name, pin.BODY):
            raise ValueError(f"unknown link {link_name!r}")
        return self.model.getFrameId(link_name, pin.BODY)

    @property
    def link_names(self) -> list[str]:
        """All URDF link names (Pinocchio BODY frames)."""
        return [f.name for f in self.model.frames if f.type == pin.BODY]

    # ---------------------------------------------------------------- dynamics
    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """Joint-space mass matrix M(q), (n, n) (symmetric, full)."""
        M = pin.crba(self.model, self.data, self._to_pin_q(q))
        M = np.triu(M) + np.triu(M, 1).T
        return M[np.ix_(self._p, self._p)]

    def rnea(self, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray, fext: np.ndarray | None = None) -> np.ndarray:
        """Inverse dynamics τ = M q̈ + C q̇ + g − Σ Jᵢᵀ fextᵢ, (n,)."""
        qp = self._to_pin_q(q)
        v, a = self._to_pin_v(qd), self._to_pin_v(qdd)
        if fext is None:
            tau = pin.rnea(self.model, self.data, qp, v, a)
        else:
            tau = pin.rnea(self.model, self.data, qp, v, a, self._fext_to_pin(qp, fext))
        return self._from_pin_v(tau).copy()

    def aba(self, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, fext: np.ndarray | None = None) -> np.ndarray:
        """Forward dynamics q̈ = M⁻¹(τ − C q̇ − g + Σ Jᵢᵀ fextᵢ), (n,)."""
        qp = self._to_pin_q(q)
        v, t = self._to_pin_v(qd), self._to_pin_v(tau)
        if fext is None:
            qdd = pin.aba(self.model, self.data, qp, v, t)
        else:
            qdd = pin.aba(self.model, self.data, qp, v, t, self._fext_to_pin(qp, fext))
        return self._from_pin_v(qdd).copy()

    # ---------------------------------------------------------------- kinematics
    def frame_pose(self, q: np.ndarray, link_name: str) -> np.ndarray:
        """World pose (4, 4) of a link frame."""
        fid = self.frame_id(link_name)
        pin.framesForwardKinematics(self.model, self.data, self._to_pin_q(q))
        return self.data.oMf[fid].homogeneous.copy()

    def point_jacobian(self, q: np.ndarray, link_name: str, point: np.ndarray | None = None) -> np.ndarray:
        """Jacobian (6, n) of a point fixed on a link; rows [v; ω] in world axes, v of the point.

        ``point``: (3,) in the link frame (default: the link-frame origin). Built from the
        LOCAL_WORLD_ALIGNED frame Jacobian (velocity of the frame origin) shifted to the point:
        v_p = v_o + ω × (p − o).
        """
        fid = self.frame_id(link_name)
        qp = self._to_pin_q(q)
        J = pin.computeFrameJacobian(self.model, self.data, qp, fid, pin.LOCAL_WORLD_ALIGNED).copy()
        if point is not None:
            pin.framesForwardKinematics(self.model, self.data, qp)
            r = self.data.oMf[fid].rotation @ np.asarray(point, dtype=np.float64).reshape(3)  # p − o, world axes
            J[:3] = J[:3] - _skew(r) @ J[3:]
        return J[:, self._p]

    # ---------------------------------------------------------------- energies
    def kinetic_energy(self, q: np.ndarray, qd: np.ndarray) -> float:
        """Kinetic energy ½ q̇ᵀ M(q) q̇ (J)."""
        return float(pin.computeKineticEnergy(self.model, self.data, self._to_pin_q(q), self._to_pin_v(qd)))

    def potential_energy(self, q: np.ndarray, include_root: bool = False) -> float:
        """Gravitational potential energy −Σ mᵢ g·cᵢ (J), zero at the world origin height.

        Pinocchio sums over the moving bodies only (with fixed-merged links included in their
        moving parents). ``include_root=True`` adds the constant term of the root link and of the
        links fixed to it (Pinocchio stores them merged in ``model.inertias[0]``).
        """
        pe = float(pin.computePotentialEnergy(self.model, self.data, self._to_pin_q(q)))
        if include_root:
            root = self.model.inertias[0]
            pe -= root.mass * float(self.model.gravity.linear @ root.lever)
        return pe
