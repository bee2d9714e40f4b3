"""The benchmarks' one timing rule: the best of `repeats` wall-clock runs, after a warm-up run."""

from __future__ import annotations

import time


def best(fn, repeats: int, warm_up: bool = True) -> float:
    if warm_up:
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)
