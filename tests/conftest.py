"""Test-wide settings, set once for the whole session: float64 by default, one intra-op thread.

The test tensors are small; on a 2-core machine shared with other processes, OpenMP-parallel
batched LAPACK calls (Cholesky of 7×7 matrices) spend milliseconds in thread hand-offs. One
thread keeps the suite fast and its timings stable.
"""

import torch

torch.set_default_dtype(torch.float64)
torch.set_num_threads(1)
