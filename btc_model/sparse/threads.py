"""CPU threading of the engine: one intra-op thread per Python thread, and one helper thread for two-way splits
(see conv.py for why coarse two-way splitting is used instead of torch's per-op parallelism)."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from typing import TypeVar
from collections.abc import Callable

import torch

T = TypeVar("T")
U = TypeVar("U")
_helper: ThreadPoolExecutor | None = None


def _forget_helper() -> None:
    global _helper
    _helper = None  # a forked child (a DataLoader worker, say) has no copy of the helper thread


os.register_at_fork(after_in_child=_forget_helper)


def helper_started() -> bool:
    return _helper is not None


def run_two(first: Callable[[], T], second: Callable[[], U]) -> tuple[T, U]:
    """(first(), second()), second run on the helper thread (one intra-op thread, no autograd recording) while
    the calling thread runs first."""
    global _helper
    if _helper is None:
        _helper = ThreadPoolExecutor(max_workers=1, thread_name_prefix="btc-sparse",
                                     initializer=torch.set_num_threads, initargs=(1,))

    def helper_work() -> U:
        with torch.no_grad():  # grad mode is per thread; the helper must not record a graph
            return second()

    future = _helper.submit(helper_work)
    mine = first()
    return mine, future.result()


@contextmanager
def single_intra_op_thread(device: torch.device | None = None):
    """Run the enclosed torch CPU ops on one intra-op thread (this thread's setting only), then restore.

    No-op for non-CPU devices and when already at one thread.
    """
    previous = torch.get_num_threads()
    if previous == 1 or (device is not None and device.type != "cpu"):
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)
