"""From logs to an identified plant: both stages, the checks and the result.

:func:`identify` checks the logs (the robot's joint count; every joint excited), runs stage 1
(:mod:`torchvm.identify.fit`: the regression, identifiability, the physical fit) and stage 2
(:mod:`torchvm.identify.refine`: lag, delay, smoothing by simulation error) and returns an
:class:`Identification`: the plant, every parameter's standard error, the base parameters and what
the data could not identify. :func:`predict_torque` is the identified model's torque prediction on
a log (the validation), :meth:`Identification.save` writes the plant folder
(:mod:`torchvm.identify.files`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from .files import save_plant
from .fit import FitSettings, IdentificationError, Identifiability, consistent_fit, identifiability, prepare, regression
from .log import Log
from ..plant import Plant
from .refine import RefineSettings, refine, windows_of

__all__ = ["Identification", "identify", "predict_torque", "excitation"]


@dataclass(frozen=True, eq=False)
class Identification:
    """The result of :func:`identify`.

    Attributes:
        plant: the identified plant; nominal: the one it started from.
        std: standard errors ``{"arm": (n, 10), "payload": (10,), field: (n,)}`` (nan: not
            identified on its own).
        identifiability: stage 1's :class:`~torchvm.identify.fit.Identifiability`.
        stage1, stage2: the optimisers' reports (``stage2`` is ``None`` when it did not run).
        unexcited: the joints the logs did not move (allowed by ``allow_unexcited``).
        samples: the number of regression samples.
    """

    plant: Plant
    nominal: Plant
    std: dict
    identifiability: Identifiability
    stage1: dict
    stage2: dict | None
    unexcited: list[str] = field(default_factory=list)
    samples: int = 0

    def identifiable(self) -> dict[str, Tensor]:
        """``{"arm": (n, 10), "payload": (10,)}`` bool: the inertial parameters the data sees."""
        mask = self.identifiability.identifiable
        n = self.plant.nq
        out = {"arm": mask[: 10 * n].reshape(n, 10)}
        if self.plant.payload is not None:
            out["payload"] = mask[10 * n : 10 * n + 10]
        return out

    def summary(self) -> dict:
        """The identifiability and fit statistics for ``plant.json`` and the report."""
        ident = self.identifiability
        base = [{"combination": ident.describe(i), "value": float(ident.values[i]), "std": float(ident.std[i])}
                for i in range(ident.rank)]
        unseen = [name for name, ok in zip(ident.names, ident.identifiable.tolist()) if not ok]
        return {"identifiability": {"rank": ident.rank, "parameters": len(ident.names),
                                    "condition_number": ident.condition, "base_parameters": base,
                                    "not_identifiable": unseen, "unexcited_joints": list(self.unexcited)},
                "fit": {"samples": self.samples, "residual_rms": ident.residual.tolist(),
                        "stage1": {k: v for k, v in self.stage1.items() if k != "std"},
                        "stage2": None if self.stage2 is None else {k: v for k, v in self.stage2.items() if k != "std"}}}

    def save(self, folder: str | Path, source_urdf: str | Path) -> dict[str, Path]:
        """Write ``plant.json`` and ``robot.urdf`` (:func:`torchvm.identify.files.save_plant`)."""
        return save_plant(folder, self.plant, source_urdf, self.std, self.identifiable(), self.summary())


def excitation(logs: Sequence[Log], threshold: float) -> tuple[np.ndarray, list[int]]:
    """Each joint's RMS velocity over ``logs`` (n,) and the joints below ``threshold`` [rad/s]."""
    qd = np.concatenate([log.qd for log in logs])
    rms = np.sqrt(np.mean(qd**2, axis=0))
    return rms, [int(j) for j in np.flatnonzero(rms < threshold)]


