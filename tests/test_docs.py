"""The documentation site (docs/): every tutorial's code runs as written, the API reference lists the
public modules, the results pages are all included, and the README stays short.

A page's code runs as a reader would run it, in a fresh folder:

- a ```` ```{code-block} python ```` with ``:caption: NAME.py`` is a file the reader saves: it is
  written into the folder first (and the folder is on the module path);
- the ```` ```python ```` blocks run in order in one namespace, with the folder as working directory;
- the ```` ```bash ```` blocks run where they stand, in the same folder (``python train.py`` is the
  repository's ``train.py``, ``python`` this interpreter). ```` ```console ```` blocks are shown,
  not run.

The long pages (those that compile kernels or run ``train.py``) are marked slow; the docs build itself
(``sphinx-build -W``) runs in CI (``.ci/run``).
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
TUTORIALS = DOCS / "tutorials"

FENCE = re.compile(r"^```(\{code-block\} python|python|bash)[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)


def blocks(page: Path) -> list[tuple[str, str, str | None]]:
    """``(kind, code, file name)`` of the page's code blocks in order: kind ``"file"`` (a captioned
    code-block), ``"python"`` or ``"bash"``."""
    out = []
    for fence, body in FENCE.findall(page.read_text()):
        if fence.startswith("{code-block}"):
            options = re.match(r"((?::[\w-]+:.*\n)*)\n?", body)
            caption = re.search(r"^:caption:\s*(\S+)\s*$", options.group(1), re.M)
            assert caption, f"{page.name}: a code-block without a :caption: file name"
            out.append(("file", body[options.end():], caption.group(1)))
        else:
            out.append((fence, body, None))
    return out


def shell_command(line: str) -> list[str]:
    """A page's command as this test runs it: ``python`` is this interpreter, ``train.py`` the
    repository's."""
    args = shlex.split(line)
    assert args and args[0] == "python", f"a bash block runs python commands only, got {line!r}"
    args[0] = sys.executable
    if len(args) > 1 and args[1] == "train.py":
        args[1] = str(ROOT / "train.py")
    return args


def run_page(page: Path, folder: Path, monkeypatch) -> dict:
    """Run every block of ``page`` in ``folder``; returns the python namespace."""
    found = blocks(page)
    assert any(kind == "python" for kind, _, _ in found), f"{page.name} has no python code"
    for kind, code, name in found:
        if kind == "file":
            (folder / name).write_text(code)
    monkeypatch.chdir(folder)
    monkeypatch.syspath_prepend(str(folder))
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(folder), str(ROOT), os.environ.get("PYTHONPATH", "")]))
    namespace: dict = {"__name__": f"docs_{page.stem}"}
    for kind, code, _ in found:
        if kind == "python":
            exec(compile(code, str(page), "exec"), namespace)
        elif kind == "bash":
            for line in code.replace("\\\n", " ").splitlines():
                if line.strip() and not line.lstrip().startswith("#"):
                    done = subprocess.run(shell_command(line), cwd=folder, env=env, capture_output=True, text=True,
                                          timeout=600)
                    assert done.returncode == 0, f"{page.name}: {line}\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return namespace


def test_the_block_reader_sees_files_python_and_commands(tmp_path):
    page = tmp_path / "page.md"
    page.write_text("text\n\n```{code-block} python\n:caption: mod.py\n\nX = 3\n```\n\n```python\nfrom mod import X\n"
                    "Y = X + 1\n```\n\n```bash\npython -c \"print(1)\"\n```\n\n```console\n$ not run\n```\n")
    assert [(k, n) for k, _, n in blocks(page)] == [("file", "mod.py"), ("python", None), ("bash", None)]
    assert blocks(page)[0][1] == "X = 3\n"


def test_every_tutorial_is_run_by_a_test():
    pages = sorted(p.stem for p in TUTORIALS.glob("*.md") if p.stem != "index")
    assert pages == sorted(RUNS), "a tutorial page without its test here (or a test without its page)"


def _own_component(ns):
    assert ns["result"].stop_reason.startswith("converged")
    assert (ns["ET"] - ns["E0"] <= ns["supplied"]).all()


def _panda(ns):
    assert float(ns["y"].detach().abs().max()) < 0.05  # the flange settled near its target


def _own_robot(ns):
    assert ns["doc"]["certificate"]["converged"] and set(ns["doc"]["parameters"]) == {
        "spring.stiffness", "damper.damping", "joints.damping"}


