"""Waiting on a command's processes by what they are, not by time: its pool workers appearing, its processes
gone. Linux /proc; callers skip where it is absent."""

from __future__ import annotations

import subprocess
import time
from pathlib import Path

import pytest

HAS_PROC = Path("/proc/self/task").is_dir()


def require_proc() -> None:
    if not HAS_PROC:
        pytest.skip("needs Linux /proc to find a command's worker processes")


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def pool_workers(pid: int) -> list[int]:
    """The live children of `pid` that are pool workers (not multiprocessing's resource tracker)."""
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
    return [c for c in found if "resource_tracker" not in _cmdline(c) and alive(c)]


def alive(pid: int) -> bool:
    """Running, not a zombie waiting to be reaped."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def wait_for(condition, what: str, proc: subprocess.Popen | None = None, timeout: float = 120.0):
    """Poll `condition()` until it returns something true and return that; fail after `timeout` seconds, or at
    once when `proc` ends first (the moment to catch has passed)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            pytest.fail(f"the command ended (status {proc.returncode}) before {what}")
        time.sleep(0.005)
    pytest.fail(f"{what} did not happen within {timeout:.0f} s")
