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
