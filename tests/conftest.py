"""Test-wide settings, set once for the whole session: float64 by default, one intra-op thread,
and reproducible property tests.

The test tensors are small; on a 2-core machine shared with other processes, OpenMP-parallel
batched LAPACK calls (Cholesky of 7×7 matrices) spend milliseconds in thread hand-offs. One
thread keeps the suite fast and its timings stable.

Hypothesis draws its examples from a fixed seed (``derandomize``), so a run that passes passes
again and a failure reproduces; ``HYPOTHESIS_PROFILE=explore python -m pytest`` draws fresh
examples every run, to look for new failures.
"""

import os

import torch
from hypothesis import settings

torch.set_default_dtype(torch.float64)
torch.set_num_threads(1)

settings.register_profile("reproducible", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "reproducible"))
