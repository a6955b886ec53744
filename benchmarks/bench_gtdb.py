"""build-gtdb throughput on synthetic full-density frames, against a naive per-box numpy baseline.

    python benchmarks/bench_gtdb.py --frames 200

The baseline does the same work (read the files, find each box's points, canonical frame, mirror, write
Parquet) but tests points against one box at a time with numpy and builds the table row by row through
Python lists. Both run in this process on the same frames; the ratio is what to read (absolute seconds on
shared machines are noise). Target: >= 100 frames/s on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from btc_prep.geometry import camera_to_lidar_boxes, mirror_canonical
from btc_prep.gtdb import build_gtdb
from btc_prep.kitti import KittiLayout, read_calib, read_image_set, read_label, read_velodyne
from btc_prep.synth import write_dataset
from btc_prep.synth_scene import SynthConfig

from best_time import best_seconds


def naive_gtdb(root: Path, split: str, out: Path) -> int:
    layout = KittiLayout(root)
    rows = []
    for fid in read_image_set(layout.image_set(split)):
        calib = read_calib(layout.calib(fid))
        points = read_velodyne(layout.velodyne(fid))
        labels = read_label(layout.label(fid))
        keep = [i for i, n in enumerate(labels.names) if n != "DontCare"]
        labels = labels.select(np.array(keep, dtype=int))
        boxes = camera_to_lidar_boxes(labels.location, labels.dimensions, labels.rotation_y, calib)
        for k, box in enumerate(boxes):
            c, s = np.cos(box[6]), np.sin(box[6])
            d = points[:, :3].astype(np.float64) - box[:3]
            local = np.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2]], axis=1)
            inside = (np.abs(local) <= box[3:6] / 2).all(axis=1)
            canonical = np.column_stack([local[inside], points[inside, 3]]).astype(np.float32)
            mirrored = mirror_canonical(canonical) if labels.names[k] in ("Car", "Cyclist") else canonical[:0]
            rows.append({"frame_id": fid, "object_index": keep[k], "class": labels.names[k],
                         **{f"box_{n}": float(v) for n, v in zip("xyzlwh", box[:6])}, "box_yaw": float(box[6]),
                         "num_points": len(canonical), "points": canonical.ravel().tolist(),
                         "mirrored": mirrored.ravel().tolist()})
    pq.write_table(pa.Table.from_pylist(rows), out / f"naive_{split}.parquet")
    return len(rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=200, help="synthetic frames (all go to one split)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    with tempfile.TemporaryDirectory() as tmp:
        root, out = Path(tmp) / "data", Path(tmp) / "out"
        out.mkdir()
        config = dataclasses.replace(SynthConfig(), frames=args.frames, seed=args.seed, train_fraction=1.0)
        summary = write_dataset(root, config, progress=False, workers=2)
        build_gtdb(root, "train", out / "warm")  # JIT compile outside the timing

        runs = {
            "naive per-box numpy (1 process)": lambda: naive_gtdb(root, "train", out),
            "build-gtdb --workers 1": lambda: build_gtdb(root, "train", out / "w1"),
            "build-gtdb --workers 2": lambda: build_gtdb(root, "train", out / "w2", workers=2),
        }
        seconds = {name: best_seconds(fn, args.repeats) for name, fn in runs.items()}
        objects = pq.read_metadata(out / "w1" / "objects_train.parquet").num_rows
        same = (out / "w1" / "objects_train.parquet").read_bytes() == (out / "w2" / "objects_train.parquet").read_bytes()

    base = seconds["naive per-box numpy (1 process)"]
    print(f"{args.frames} synthetic frames, {summary.points / max(args.frames, 1):.0f} points per frame, "
          f"{objects} objects; best of {args.repeats}")
    print(f"{'method':<34}{'seconds':>10}{'frames/s':>12}{'vs naive':>10}")
    for name, sec in seconds.items():
        print(f"{name:<34}{sec:>10.3f}{args.frames / sec:>12.1f}{base / sec:>9.1f}x")
    print(f"workers 1 and 2 give identical bytes: {same}")


if __name__ == "__main__":
    main()
