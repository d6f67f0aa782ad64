"""torchrun with 2 CPU ranks (gloo) tunes to the same parameters as one process (float64, to 1e-9):
the adversarial PD cart (the controller phase's scenarios, the adversary's candidates and restarts
sharded); only rank 0 writes."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TRAIN = str(ROOT / "train.py")
COMMON = ["progress=false", "figures=false"]

CASES = {
    "pd_cart_adversarial": ["experiment=pd_cart_l2_adversarial", "system=pd_cart", "tuner.steps=2", "integrator.horizon=0.3",
                            "tuner.adversary.rounds=1", "tuner.adversary.iterations=2", "tuner.adversary.candidates=5",
                            "tuner.adversary.restarts=3"],
}


def train(args, run: Path, ranks: int):
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}"] if ranks > 1 else [sys.executable]
    p = subprocess.run([*launcher, TRAIN, *args, *COMMON, f"hydra.run.dir={run}"], capture_output=True, text=True,
                       timeout=600, cwd=run.parent)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads((run / "tuned_params.json").read_text())


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_two_ranks_tune_like_one_process(case, tmp_path):
    one = train(CASES[case], tmp_path / "one", 1)
    two = train(CASES[case], tmp_path / "two", 2)
    assert one["scenarios"] == two["scenarios"]
    assert two["cost"] == pytest.approx(one["cost"], rel=1e-9, abs=0)
    for name, p in one["parameters"].items():
        assert two["parameters"][name]["theta"] == pytest.approx(p["theta"], rel=1e-9, abs=1e-12), name
    written = sorted(p.name for p in (tmp_path / "two").iterdir())
    assert "tuned_params.json" in written and not any("rank" in n for n in written)
