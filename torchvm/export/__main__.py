"""``python -m torchvm.export RUN --target c|franka --out DIR``: see :mod:`torchvm.export`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..deploy import TARGETS, RobotInterface
from . import export_run


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m torchvm.export", description=(
        "Export a tuned run's controller as a self-contained C99 control step (source, header, CMakeLists.txt "
        "and a replay main)."))
    ap.add_argument("run", type=Path, help="a run folder or its tuned_params.json")
    ap.add_argument("--target", required=True, choices=["c", "franka"],
                    help="c: a plain C step for any robot (give --gravity); franka: a Panda through libfranka "
                         "(gravity by the robot, 1000 N·m/s torque rate, the Panda's torque limits)")
    ap.add_argument("--out", type=Path, required=True, help="the folder to write")
    ap.add_argument("--gravity", choices=["controller", "robot"],
                    help="--target c: who compensates gravity (controller: simulators; robot: a robot that adds its own)")
    ap.add_argument("--torque-rate-limit", type=float, default=None, help="--target c: largest |dtau/dt| per joint [N·m/s]")
    ap.add_argument("--rate", type=float, default=1000.0, help="--target c: control rate [Hz]")
    ap.add_argument("--max-energy", type=float, default=1.0, help="largest stored energy [J] (default 1)")
    ap.add_argument("--scenario", type=int, default=0, help="which scenario's setup (per-scenario systems)")
    ap.add_argument("--trust-code", action="store_true",
                    help="allow a run whose config names a dotted-path factory (package.module:function) to import "
                         "and call it; without it such a run is refused (a run folder is data, not code)")
    a = ap.parse_args(argv)
    if a.target == "franka":
        if a.gravity not in (None, "robot") or a.torque_rate_limit is not None or a.rate != 1000.0:
            ap.error("--target franka is a preset (gravity by the robot, 1000 N·m/s, 1 kHz): drop --gravity/"
                     "--torque-rate-limit/--rate, or use --target c")
        target = TARGETS["franka"]
    else:
        if a.gravity is None:
            ap.error("--target c needs --gravity controller|robot (a robot that adds its own gravity compensation, "
                     "such as a Franka, must get torques without it)")
        try:
            target = RobotInterface(a.gravity, a.torque_rate_limit, a.rate, name="c")
        except ValueError as exc:
            ap.error(str(exc))
    try:
        paths = export_run(a.run, target, a.out, scenario=a.scenario, max_energy=a.max_energy, trust_code=a.trust_code)
    except (ValueError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    for path in paths.values():
        print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
