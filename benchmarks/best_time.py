"""The benchmarks' one wall-clock measure: the best of several timed calls, after optional untimed warm-ups
(JIT caches, allocator). Plain Python, so the btc_prep benchmarks use it without importing torch."""

from __future__ import annotations

import time
from collections.abc import Callable


def best_seconds(fn: Callable[[], object], repeats: int, warmup: int = 0) -> float:
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best
