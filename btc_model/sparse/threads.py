"""Intra-op thread control for the CPU engine (see conv.py for why coarse two-way splitting is used)."""

from __future__ import annotations

from contextlib import contextmanager

import torch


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