def _franka(ns):
    assert ns["tau"].shape == (7,) and abs(ns["tau"]).max() > 1.0  # gravity-compensating torques
    assert ns["largest"] <= 1e-12 and (Path("franka_export") / "tvm_controller.c").is_file()


def _learned(ns):
    assert all(v == v and v > 0 for v in ns["worst"].values())


def _identification(ns):
    plant = ns["plant"]
    assert abs(float(plant.payload[0]) - 0.55) < 0.1  # the real tool, not the nominal 0.3 kg
    assert ((plant.lag > 0) & (plant.delay > 0)).all() and ns["run"]["config"]["system"]["plant"] == "plant"


RUNS = {"own_component": _own_component, "panda_mechanism": _panda, "own_robot": _own_robot, "franka": _franka,
        "learned_components": _learned, "identification": _identification}
QUICK = {"own_component"}


@pytest.mark.parametrize("name", [pytest.param(n, marks=[] if n in QUICK else [pytest.mark.slow]) for n in sorted(RUNS)])
def test_tutorial_runs_as_written(name, tmp_path, monkeypatch):
    RUNS[name](run_page(TUTORIALS / f"{name}.md", tmp_path, monkeypatch))


@pytest.mark.slow
def test_getting_started_reads_the_outputs_of_its_demo(tmp_path, monkeypatch):
    """The page's demo (``python train.py``) run in a fresh folder, then its output-reading code."""
    page = DOCS / "getting_started.md"
    done = subprocess.run([sys.executable, str(ROOT / "train.py"), "progress=false"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    (code,) = [c for kind, c, _ in blocks(page) if kind == "python"]
    monkeypatch.chdir(tmp_path)
    namespace: dict = {}
    exec(compile(code, str(page), "exec"), namespace)
    assert namespace["doc"]["certificate"]["converged"] and namespace["worst"][-1] < namespace["worst"][0]


def api_modules() -> list[str]:
    text = (DOCS / "api" / "index.md").read_text()
    block = text.split(".. autosummary::", 1)[1].split("```", 1)[0]
    return [line.strip() for line in block.splitlines() if line.strip() and not line.strip().startswith(":")]


def test_the_api_reference_lists_torchvm_and_its_public_submodules():
    import importlib

    import torchvm

    package = Path(torchvm.__file__).parent
    listed = api_modules()
    required = ["torchvm", "torchvm.deploy", "torchvm.export", "torchvm.minimax"]
    required += [m for m in ("torchvm.identify",)  # once it exists in this checkout
                 if (package / "identify.py").is_file() or (package / "identify" / "__init__.py").is_file()]
    assert set(required) <= set(listed), sorted(set(required) - set(listed))
    for name in listed:  # each documents exactly its __all__ (the docs build fails on a name without an entry)
        module = importlib.import_module(name)
        assert module.__all__ and all(hasattr(module, m) for m in module.__all__), name


def test_results_pages_are_included_by_a_glob():
    index = (DOCS / "results" / "index.md").read_text()
    toctree = index.split("```{toctree}", 1)[1].split("```", 1)[0]
    assert ":glob:" in toctree and re.search(r"^\*$", toctree, re.M), "docs/results/index.md must glob its folder"


def test_readme_is_short_and_links_into_the_site():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 220, f"README.md has {len(lines)} lines (at most 220)"
    text = "\n".join(lines)
    assert "sphinx-build" in text and "docs/" in text
    for link in re.findall(r"\]\((docs/[^)#]+)", text):
        assert (ROOT / link).exists(), f"README links to a missing file: {link}"


def test_every_committed_figure_is_shown_in_the_docs():
    """Each PNG under experiments/results/ appears as an image in some page of docs/."""
    shown = set()
    for page in DOCS.rglob("*.md"):
        for target in re.findall(r"!\[[^\]]*\]\(([^)\s]+\.png)\)", page.read_text()):
            shown.add((page.parent / target).resolve())
    listed = subprocess.run(["git", "ls-files", "experiments/results"], cwd=ROOT, capture_output=True, text=True)
    if listed.returncode == 0:  # the committed ones (a run's own figures are ignored, see .gitignore)
        figures = sorted(ROOT / f for f in listed.stdout.split() if f.endswith(".png"))
    else:  # not a git checkout
        figures = sorted((ROOT / "experiments" / "results").rglob("*.png"))
    assert figures, "no committed figures found"
    missing = [str(f.relative_to(ROOT)) for f in figures if f.resolve() not in shown]
    assert not missing, f"figures not shown in docs/: {missing}"
