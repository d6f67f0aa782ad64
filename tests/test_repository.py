"""The repository itself: no tracked file names a path of one particular machine."""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# A path that exists on one machine only: a home or work folder, or a temporary folder's generated
# name. Preceded by neither a word character nor a dot, so the same folder names inside URLs and
# relative paths are not matched. ('~/.cache/…' and '$TORCHVM_CACHE' name every user's own folder, and
# are allowed.) No pattern below matches its own source text, so this file passes its own test.
MACHINE_PATH = re.compile(
    r"(?<![\w.~-])("
    r"/(?:root|work|scratch|mnt/data)/"  # the home of root; shared work folders
    r"|/home/[A-Za-z0-9_.-]+/"  # a user's home on Linux
    r"|/Users/[A-Za-z0-9_.-]+/"  # on macOS
    r"|/private/var/folder[s]/"  # macOS temporary folders
    r"|/tmp/(?:tmp|pytest-of-)[\w-]*"  # tempfile's and pytest's generated names
    r"|[A-Za-z]:\\Users\\"  # Windows
    r")"
)


def machine_paths(text: str) -> list[str]:
    """The machine-specific paths in ``text`` (each match, in order)."""
    return [m.group(0) for m in MACHINE_PATH.finditer(text)]


def tracked_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True, timeout=60)
    except (OSError, subprocess.SubprocessError):
        pytest.skip("not a git checkout (or no git): the tracked files are unknown")
    return [ROOT / name for name in out.stdout.decode().split("\0") if name]


def test_the_pattern_finds_machine_paths_and_only_those():
    sep = "/"  # built at run time, so that this file does not name the paths it looks for
    bad = [sep + "root" + sep + ".cache", sep + "home" + sep + "alice" + sep + "x.py", sep + "work" + sep + "notes",
           sep + "tmp" + sep + "tmpab12_x", sep + "Users" + sep + "bob" + sep, "C:\\Users\\bob"]
    for path in bad:
        assert machine_paths(f"see `{path}` here") == [machine_paths(path)[0]], path
    good = ["~/.cache/torchvm/kernels", "$TORCHVM_CACHE/kernels", "experiments/results/pd_cart/table.md",
            "https://example.org" + sep + "work" + sep + "x", "the framework" + sep + "works", "/usr/bin/env bash"]
    for text in good:
        assert machine_paths(text) == [], text


def test_no_tracked_file_names_a_path_of_one_machine():
    files = tracked_files()
    assert any(f.name == "pyproject.toml" for f in files)
    offenders = []
    for path in files:
        if not path.is_file():  # deleted in the work tree, not yet committed
            continue
        data = path.read_bytes()
        if b"\0" in data[:8192]:  # binary (figures, tensors): no text to read
            continue
        for lineno, line in enumerate(data.decode("utf-8", "replace").splitlines(), 1):
            offenders += [f"{path.relative_to(ROOT)}:{lineno}: {hit}" for hit in machine_paths(line)]
    assert not offenders, "machine-specific paths in tracked files:\n" + "\n".join(offenders)
