"""The README's Python example runs as written (its blocks in order, sharing one namespace). The
tutorials of docs/ run in tests/test_docs.py (the deployment code the README once held among them)."""

import pytest
import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.mark.slow
def test_readme_python_blocks_run():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), re.S)
    assert blocks, "README has no python example"
    namespace: dict = {}
    for code in blocks:
        exec(compile(code, str(README), "exec"), namespace)
    y = namespace["y"].detach()
    assert float(y.abs().max()) < 0.05  # the flange settled near its target
    assert 1e-3 < float(y[0, 2]) < 0.05  # ... pushed up by the 2 N along z, held by the spring
    assert float(namespace["loop"].storage(namespace["ts"][-1], namespace["xs"][-1])) > 0  # the spring stores energy
