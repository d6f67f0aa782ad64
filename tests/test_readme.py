"""The README's Python examples run as written (in order, sharing one namespace)."""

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
    assert float(namespace["y"].detach().abs().max()) < 0.05  # the flange settled near its target
    assert namespace["tau"].shape == (7,) and abs(namespace["tau"]).max() > 1.0  # gravity-compensating torques
