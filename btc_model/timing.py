"""Wall-clock time per named stage, for benchmarks: `with timer("stage"): ...` accumulates seconds."""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict


class StageTimer:
    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    @contextlib.contextmanager
    def __call__(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[name] += time.perf_counter() - t0


def no_timer(name: str) -> contextlib.AbstractContextManager:
    return contextlib.nullcontext()
