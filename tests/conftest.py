"""Test-wide settings: one torch thread per process.

The suite's tensors are small; with several processes on a 2-core machine (helpers,
Prefect's server, pycolmap), two OpenMP threads each spin against each other and made
the same test several times slower.
"""

import torch

torch.set_num_threads(1)
