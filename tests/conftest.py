"""Settings shared by the tests."""

from __future__ import annotations

import torch


def pytest_configure(config) -> None:
    # One intra-op thread, as the recipes run (threads=1): the suite runs in 2 processes
    # (pytest -n 2) and many tests start more, and on a 2-core machine 2 threads beside another
    # busy process make small matmuls many times slower (docs/benchmarks.md).
    torch.set_num_threads(1)
