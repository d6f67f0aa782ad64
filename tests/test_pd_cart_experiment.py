import pytest
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_pd_cart_table_quick(tmp_path):
    p = subprocess.run([sys.executable, "-m", "experiments.pd_cart_table", "--quick", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert p.returncode == 0, p.stderr[-3000:]
    table = (tmp_path / "table.md").read_text()
    for label in ("True gain (H-inf optimum", "24 Scenarios", "400 Scenarios",
                  "Adversarial", "Adversarial (L-inf cost)", "Adversarial L2 check", "Adam, the paper's method"):
        assert label in table
    # the true optimum row (python-control) against the paper's Table I: cost 5.5362 at k 237.68, b 50.0
    row = next(line for line in table.splitlines() if line.startswith("| True gain (H-inf optimum"))
    cost, k, b = (float(c) for c in row.split("|")[3:6])
    assert abs(cost - 5.5362) < 2e-3 * 5.5362 and abs(k - 237.68) < 0.05 * 237.68 and abs(b - 50.0) < 0.05 * 50.0
    for name in ("l2_sampled_24", "l2_sampled_400", "l2_adversarial", "linf_adversarial"):
        assert (tmp_path / f"landscape_{name}.png").stat().st_size > 10_000
        assert (tmp_path / "runs" / name / "tuned_params.json").exists()
