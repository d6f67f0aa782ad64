"""``python -m torchvm.identify LOG.npz [LOG.npz ...] --robot NAME_OR_URDF --out DIR [--validate LOG.npz]``

Identifies the plant behind the logs (:func:`torchvm.identify.identify`) and writes into ``DIR``:
``plant.json`` (every parameter with its standard error, the base parameters, what the data could
not identify), ``robot.urdf`` (the robot with the identified inertials; Pinocchio loads it),
``report.md`` (the parameter table and the validation RMSE) and, with ``--validate``,
``validation.png`` (predicted against measured torque per joint). A progress bar runs while it
fits. Errors (a bad log, an unexcited joint, a missing file) are one line naming the file and the
field, with exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch


def _payload(text: str | None):
    """``MASS,CX,CY,CZ,IXX,IYY,IZZ`` -> (mass, com, inertia) of the nominal payload."""
    from torchvm.rigid.dynamics import BodyInertias

    if text is None:
        return None
    values = [float(v) for v in text.split(",")]
    if len(values) != 7:
        raise ValueError(f"--payload-inertial: 7 numbers MASS,CX,CY,CZ,IXX,IYY,IZZ, got {len(values)}")
    t = torch.tensor(values, dtype=torch.float64)
    return BodyInertias(t[0], t[1:4], torch.diag(t[4:]))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m torchvm.identify", description=__doc__.split("\n\n")[1])
    ap.add_argument("logs", nargs="+", type=Path, help="the logs to fit (.npz, torchvm.identify.Log)")
    ap.add_argument("--robot", required=True, help="a bundled robot name (panda) or a URDF file")
    ap.add_argument("--out", type=Path, required=True, help="the folder to write")
    ap.add_argument("--validate", type=Path, action="append", default=[], help="a log not used for fitting")
    ap.add_argument("--flange", default=None,
                    help="the link the payload is fixed to (default: the robot's last link when --payload-inertial is "
                         "given or the logs hold runs with the payload both on and off; else no separate payload)")
    ap.add_argument("--payload-inertial", default=None,
                    help="the nominal payload MASS,CX,CY,CZ,IXX,IYY,IZZ in the flange frame (the prior where the logs "
                         "cannot see it; default 0.1 kg at the flange)")
    ap.add_argument("--cutoff", type=float, default=10.0, help="low-pass cut-off [Hz] (default 10)")
    ap.add_argument("--no-refine", action="store_true", help="stage 1 only (no lag, delay or smoothing)")
    ap.add_argument("--windows", type=int, default=16, help="shooting windows of stage 2 (default 16)")
    ap.add_argument("--iterations", type=int, default=10, help="Levenberg-Marquardt iterations of stage 2 (default 10)")
    ap.add_argument("--allow-unexcited", action="store_true",
                    help="fit the other joints when a joint was not excited (its parameters are reported as not identified)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    a = ap.parse_args(argv)
    torch.set_default_dtype(torch.float64)
    from torchvm.identify import FitSettings, Log, RefineSettings, identify, nominal_plant
    from torchvm.identify.report import write_report
    from torchvm.rigid import bundled_urdf, load_robot
    from torchvm.rigid.dynamics import BodyInertias

    try:
        source = bundled_urdf(a.robot) if not a.robot.endswith(".urdf") else Path(a.robot)
        robot = load_robot(source)
        payload = _payload(a.payload_inertial)
        logs = [Log.load(p) for p in a.logs]
        flange = a.flange
        if flange is None and (payload is not None or len({log.payload for log in logs}) == 2):
            flange = robot.link_names[-1]
        if flange is not None and payload is None:
            payload = BodyInertias(torch.tensor(0.1), torch.zeros(3), 1e-4 * torch.eye(3))
        nominal = nominal_plant(robot, payload, flange)
        validation = [Log.load(p) for p in a.validate]
        for log in logs + validation:
            log.check_robot(robot.nq, robot.name)
        fit = FitSettings(cutoff=a.cutoff, allow_unexcited=a.allow_unexcited)
        refine = None if a.no_refine else RefineSettings(windows=a.windows, iterations=a.iterations)
        result = identify(logs, nominal, fit, refine, progress=not a.quiet)
        paths = result.save(a.out, source)
        paths |= write_report(a.out, result, validation, fit)
    except (ValueError, FileNotFoundError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for path in paths.values():
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())

