"""Ctrl-C and SIGTERM (docs/reliability.md): any command, interrupted at any moment, prints the one line
`interrupted`, exits 130 (SIGINT) or 143 (SIGTERM), leaves earlier outputs byte-identical with no temp file,
stage folder or lock behind, and leaves no worker running.

SIGINT goes to the command's whole process group, as a terminal's Ctrl-C does, so the pool workers get it too.
The moments are events (the output lock taken, the workers started), not sleeps."""

from __future__ import annotations

import hashlib
import os
import re
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from btc_prep.gtdb import build_gtdb
from btc_prep.runtime import LOCK_NAME
from processes import alive, pool_workers, require_proc, wait_for

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow
_PROGRESS = re.compile(r"^[\w -]+: +\d+%\|.*\|")  # a tqdm bar's line


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


def _interrupt(args: list[str], out: Path, sig: int, moment: str) -> tuple[subprocess.CompletedProcess, list[int]]:
    """Run `python -m cli.prep ARGS` in its own process group; at `moment` ("lock": its output lock exists;
    "workers": its pool workers run) send `sig` (SIGINT to the whole group). Returns the finished process's
    status and stderr, and the workers seen."""
    proc = subprocess.Popen([sys.executable, "-m", "cli.prep", *args], cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, start_new_session=True)
    workers: list[int] = []
    try:
        if moment == "workers":
            workers = wait_for(lambda: pool_workers(proc.pid), "the pool's workers started", proc)
        else:
            wait_for(lambda: (out / LOCK_NAME).exists(), "the output lock taken", proc)
        if sig == signal.SIGINT:
            os.killpg(proc.pid, sig)
        else:
            proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return subprocess.CompletedProcess(args, proc.returncode, "", stderr.decode()), workers


def _assert_interrupted(result, workers, sig: int) -> None:
    assert result.returncode == 128 + sig, result.stderr
    # One line besides the progress bar: no worker's traceback, no "Process SpawnPoolWorker" dump.
    lines = [line for line in result.stderr.replace("\r", "\n").splitlines() if line.strip()]
    assert lines[-1:] == ["interrupted"] and all(_PROGRESS.search(line) for line in lines[:-1]), result.stderr
    wait_for(lambda: not any(alive(w) for w in workers), "the workers stopped", timeout=30)


@pytest.mark.parametrize(("sig", "workers", "moment"), [
    (signal.SIGINT, 2, "workers"), (signal.SIGTERM, 2, "workers"), (signal.SIGINT, 1, "lock"),
    (signal.SIGTERM, 1, "lock")], ids=["int-2-workers", "term-2-workers", "int-1-lock", "term-1-lock"])
def test_build_gtdb_interrupted(kitti_root, tmp_path, sig, workers, moment):
    """Into a folder that holds the val tables (earlier outputs that must survive)."""
    require_proc()
    out = tmp_path / "gtdb"
    build_gtdb(kitti_root, "val", out)
    before = _snapshot(out)
    result, seen = _interrupt(["build-gtdb", "--data-root", str(kitti_root), "--split", "train", "--out", str(out),
                               "--workers", str(workers)], out, sig, moment)
    _assert_interrupted(result, seen, sig)
    assert _snapshot(out) == before


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["int", "term"])
def test_assemble_shapes_interrupted_with_forked_workers(sample_gtdb, tmp_path, sig):
    """Its forked workers run the parent's signal handlers unless told otherwise."""
    require_proc()
    out = tmp_path / "shapes"
    result, seen = _interrupt(["assemble-shapes", "--gtdb", str(sample_gtdb), "--out", str(out), "--workers", "2",
                               "--chunk-size", "2", "--quiet"], out, sig, "workers")
    _assert_interrupted(result, seen, sig)
    # What stays is the resumable work of committed chunks (docs/reliability.md): no table, temp file or lock.
    left = _snapshot(out) if out.exists() else {}
    assert all(name.startswith(".shapes_work") and ".tmp" not in name for name in left), left
