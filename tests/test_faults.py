"""Faults while a stage writes (docs/reliability.md): a full disk, a read-only output, a second writer and a
kill -9 each end in one error line (or a clean rerun) with earlier outputs untouched and no temp files left."""

from __future__ import annotations

import contextlib
import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner

from btc_prep.gtdb import Shard, build_gtdb
from btc_prep.waymo.gtdb import build_waymo_gtdb
from btc_prep.waymo.synth import WaymoSynthConfig, write_waymo_root
from cli.prep import main as prep_cli
from processes import alive, pool_workers, require_proc, wait_for

REPO = Path(__file__).resolve().parents[1]


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


def _mount_tmpfs(where: Path, size: str) -> None:
    where.mkdir(parents=True, exist_ok=True)
    res = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True)
    if res.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({res.stderr.decode().strip() or 'mount refused'}); the fault case "
                    "needs root or CAP_SYS_ADMIN")


def _umount(where: Path) -> None:
    subprocess.run(["umount", str(where)], capture_output=True)


def _one_error_line(result) -> str:
    assert result.exit_code == 1, (result.output, result.exception)
    assert isinstance(result.exception, SystemExit) and "Traceback" not in result.output + result.stderr
    return result.stderr.strip().splitlines()[-1]


@contextlib.contextmanager
def _tmpfs_with_val_tables(kitti_root: Path, where: Path, size: str):
    """A tmpfs of `size` at `where`, holding the sample's val gtdb (the earlier outputs that must survive)."""
    _mount_tmpfs(where, size)
    try:
        out = where / "gtdb"
        build_gtdb(kitti_root, "val", out)
        yield out
    finally:
        _umount(where)


def test_full_disk_keeps_earlier_outputs(kitti_root, tmp_path):
    disk = tmp_path / "disk"
    with _tmpfs_with_val_tables(kitti_root, disk, "3m") as out:
        used = sum(p.stat().st_size for p in out.iterdir())
        free = os.statvfs(disk).f_bavail * os.statvfs(disk).f_frsize
        (disk / "filler").write_bytes(b"\0" * max(0, free - used // 4))  # room for a quarter of a split's tables
        before = _snapshot(out)
        result = CliRunner().invoke(prep_cli, ["build-gtdb", "--data-root", str(kitti_root), "--split", "train",
                                               "--out", str(out)])
        line = _one_error_line(result)
        assert "No space left on device" in line and "free space and run again" in line
        assert _snapshot(out) == before  # the val tables as they were; no train table, no temp, no lock file


def test_read_only_output(kitti_root, tmp_path):
    disk = tmp_path / "ro"
    with _tmpfs_with_val_tables(kitti_root, disk, "8m") as out:
        before = _snapshot(out)
        res = subprocess.run(["mount", "-o", "remount,ro", str(disk)], capture_output=True)
        if res.returncode != 0:
            pytest.skip(f"cannot remount read-only: {res.stderr.decode().strip()}")
        result = CliRunner().invoke(prep_cli, ["build-gtdb", "--data-root", str(kitti_root), "--split", "val",
                                               "--out", str(out)])
        line = _one_error_line(result)
        assert str(out) in line and "Read-only file system" in line
        assert _snapshot(out) == before


_HOLDER = """
import sys, time
from pathlib import Path
from btc_prep.runtime import OutputStage
stage = OutputStage(Path(sys.argv[1])).__enter__()
stage.file(Path(sys.argv[1]) / "shapes_train.parquet").write_bytes(b"half written")
print("holding", flush=True)
time.sleep(600)
"""


def test_second_writer_refused_then_dead_writer_cleaned_up(sample_gtdb, tmp_path):
    """A live writer holds the output directory: a second one is refused and names it. Once the first is
    killed (-9), a rerun takes over, removes the temp files the dead one left and writes the tables."""
    out = tmp_path / "shapes"
    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)], stdout=subprocess.PIPE, cwd=REPO)
    try:
        assert holder.stdout.readline().strip() == b"holding"
        args = ["assemble-shapes", "--gtdb", str(sample_gtdb), "--out", str(out), "--classes", "Car", "--topk", "20",
                "--quiet"]
        before = _snapshot(out)
        line = _one_error_line(CliRunner().invoke(prep_cli, args))
        assert str(out) in line and f"pid {holder.pid}" in line
        assert _snapshot(out) == before
        holder.send_signal(signal.SIGKILL)
        holder.wait(timeout=30)
        assert any(".tmp" in name for name in before)  # the dead writer's half-written temp is still there
        assert CliRunner().invoke(prep_cli, args).exit_code == 0
        left = sorted(p.name for p in out.iterdir())
        assert left == ["shapes_train.parquet", "shapes_val.parquet"], left  # no temp, no lock file
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()


