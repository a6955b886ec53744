"""On-the-fly occupancy labels (R_OC, R_SM, O_S-bar, w_v) per full KITTI frame, one core, against the dense
numpy formulation of the same labels measured in the same run.

    .venv/bin/python benchmarks/bench_labels.py [--kitti ROOT] [--repeat 5]

Every frame of the real sample (full 360-degree HDL-64 scans, 110k-127k points) is labelled with its boxes and
S-bar = own + mirrored points plus two jittered copies as "borrowed" points (about the size of an assembled
shape). Numba runs single-threaded (the kernels are serial); the numpy baseline is pinned to one BLAS thread.
The first (JIT / cache load) call is reported separately and excluded from the per-frame times.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import argparse
import sys
import time
from pathlib import Path

import numba
import numpy as np

from btc_prep.gtdb import frame_objects
from btc_prep.kitti import KittiLayout
from btc_prep.labels import compute_labels
from btc_prep.spherical import SphericalGrid, compute_regions, voxelize

# The dense numpy formulation is a test reference (tests/references.py), not part of the package.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from references import compute_labels_numpy

from best_time import best_seconds


def load(root: Path, fid: str, rng: np.random.Generator):
    """The frame's objects with own + mirrored shapes plus two jittered copies as borrowed points."""
    objects = frame_objects(KittiLayout(root), fid)
    shapes, own = [], []
    for base_pts in objects.shapes():
        borrowed = np.concatenate([base_pts + rng.normal(0, 0.05, base_pts.shape) for _ in range(2)])
        shapes.append(np.concatenate([base_pts, borrowed]).astype(np.float32))
        own.append(len(base_pts))
    return objects.points, objects.boxes, shapes, np.array(own)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", type=Path, default=Path(os.environ.get(
        "BTCDET_KITTI_SAMPLE", Path(__file__).resolve().parents[2] / "shared" / "kitti_sample")))
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    numba.set_num_threads(1)
    grid = SphericalGrid.kitti()
    rng = np.random.default_rng(0)
    ids = sorted(p.stem for p in (args.kitti / "training" / "velodyne").glob("*.bin"))
    frames = [load(args.kitti, fid, rng) for fid in ids]

    t = time.perf_counter()
    compute_labels(*frames[0], grid)
    first = time.perf_counter() - t

    print(f"grid {grid.shape} ({grid.num_voxels} voxels), numba threads {numba.get_num_threads()}, "
          f"first call (JIT compile or cache load) {first * 1e3:.0f} ms")
    print()
    print("| frame | points | objects | S-bar pts | regions ms | labels ms | numpy ms | ratio | listed | positive |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    lab_times, np_times, reg_times, vox_times = [], [], [], []
    for fid, (points, boxes, shapes, own) in zip(ids, frames):
        t_reg = best_seconds(lambda: compute_regions(points, grid), args.repeat)
        t_lab = best_seconds(lambda: compute_labels(points, boxes, shapes, own, grid), args.repeat)
        t_np = best_seconds(lambda: compute_labels_numpy(points, boxes, shapes, own, grid), 1)
        t_vox = best_seconds(lambda: voxelize(points, grid), args.repeat)
        lab = compute_labels(points, boxes, shapes, own, grid)
        ref = compute_labels_numpy(points, boxes, shapes, own, grid)
        assert np.array_equal(lab.coords, ref.coords) and np.array_equal(lab.weight, ref.weight)
        lab_times.append(t_lab)
        np_times.append(t_np)
        reg_times.append(t_reg)
        vox_times.append(t_vox)
        print(f"| {fid} | {len(points)} | {len(boxes)} | {sum(len(s) for s in shapes)} | {t_reg * 1e3:.1f} | "
              f"{t_lab * 1e3:.1f} | {t_np * 1e3:.0f} | {t_np / t_lab:.0f}x | {len(lab.coords)} | "
              f"{int(lab.label.sum())} |")
    lab_ms, np_ms = 1e3 * np.array(lab_times), 1e3 * np.array(np_times)
    print()
    print(f"compute_labels per frame: median {np.median(lab_ms):.1f} ms, max {lab_ms.max():.1f} ms "
          f"(target <= 20 ms); dense numpy median {np.median(np_ms):.0f} ms; "
          f"speed-up median {np.median(np_ms / lab_ms):.0f}x")
    print(f"regions only (R_OC, R_SM) median {1e3 * np.median(reg_times):.1f} ms; "
          f"spherical voxelize (mean features, network input) median {1e3 * np.median(vox_times):.1f} ms")


if __name__ == "__main__":
    main()
