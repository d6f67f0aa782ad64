"""The notebooks run top to bottom in quick mode (TORCHVM_QUICK=1) and show their tables and figures."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"


def run(name: str, monkeypatch) -> list:
    monkeypatch.setenv("TORCHVM_QUICK", "1")
    monkeypatch.delenv("MPLBACKEND", raising=False)
    nb = nbformat.read(NOTEBOOKS / name, as_version=4)
    NotebookClient(nb, timeout=900, kernel_name="python3", resources={"metadata": {"path": str(NOTEBOOKS)}}).execute()
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.output_type == "error"]
    return outputs


def markdown(outputs) -> str:
    return "".join(str(o.get("data", {}).get("text/markdown", "")) for o in outputs)


def images(outputs) -> int:
    return sum("image/png" in o.get("data", {}) for o in outputs)


@pytest.mark.slow
def test_pd_cart_notebook(monkeypatch):
    outputs = run("pd_cart_landscapes.ipynb", monkeypatch)
    assert "True gain (H-inf optimum" in markdown(outputs) and "Adversarial" in markdown(outputs)
    assert images(outputs) >= 3


@pytest.mark.slow
def test_laparoscopy_notebook(monkeypatch):
    outputs = run("laparoscopy_results.ipynb", monkeypatch)
    text = markdown(outputs)
    assert "paper Table II" in text and "paper Table V" in text and "RCM-A" in text
    assert images(outputs) >= 4
