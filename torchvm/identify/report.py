"""The identification report: ``report.md`` (identifiability, the parameter table, the validation
torque RMSE per joint) and ``validation.png`` (predicted against measured torque per joint)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..io import save_figure, write_atomic
from ..plant import JOINT_FIELDS, Plant
from ..rigid.regressor import PARAMETER_NAMES
from .fit import FitSettings
from .log import Log
from .pipeline import Identification, predict_torque

__all__ = ["write_report", "validation_rmse", "validation_figure"]


def validation_rmse(result: Identification, logs: Sequence[Log], fit: FitSettings = FitSettings()) -> np.ndarray:
    """The torque RMSE per joint (n,) of the identified plant on ``logs`` (their samples pooled)."""
    errors = [predicted - measured for _, predicted, measured in (predict_torque(result.plant, log, fit) for log in logs)]
    return np.sqrt(np.mean(np.concatenate(errors) ** 2, axis=0))


def _fmt(value: float, std: float) -> str:
    return f"{value:.5g}" + (f" ± {std:.2g}" if math.isfinite(std) else " (not identified)")


def write_report(folder: str | Path, result: Identification, validation: Sequence[Log] = (),
                 fit: FitSettings = FitSettings()) -> dict[str, Path]:
    """Write ``report.md`` (and ``validation.png`` with validation logs) into ``folder``."""
    folder = Path(folder)
    plant, std, ident = result.plant, result.std, result.identifiability
    robot = plant.robot
    lines = ["# Identified plant", "",
             f"{result.samples} regression samples; {ident.rank} base parameters of {len(ident.names)}; condition "
             f"number of the column-scaled base regressor {ident.condition:.4g}.", ""]
    if result.unexcited:
        lines += [f"**Not excited** (not identified; nominal values kept): {', '.join(result.unexcited)}.", ""]
    paths = {}
    if validation:
        rmse = validation_rmse(result, validation, fit)
        lines += ["## Validation (logs not used for fitting)", "", "| joint | torque RMSE [N·m] |", "|---|---|"]
        lines += [f"| {j} | {r:.4f} |" for j, r in zip(robot.joint_names, rmse)]
        lines.append("")
        paths["figure"] = validation_figure(folder / "validation.png", result.plant, validation[0], fit)
        lines += ["![predicted against measured torque](validation.png)", ""]
    lines += ["## Joints", "", "| joint | " + " | ".join(f"{f} [{u}]" for f, u in JOINT_FIELDS.items()) + " |",
              "|---" * (len(JOINT_FIELDS) + 1) + "|"]
    for j, name in enumerate(robot.joint_names):
        cells = [_fmt(float(getattr(plant, f)[j]), float(std.get(f, np.full(plant.nq, math.nan))[j])) for f in JOINT_FIELDS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "## Bodies (dynamic parameters in each body's frame; I about its origin)", "",
              "| body | " + " | ".join(PARAMETER_NAMES) + " |", "|---" * 11 + "|"]
    bodies = [(name, plant.arm[i], std["arm"][i]) for i, name in enumerate(robot.body_names)]
    if plant.payload is not None:
        bodies.append((f"payload (on {plant.flange})", plant.payload, std["payload"]))
    for name, values, errors in bodies:
        lines.append(f"| {name} | " + " | ".join(_fmt(float(v), float(e)) for v, e in zip(values, errors)) + " |")
    lines += ["", "## Base parameters (what the torque regression determines)", "", "| # | combination | value ± std |",
              "|---|---|---|"]
    lines += [f"| {i} | {ident.describe(i)} | {float(ident.values[i]):.5g} ± {float(ident.std[i]):.2g} |" for i in range(ident.rank)]
    write_atomic(folder / "report.md", ("\n".join(lines) + "\n").encode())
    paths["report"] = folder / "report.md"
    return paths


def validation_figure(path: Path, plant: Plant, log: Log, fit: FitSettings = FitSettings(),
                      nominal: Plant | None = None) -> Path:
    """``path`` (PNG): per joint, the torque measured on ``log`` beside the one ``plant`` predicts
    (:func:`~torchvm.identify.pipeline.predict_torque`), with its RMSE; ``nominal``: also the
    prediction of the model it started from, dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, predicted, measured = predict_torque(plant, log, fit)
    before = predict_torque(nominal, log, fit)[1] if nominal is not None else None
    n = plant.nq
    fig, axes = plt.subplots(n, 1, figsize=(8, 1.5 * n), sharex=True)
    for j, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(t, measured[:, j], color="0.6", lw=0.6, label="measured")
        if before is not None:
            ax.plot(t, before[:, j], color="tab:red", lw=0.8, ls="--", label="nominal model")
        ax.plot(t, predicted[:, j], color="tab:blue", lw=0.9, label="identified model")
        rmse = float(np.sqrt(np.mean((predicted[:, j] - measured[:, j]) ** 2)))
        text = f"RMSE {rmse:.3f} N·m"
        if before is not None:
            text += f" (nominal {float(np.sqrt(np.mean((before[:, j] - measured[:, j]) ** 2))):.3f})"
        ax.set_ylabel(f"{plant.robot.joint_names[j]}\n[N·m]", fontsize=8)
        ax.text(0.99, 0.9, text, transform=ax.transAxes, ha="right", va="top", fontsize=8)
    np.atleast_1d(axes)[0].legend(fontsize=8, loc="upper left")
    np.atleast_1d(axes)[-1].set_xlabel("time [s]")
    fig.suptitle("Validation log: predicted against measured joint torque")
    fig.tight_layout()
    save_figure(fig, path)
    plt.close(fig)
    return path
