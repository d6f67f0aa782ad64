"""Building and loading kernels safely, and running eagerly (with one line) where they cannot be:
no compiler, a compiler without OpenMP or libmvec, an unwritable or unloadable cache; the cache
created private, a cache others can write or another user owns refused; one compile for two
processes; tensors off the CPU never reaching a kernel."""

import hashlib
import json
import os
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from torchvm.codegen import build as build_module
from torchvm.codegen.build import BuildError, build, target

ROOT = Path(__file__).resolve().parents[1]
SOURCE = 'extern "C" int tvm_answer() {{ return {}; }}'

# A child process: cart rollouts (fast and eager), a compiled control step and compiled dynamics;
# prints one JSON line.
CHILD = textwrap.dedent("""
    import json, sys, torch
    torch.set_default_dtype(torch.float64)
    from torchvm import Integrator, Metric, load_robot
    from torchvm.rollout import rollout_costs
    from torchvm.signals import sine_bank
    from torchvm.systems.cart import pd_cart_closed_loop
    from torchvm.rigid.compiled import CompiledDynamics
    system, sig = pd_cart_closed_loop(), sine_bank(3, 3)
    fast = rollout_costs(system, sig, Metric(), Integrator(horizon=0.2)).tolist()
    eager = rollout_costs(system, sig, Metric(), Integrator(horizon=0.2, fast=False)).tolist()
    out = {"fast": fast, "eager": eager}
    if "dynamics" in sys.argv:
        robot = load_robot("panda")
        q = torch.rand(4, 7)
        out["dynamics"] = (CompiledDynamics(robot).gravity_torque(q) - __import__("torchvm").gravity_torque(robot, q)).abs().max().item()
    print(json.dumps(out))
""")


