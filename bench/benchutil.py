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


def parse_args_with_quick(ap, quick: dict, argv=None):
    """`ap.parse_args(argv)` with a `--quick` switch: toy sizes (`quick`) for every option the command line left
    at its default, for a smoke run."""
    ap.add_argument("--quick", action="store_true",
                    help="toy sizes for a smoke run: " + ", ".join(f"--{k.replace('_', '-')} {v}" for k, v in quick.items()))
    a = ap.parse_args(argv)
    if a.quick:
        for k, v in quick.items():
            if getattr(a, k) == ap.get_default(k):
                setattr(a, k, v)
    return a
