import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_pd_cart_table_quick(tmp_path):
    p = subprocess.run([sys.executable, str(ROOT / "experiments" / "pd_cart_table.py"), "--quick", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    table = (tmp_path / "table.md").read_text()
    for label in ("True gain (H-inf optimum", "24 Scenarios", "40 Scenarios", "80 Scenarios", "400 Scenarios",
                  "Adversarial", "Adversarial (L-inf cost)", "Adversarial L2 check"):
        assert label in table
    assert "| 5.5368 | 232.8" in table  # the true optimum row (python-control)
    for name in ("l2_sampled_24", "l2_sampled_40", "l2_sampled_80", "l2_sampled_400", "l2_adversarial", "linf_adversarial"):
        assert (tmp_path / f"landscape_{name}.png").stat().st_size > 10_000
        assert (tmp_path / "runs" / name / "tuned_params.json").exists()