def child(env: dict, *args: str) -> tuple[dict, list[str]]:
    full = dict(os.environ, PYTHONPATH=str(ROOT), **env)
    p = subprocess.run([sys.executable, "-c", CHILD, *args], capture_output=True, text=True, env=full, cwd=ROOT, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    lines = [line for line in p.stderr.splitlines() if line.startswith("torchvm:")]
    return json.loads(p.stdout.strip().splitlines()[-1]), lines


def fake_compiler(tmp_path: Path, refuse: str) -> str:
    """A ``g++`` that fails whenever ``refuse`` is among its arguments (like Apple's clang with
    ``-fopenmp``, or a glibc without libmvec for ``-lmvec``)."""
    real = target().compiler
    script = tmp_path / "fake-g++"
    script.write_text(f'#!/bin/sh\nfor a in "$@"; do [ "$a" = "{refuse}" ] && {{ echo "error: unsupported option {refuse}" >&2; exit 1; }}; done\n'
                      f'exec {real} "$@"\n')
    script.chmod(0o755)
    return str(script)


def test_no_compiler_on_path_runs_eagerly_with_one_line(tmp_path):
    bare = tmp_path / "bin"
    bare.mkdir()
    (out, lines) = child({"PATH": str(bare), "CXX": "", "TORCHVM_CACHE": str(tmp_path / "cache")}, "dynamics")
    assert out["fast"] == out["eager"]
    assert out["dynamics"] < 1e-12
    assert len([line for line in lines if "fast path does not apply" in line]) == 1, lines
    assert all("no C++ compiler" in line for line in lines), lines
    assert any("CompiledDynamics.gravity_torque runs eagerly" in line for line in lines), lines


@pytest.mark.slow
@pytest.mark.parametrize("refuse", ["-fopenmp", "-lmvec"])
def test_a_compiler_without_openmp_or_libmvec_still_builds(tmp_path, refuse):
    env = {"CXX": fake_compiler(tmp_path, refuse), "TORCHVM_CACHE": str(tmp_path / "cache")}
    out, lines = child(env)
    assert not any("does not apply" in line for line in lines), lines
    torch.testing.assert_close(torch.tensor(out["fast"]), torch.tensor(out["eager"]), rtol=1e-12, atol=0)
    probe = json.loads(next((tmp_path / "cache" / "kernels").glob("target-*.json")).read_text())
    assert (probe["openmp"] if refuse == "-fopenmp" else probe["mvec_prefix"]) in (False, None)


def test_an_unwritable_cache_runs_eagerly_with_one_line(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    out, lines = child({"TORCHVM_CACHE": str(blocker / "cache")})
    assert out["fast"] == out["eager"]
    assert len(lines) == 1 and "cannot create the kernel cache" in lines[0] and "TORCHVM_CACHE" in lines[0], lines


@pytest.fixture()
def cache(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    monkeypatch.setenv("TORCHVM_CACHE", str(root))
    return root


def test_the_cache_is_created_private(cache):
    build(SOURCE.format(1))
    for folder in (cache, cache / "kernels"):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    (library,) = (cache / "kernels").glob("*.so")
    assert stat.S_IMODE(library.stat().st_mode) & 0o077 == 0


def test_a_cache_that_others_can_write_is_refused(cache):
    build(SOURCE.format(2))
    (cache / "kernels").chmod(0o777)
    with pytest.raises(BuildError, match="writable by group and others"):
        build(SOURCE.format(3))
    (cache / "kernels").chmod(0o700)
    (cache).chmod(0o770)
    with pytest.raises(BuildError, match="writable by group"):
        build(SOURCE.format(3))


@pytest.mark.slow
def test_a_group_writable_cache_sends_the_rollout_to_the_eager_path(tmp_path):
    cache = tmp_path / "shared"
    (cache / "kernels").mkdir(parents=True)
    cache.chmod(0o700)
    (cache / "kernels").chmod(0o775)
    out, lines = child({"TORCHVM_CACHE": str(cache)})
    assert out["fast"] == out["eager"]
    assert len(lines) == 1 and "refusing to load kernels" in lines[0] and "writable by group" in lines[0], lines


@pytest.mark.skipif(os.geteuid() != 0, reason="giving a file to another user needs root")
def test_a_library_another_user_owns_is_refused(cache):
    source = SOURCE.format(4)
    build(source)
    library = build_module.library_path(source, target())
    os.chown(library, 12345, 12345)
    build_module._LOADED.clear()  # noqa: SLF001 - a fresh process
    with pytest.raises(BuildError, match="owned by uid 12345"):
        build(source)


def test_a_library_that_cannot_be_loaded_gives_a_build_error(cache, monkeypatch, capfd):
    """A noexec mount: dlopen fails even on a library built just now (and again after a rebuild);
    the error names the file and says what to do."""
    calls = []

    def refuse(path, *args, **kwargs):
        calls.append(path)
        raise OSError(f"{path}: failed to map segment from shared object")

    monkeypatch.setattr(build_module.ctypes, "CDLL", refuse)
    with pytest.raises(BuildError, match="cannot load the compiled kernel .*noexec"):
        build(SOURCE.format(5))
    source = SOURCE.format(5)  # a cached library this process did not build: rebuilt once, then refused
    with pytest.raises(BuildError, match="cannot load the compiled kernel .*noexec"):
        build(source)
    assert len(calls) == 3 and "building it again" in capfd.readouterr().err


def test_a_truncated_cached_library_is_rebuilt(cache, capfd):
    """A crash or a full disk left half a library in the cache: the next process builds it again
    (with one line) instead of running eagerly for ever."""
    other = build_module.library_path(SOURCE.format(9), target())
    assert build(SOURCE.format(9)).tvm_answer() == 9
    source = SOURCE.format(7)
    library = build_module.library_path(source, target())  # never loaded here: as another process left it
    whole = other.read_bytes()
    library.write_bytes(whole[:1000])  # a library cut short after its build recorded its digest
    library.chmod(0o700)
    library.with_name(library.name + ".sha256").write_text(hashlib.sha256(whole).hexdigest())
    capfd.readouterr()
    assert build(source).tvm_answer() == 7
    err = capfd.readouterr().err
    assert err.count("torchvm:") == 1 and "does not match the SHA-256" in err and "building it again" in err, err


def test_processes_creating_the_cache_together_all_get_it(cache, monkeypatch):
    """Another process creates the first missing folder between this one's check and its mkdir: the
    FileExistsError must not skip the folders below it."""
    real = Path.mkdir
    raced = []

    def racing(self, *args, **kwargs):
        if self == cache and not raced:
            raced.append(self)
            real(self, mode=0o700)  # the other process wins the race
            raise FileExistsError(str(self))
        return real(self, *args, **kwargs)

    monkeypatch.setattr(Path, "mkdir", racing)
    assert build(SOURCE.format(8)).tvm_answer() == 8
    assert raced and (cache / "kernels").is_dir()


def test_two_processes_compile_one_kernel_once(tmp_path):
    """Ranks starting together: one compiles, the other waits for it (a lock per kernel). The
    compiler takes two seconds, so without the lock both would compile."""
    slow = tmp_path / "slow-g++"
    slow.write_text(f'#!/bin/sh\ncase "$*" in *kernel.cpp*) sleep 2;; esac\nexec {target().compiler} "$@"\n')
    slow.chmod(0o755)
    go = tmp_path / "go"
    script = textwrap.dedent(f"""
        import sys, time
        from pathlib import Path
        from torchvm.codegen.build import build, target
        target()
        Path(sys.argv[1]).touch()
        while not Path({str(go)!r}).exists():
            time.sleep(0.01)
        print(build({SOURCE.format(6)!r}, "compiling the test kernel").tvm_answer())
    """)
    env = dict(os.environ, PYTHONPATH=str(ROOT), TORCHVM_CACHE=str(tmp_path / "cache"), CXX=str(slow))
    procs = [subprocess.Popen([sys.executable, "-c", script, str(tmp_path / f"ready{i}")], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True) for i in range(2)]
    deadline = time.time() + 300
    while not all((tmp_path / f"ready{i}").exists() for i in range(2)):
        assert time.time() < deadline and all(p.poll() is None for p in procs), [p.communicate() for p in procs]
        time.sleep(0.01)
    go.touch()
    results = [p.communicate(timeout=300) for p in procs]
    assert [out.strip() for out, _ in results] == ["6", "6"], results
    assert sum(err.count("compiling the test kernel") for _, err in results) == 1, results


def test_tensors_off_the_cpu_never_reach_a_kernel():
    from torchvm import load_robot
    from torchvm.codegen.rows import compile_rows
    from torchvm.rigid.compiled import CompiledDynamics

    kernel = compile_rows(lambda x: torch.sin(x) * 2.0, [3], "a test function")
    with pytest.raises(ValueError, match="input 0 is on meta"):
        kernel(torch.empty(4, 3, device="meta"))
    fd = CompiledDynamics(load_robot("panda"))
    q = torch.empty(2, 7, device="meta")
    assert fd.gravity_torque(q).device.type == "meta"  # the eager function, said once


def test_why_the_fast_path_does_not_apply_names_the_tensor_or_setting():
    from torchvm import Integrator
    from torchvm.fast.rollout import why_not
    from torchvm.systems.cart import pd_cart_closed_loop

    system = pd_cart_closed_loop()
    assert why_not(system, Integrator()) is None
    assert "integrator.adjoint=true" in why_not(system, Integrator(adjoint=True))
    float32 = pd_cart_closed_loop().to(torch.float32)
    name, _ = next(iter(float32.named_parameters()))
    assert f"parameter {name!r} is float32" in why_not(float32, Integrator())
    meta = pd_cart_closed_loop().to("meta")
    assert "is on meta" in why_not(meta, Integrator())
