"""Test-session settings.

The workloads under test are many small tensor ops; on a 2-core machine intra-op
threads only add wake-up latency (measured 3-9x slower with 2 threads under load), so
the suite runs single-threaded (torch and the native kernels), as the commands run
torch by default.
"""

import torch

torch.set_num_threads(1)

from heli_torch import native  # noqa: E402

# the native kernels likewise (the smoother would take two threads): the suite's
# workers (pytest -n auto) already share the cores; tests/test_kalman.py sets 2 where
# it tests the two-thread smoother
native.set_threads(1)
