"""Wall-clock time per named stage, for benchmarks: `with timer("stage"): ...` accumulates seconds."""

from __future__ import annotations

import contextlib
import time
from collections import defaultdict

import torch


class StageTimer:
    """Seconds per stage of work on `device`. CUDA kernels run asynchronously: without a synchronisation at
    each stage boundary a stage would be charged with the time to queue its kernels, and the next one with
    whatever was still running. On other devices the work is done when the call returns, so nothing is
    synchronised there."""

    def __init__(self, device: str | torch.device = "cpu") -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.device = torch.device(device)

    def _synchronize(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    @contextlib.contextmanager
    def __call__(self, name: str):
        self._synchronize()
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self._synchronize()
            self.seconds[name] += time.perf_counter() - t0


def no_timer(name: str) -> contextlib.AbstractContextManager:
    return contextlib.nullcontext()