@pytest.mark.slow
def test_sigkill_during_build_then_rerun_gives_the_same_bytes(kitti_root, tmp_path):
    """kill -9 while build-gtdb's two spawned workers run: the workers die with it (never to write beside a
    rerun), and a rerun's tables equal an uninterrupted run's byte for byte with nothing of the killed run
    left."""
    require_proc()
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    build_gtdb(kitti_root, "train", whole)
    cmd = [sys.executable, "-m", "cli.prep", "build-gtdb", "--data-root", str(kitti_root), "--split", "train",
           "--out", str(killed), "--workers", "2"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        workers = wait_for(lambda: pool_workers(proc.pid), "the pool's workers started", proc)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
        wait_for(lambda: not any(alive(w) for w in workers), "the workers died with their parent", timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    assert not (killed / "frames_train.parquet").exists()
    result = CliRunner().invoke(prep_cli, cmd[3:])
    assert result.exit_code == 0, result.output
    for name in ("frames_train.parquet", "objects_train.parquet"):
        assert (killed / name).read_bytes() == (whole / name).read_bytes()
    assert sorted(p.name for p in killed.iterdir()) == ["frames_train.parquet", "objects_train.parquet"]


@pytest.mark.slow
def test_sigkill_during_a_waymo_shard_then_rerun_gives_the_same_bytes(tmp_path):
    """kill -9 while shard 1/2 of a Waymo build has written part of its points stores (its tables not yet),
    beside a finished shard 2/2: shard 2's files are untouched, and a rerun of shard 1 alone leaves the folder
    byte-identical to an uninterrupted sharded build, with nothing of the killed run left."""
    v2 = tmp_path / "v2"
    write_waymo_root(v2, WaymoSynthConfig(seed=5, training_segments=3, validation_segments=0, frames=2))
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    for k in (1, 2):
        build_waymo_gtdb(v2, "training", whole, shard=Shard(k, 2))
    build_waymo_gtdb(v2, "training", killed, shard=Shard(2, 2))
    shard_2 = _snapshot(killed)
    cmd = [sys.executable, "-m", "cli.prep", "build-gtdb", "--dataset", "waymo", "--data-root", str(v2), "--split",
           "training", "--out", str(killed), "--shard", "1/2"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    stores = ".btcdet-stage.shard-1-of-2.tmp*/scans_training.shard-1-of-2/*.parquet"
    deadline = time.monotonic() + 60
    while not any(killed.glob(stores)) and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.005)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL, "the build ended before it could be killed"
    left = _snapshot(killed)
    assert {name: h for name, h in left.items() if name in shard_2} == shard_2  # shard 2 as it was
    assert any(name.startswith(".btcdet-stage.shard-1-of-2.tmp") for name in left)  # the dead run's partial stage
    assert not any(name.endswith(".shard-1-of-2.parquet") for name in left)  # but no shard 1 table
    result = CliRunner().invoke(prep_cli, cmd[3:])
    assert result.exit_code == 0, result.output
    assert _snapshot(killed) == _snapshot(whole)  # same bytes; no temp, no lock file
