"""Waymo v2 reading throughput on a synthetic root: read_segment (range images -> vehicle-frame points, both
returns, all five lidars, boxes, poses) against reading the lidar component with pyarrow alone.

    python benchmarks/bench_waymo.py [--segments 2] [--frames 8] [--threads 1] [--repeats 3]

Each row is one function over all segments of the root, timed in this run on the same files; the ratio to
the pyarrow-only baseline is what to read (absolute seconds on a shared machine are noise). The baseline
decodes the same range-image bytes, so the ratio is the price of the conversion on top of Parquet decoding.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from btc_prep.waymo import v2
from btc_prep.waymo.reader import ReaderConfig, read_segment
from btc_prep.waymo.synth import WaymoSynthConfig, write_waymo_root


def pyarrow_lidar_only(layout: v2.WaymoLayout, segments: list[str]) -> int:
    """Baseline: decode every range image of the lidar component (both returns), nothing else."""
    columns = [c for ret in (1, 2) for c in v2.RANGE_IMAGE[ret]]
    frames = 0
    for segment in segments:
        table = pq.read_table(layout.path("training", v2.LIDAR, segment), columns=[v2.TIMESTAMP, *columns])
        frames += len(set(table.column(v2.TIMESTAMP).to_pylist()))
    return frames


def reader(config: ReaderConfig) -> Callable[[v2.WaymoLayout, list[str]], int]:
    def run(layout: v2.WaymoLayout, segments: list[str]) -> int:
        return sum(sum(1 for _ in read_segment(layout, "training", s, config)) for s in segments)
    return run


ROWS: dict[str, Callable[[v2.WaymoLayout, list[str]], int]] = {
    "pyarrow: lidar component only": pyarrow_lidar_only,
    "read_segment (defaults)": reader(ReaderConfig()),
    "read_segment (no NLZ filter)": reader(ReaderConfig(nlz_filter=False)),
    "read_segment (TOP, first return)": reader(ReaderConfig(lasers=(1,), second_return=False)),
}


def build_gtdb_row(layout: v2.WaymoLayout, segments: list[str]) -> int:
    """build-gtdb --dataset waymo (one worker) over the training split: reading, the sensor-frame move,
    per-object canonical points and mirrors, the points store, hashes and the tables."""
    from btc_prep.waymo.gtdb import build_waymo_gtdb

    with tempfile.TemporaryDirectory() as out:
        return build_waymo_gtdb(layout.root, "training", Path(out) / "gtdb").frames


ROWS["build-gtdb --dataset waymo"] = build_gtdb_row


def best_of(fn: Callable[[], int], repeats: int) -> tuple[float, int]:
    best, frames = float("inf"), 0
    for _ in range(repeats):
        t0 = time.perf_counter()
        frames = fn()
        best = min(best, time.perf_counter() - t0)
    return best, frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--segments", type=int, default=2, help="synthetic training segments")
    parser.add_argument("--frames", type=int, default=8, help="frames per segment")
    parser.add_argument("--threads", type=int, default=1, help="pyarrow's CPU and I/O thread pools")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    pa.set_cpu_count(args.threads)
    pa.set_io_thread_count(args.threads)

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "root"
        write_waymo_root(root, WaymoSynthConfig(seed=args.seed, training_segments=args.segments,
                                                validation_segments=0, frames=args.frames))
        layout = v2.WaymoLayout(root)
        segments = layout.segments("training")
        size = sum(p.stat().st_size for p in root.rglob("*.parquet"))
        results = {name: best_of(lambda fn=fn: fn(layout, segments), args.repeats) for name, fn in ROWS.items()}

    base = results["pyarrow: lidar component only"][0]
    print(f"{args.segments} segments x {args.frames} frames, {size / 2**20:.0f} MiB of Parquet, "
          f"pyarrow threads {args.threads}; best of {args.repeats}")
    print(f"{'method':<36}{'seconds':>10}{'frames/s':>10}{'x baseline time':>17}")
    for name, (sec, frames) in results.items():
        print(f"{name:<36}{sec:>10.3f}{frames / sec:>10.1f}{sec / base:>16.2f}x")


if __name__ == "__main__":
    main()
