"""Package structure: the public API is re-exported, and no module reaches into another's privates."""

import ast
from pathlib import Path

import torchvm

PACKAGE = Path(torchvm.__file__).resolve().parent


def test_no_module_imports_another_modules_private_name():
    offenders = []
    for path in sorted(PACKAGE.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.ImportFrom):
                offenders += [f"{path.relative_to(PACKAGE)}: from {node.module} import {a.name}"
                              for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
    assert not offenders, offenders


def test_public_api_is_re_exported():
    for name in ("ClosedLoop", "Controller", "ClosedLoopSystem", "BodyKinematics", "body_kinematics", "rnea",
                 "forward_dynamics", "load_robot", "UrdfError"):
        assert hasattr(torchvm, name), name
    assert set(torchvm.__all__) <= set(dir(torchvm))


def module_graph(package: Path, name: str = "torchvm") -> dict[str, set[str]]:
    """``{module: modules it imports}`` among the modules of ``package`` (dotted names).

    Every import statement counts, those inside functions and ``if TYPE_CHECKING:`` blocks too: a
    function-level import hides a circle from the interpreter, not from a reader. ``from a import
    b`` is an edge to ``a.b`` where that is a module, else to ``a``. Importing ``a.b.c`` also runs
    the ``__init__`` of ``a.b``, so that package is an edge too (a module inside it excepted); the
    root package is left out of those implied edges, since its ``__init__`` re-exports the API and
    every module lives under it."""
    files = {}
    for path in package.rglob("*.py"):
        parts = (name, *path.relative_to(package).with_suffix("").parts)
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path

    def owner(target: str) -> str | None:  # the module a dotted name lives in
        while target and target not in files:
            target = target.rpartition(".")[0]
        return target or None

    graph: dict[str, set[str]] = {m: set() for m in files}
    for module, path in files.items():
        package_of = module if path.name == "__init__.py" else module.rpartition(".")[0]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package_of.split(".")[: len(package_of.split(".")) - node.level + 1]
                    base = ".".join(up + ([base] if base else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            else:
                continue
            for target in filter(None, map(owner, targets)):
                implied = [target] + [".".join(target.split(".")[:k]) for k in range(2, target.count(".") + 1)]
                graph[module].update(t for t in implied if t != module and not module.startswith(t + "."))
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on_stack, found = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while not component or component[-1] != v:
                component.append(stack.pop())
                on_stack.discard(component[-1])
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_cycle_finder_finds_circles(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from .a import f\n")
    (pkg / "a.py").write_text("def f():\n    from .sub.c import g  # inside a function: still an edge\n")
    (pkg / "b.py").write_text("import pkg.a\n")
    (pkg / "sub" / "__init__.py").write_text("from .c import g\n")
    (pkg / "sub" / "c.py").write_text("from ..b import x\ng = 1\n")
    graph = module_graph(pkg, "pkg")
    assert graph["pkg.a"] == {"pkg.sub.c", "pkg.sub"} and graph["pkg.sub.c"] == {"pkg.b"}
    assert cycles(graph) == [["pkg.a", "pkg.b", "pkg.sub", "pkg.sub.c"]]
    (pkg / "sub" / "c.py").write_text("g = 1\n")
    assert cycles(module_graph(pkg, "pkg")) == []


def test_no_import_cycles_among_torchvm_modules():
    graph = module_graph(PACKAGE)
    assert len(graph) > 40 and "torchvm.codegen.ops" in graph["torchvm.codegen.expr"]
    assert cycles(graph) == [], "import circles among torchvm's modules"