def identify(logs: Sequence[Log], nominal: Plant, fit: FitSettings = FitSettings(),
             refinement: RefineSettings | None = RefineSettings(), progress: bool = False) -> Identification:
    """Identify the plant behind ``logs``, starting from ``nominal`` (module docstring).

    Raises :class:`~torchvm.identify.log.LogError` for a log of another robot and
    :class:`~torchvm.identify.fit.IdentificationError` for no logs or an unexcited joint (unless
    ``fit.allow_unexcited``: it is then reported, its parameters not identified)."""
    from tqdm.auto import tqdm

    logs = list(logs)
    if not logs:
        raise IdentificationError("identify: no logs")
    for log in logs:
        log.check_robot(nominal.nq)
    rms, unexcited = excitation(logs, fit.excitation)
    names = [nominal.robot.joint_names[j] for j in unexcited]
    if unexcited and not fit.allow_unexcited:
        detail = ", ".join(f"{nominal.robot.joint_names[j]} ({rms[j]:.2g} rad/s)" for j in unexcited)
        raise IdentificationError(
            f"identify: joints not excited (RMS velocity below {fit.excitation} rad/s): {detail}. Their friction and "
            "armature, and the inertial parameters only they move, cannot be identified: excite them "
            "(python -m torchvm.identify.excite), or allow it (--allow-unexcited) to keep their nominal values, "
            "reported as not identified")
    total = 4 + (refinement.iterations if refinement is not None else 0)
    with tqdm(total=total, disable=not progress, desc="identify", dynamic_ncols=True) as bar:
        bar.set_postfix(stage="filtering")
        samples = prepare(logs, nominal, fit)
        bar.update(1)
        bar.set_postfix(stage="regression")
        reg = regression(samples, nominal, fit.smoothing)
        ident = identifiability(reg, fit.rank_tolerance, nominal.nq)
        bar.update(1)
        bar.set_postfix(stage="physical fit", condition=f"{ident.condition:.3g}")
        plant, info1 = consistent_fit(reg, ident, replace(nominal, smoothing=torch.full((nominal.nq,), fit.smoothing)), fit)
        bar.update(1)
        std = _split_std(info1["std"], plant)
        info2 = None
        if refinement is not None:
            bar.set_postfix(stage="simulation error")
            windows = windows_of(logs, plant, refinement, fit)
            prior = {k: std[k] for k in ("viscous", "coulomb", "armature") if k in refinement.free}
            plant, info2 = refine(plant, windows, refinement, prior,
                                  progress=lambda it, cost: (bar.update(1), bar.set_postfix(stage="simulation error", cost=f"{cost:.4g}")))
            std.update({k: v.detach() for k, v in info2["std"].items()})
            info2 = {**info2, "history": list(info2["history"])}
        bar.update(bar.total - bar.n)
    for j in unexcited:  # nothing about these joints came from the data
        for key in ("viscous", "coulomb", "offset", "armature", "lag", "delay", "smoothing"):
            std[key] = std[key].clone()
            std[key][j] = math.nan
    return Identification(plant, nominal, std, ident, info1, info2, names, len(samples))


def _split_std(std: Tensor, plant: Plant) -> dict[str, Tensor]:
    n = plant.nq
    out = {"arm": std[: 10 * n].reshape(n, 10)}
    k = 10 * n
    if plant.payload is not None:
        out["payload"] = std[k : k + 10]
        k += 10
    for i, name in enumerate(("viscous", "coulomb", "offset", "armature")):
        out[name] = std[k + i * n : k + (i + 1) * n]
    for name in ("lag", "delay", "smoothing"):
        out[name] = torch.full((n,), math.nan)
    return out


def predict_torque(plant: Plant, log: Log, fit: FitSettings = FitSettings()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The identified model's torque on a log (its filtered ``q``, ``q̇``, ``q̈``; the edges dropped):
    ``(t, predicted, measured)`` (N', n), the measured torque raw (the sensed one, else the one
    applied) and not thinned, so that the RMS of their difference includes the sensor's noise."""
    from scipy.signal import butter, filtfilt

    from .fit import applied_command

    log.check_robot(plant.nq)
    b, a = butter(fit.order, fit.cutoff / (0.5 / log.period))
    q, qd = filtfilt(b, a, log.q, axis=0), filtfilt(b, a, log.qd, axis=0)
    qdd = np.gradient(qd, log.period, axis=0)
    edge = int(round(fit.edge / log.period))
    keep = slice(edge, len(log) - edge)
    t = lambda x: torch.from_numpy(np.ascontiguousarray(x[keep]))  # noqa: E731
    with torch.no_grad():
        predicted = plant.inverse_dynamics(t(q), t(qd), t(qdd), payload=log.payload).numpy()
    measured = log.tau_measured if log.tau_measured is not None else applied_command(log, plant)
    return log.t[keep], predicted, measured[keep]
