"""examples/franka: the per-period logic that libfranka's torque callback calls (vmc_tick.c, the
figure-8 reference and the exported step), compiled with the system compiler and run on MuJoCo's
Panda with its own gravity compensation (the Franka's semantics): it moves the robot as the Python
runtime does. The libfranka glue itself (franka_vmc.cpp) needs libfranka, which no registry here
provides: it is not built by the tests."""

import ctypes
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from torchvm.deploy import ControllerRuntime
from torchvm.export import ExportedStep, export
from torchvm.systems.laparoscopy import laparoscopy_system

ROOT = Path(__file__).resolve().parents[1]
CC = shutil.which("cc") or shutil.which("gcc") or shutil.which("clang")


class Tick(ExportedStep):
    """The exported step called through ``vmc_tick`` at t = steps · dt (the reference it is given
    by the caller is ignored: vmc_tick makes its own)."""

    def __init__(self, folder):
        lib = folder / "libvmc.so"
        subprocess.run([CC, "-std=c99", "-O2", "-ffp-contract=off", "-fPIC", "-shared", "-I", str(folder),
                        str(folder / "tvm_controller.c"), str(ROOT / "examples" / "franka" / "vmc_tick.c"), "-lm",
                        "-o", str(lib)], check=True, capture_output=True)
        super().__init__(folder, lib)
        dp = ctypes.POINTER(ctypes.c_double)
        self.lib.vmc_tick.argtypes = [ctypes.c_void_p, ctypes.c_double, dp, dp, dp, dp, ctypes.c_size_t]

    def call(self, q, qd, reference=None, reference_rate=None, nq=None, n_work=None):
        q, qd = (np.ascontiguousarray(x, dtype=np.float64) for x in (q, qd))
        t = self.state.steps / self.manifest["rate"]
        code = self.lib.vmc_tick(ctypes.byref(self.state), t, self._ptr(q), self._ptr(qd), self._ptr(self._tau),
                                 self._ptr(self.work), self.n_work)
        return code, self._tau.copy()


@pytest.mark.skipif(CC is None, reason="no C compiler")
def test_the_callbacks_period_logic_moves_the_plant_as_the_python_runtime(tmp_path):
    pytest.importorskip("mujoco")
    from experiments import mujoco_deploy as md

    loop = laparoscopy_system()
    runtime = ControllerRuntime(loop.controller, "franka", qc0=loop.qc0)
    export(runtime, tmp_path)
    tick = Tick(tmp_path)
    q0 = loop.q0.numpy()
    _, q_py = md.run_mujoco(runtime, q0, 1.0, plant_gravity=True)
    _, q_tick = md.run_mujoco(tick, q0, 1.0, plant_gravity=True)
    assert np.abs(q_tick - q_py).max() <= 1e-9 and np.abs(q_py - q0).max() > 1e-4
    held = tick._tau.copy()
    code, tau = tick.call(np.full(7, np.nan), np.zeros(7))
    assert tick.fault_name(code) == "nonfinite_input"
    np.testing.assert_array_equal(tau, held)  # the callback sends it and finishes the motion
