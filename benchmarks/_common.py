"""Helpers shared by the benchmark scripts (not part of the package)."""

import time

import numpy as np


def timed(fn, repeat=1):
    """Best wall time of ``repeat`` calls and the last result."""
    best, out = np.inf, None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out
