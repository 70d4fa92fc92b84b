"""Test-session settings.

The workloads under test are many small tensor ops; on a 2-core machine intra-op
threads only add wake-up latency (measured 3-9x slower with 2 threads under load), so
the suite runs single-threaded, as the commands do by default.
"""

import torch

torch.set_num_threads(1)
