"""Helpers shared by the benchmarks (each benchmark is run as a script: `python bench/<name>.py`)."""
from __future__ import annotations

import time

import numpy as np


def timed(fn, repeat: int) -> float:
    """Median seconds of `repeat` calls after one warm-up call."""
    fn()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))
