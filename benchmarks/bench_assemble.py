"""assemble-shapes at KITTI scale on a synthetic object pool, against brute force in the same run.

    .venv/bin/python benchmarks/bench_assemble.py                    # full car pool (14.4k) + ped + cyc
    .venv/bin/python benchmarks/bench_assemble.py --scale 0.25       # reduced pool, same measurements
    .venv/bin/python benchmarks/bench_assemble.py --spread-gtdb DIR  # spread of the H terms on a real gtdb

The pool imitates KITTI's train split (about 14.4k cars, 2.2k pedestrians, 0.7k cyclists): box sizes drawn
around KITTI's class means, points on the faces a sensor at a random bearing and range can see (a car is a body
plus a cabin, a pedestrian an elliptic cylinder, a cyclist a bike slab plus rider), part of each object hidden
by a random occluder, counts drawn so the compared clouds (own + mirrored) have KITTI's car median / mean / max
of about 200 / 900 / 10k points. Every target is scored against the whole pool (minus itself), like the train
split of a real run, through the real Parquet runner.

Measured in one run: wall time and pairs scored per second of the default run; peak memory (parent and
workers); the dense brute force (full distance matrices, no prefilter) timed on a random sample of pairs and
extrapolated to the pool; the same KD-tree search without branch and bound timed on a subset of targets; and
for a subset of targets the fraction whose default (prefiltered) top-3 equals the exhaustive top-3.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from btc_prep.geometry import mirror_canonical
from btc_prep.gtdb import GTDB_SCHEMA, read_objects
from btc_prep.parquet_io import list_column, with_metadata, write_table_atomic
from btc_prep.heuristic import (ObjectSet, PaperHeuristic, ShapeConfig, SourcePool, candidates, half_chamfer,
                                make_target, new_voxels, select_sources, size_iou)
from btc_prep.shapes import assemble_shapes, objects_from_table

# The dense brute force is a test reference (tests/references.py), not part of the package.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from references import brute_force_terms
import itertools

KITTI_COUNTS = {"Car": 14400, "Pedestrian": 2200, "Cyclist": 700}
# (mean, std) of l, w, h per class, roughly KITTI's train statistics.
DIMS = {"Car": ((3.88, 0.43), (1.63, 0.10), (1.53, 0.14)),
        "Pedestrian": ((0.84, 0.23), (0.66, 0.14), (1.76, 0.11)),
        "Cyclist": ((1.76, 0.18), (0.60, 0.12), (1.74, 0.09))}
# Lognormal own-point counts (median, sigma, max): cars tuned so own + mirrored matches KITTI's 200 / 900 / 10k.
COUNTS = {"Car": (130, 2.1, 5000), "Pedestrian": (90, 1.3, 3000), "Cyclist": (110, 1.4, 4000)}
MIRRORED = {"Car": True, "Pedestrian": False, "Cyclist": True}


# ---------------------------------------------------------------------------------------------- the pool
def _parts(cls: str, dims: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """(centre, size) of the boxes (car) or the slab-like pieces an object's surface is made of."""
    l, w, h = dims
    if cls == "Car":
        body = (np.array([0.0, 0.0, -h / 2 + 0.3 * h]), np.array([l, w, 0.6 * h]))
        cabin = (np.array([-0.08 * l, 0.0, 0.3 * h]), np.array([0.55 * l, 0.88 * w, 0.4 * h]))
        return [body, cabin]
    if cls == "Cyclist":
        bike = (np.array([0.0, 0.0, -h / 2 + 0.3 * h]), np.array([l, 0.12 * w, 0.6 * h]))
        rider = (np.array([-0.1 * l, 0.0, 0.2 * h]), np.array([0.35 * l, 0.8 * w, 0.6 * h]))
        return [bike, rider]
    return [(np.zeros(3), np.array([0.7 * l, 0.8 * w, h]))]


def _visible_surface(rng: np.random.Generator, cls: str, dims: np.ndarray, n: int) -> np.ndarray:
    """n points on the faces of the object's parts that face a sensor at a random bearing and range."""
    bearing = rng.uniform(-np.pi, np.pi)
    dist = rng.uniform(5.0, 45.0)
    sensor = np.array([dist * np.cos(bearing), dist * np.sin(bearing), 1.73 - dims[2] / 2])
    faces, areas = [], []
    for centre, size in _parts(cls, dims):
        for axis in range(3):
            for sign in (-1.0, 1.0):
                face_c = centre.copy()
                face_c[axis] += sign * size[axis] / 2
                facing = sign * (sensor[axis] - face_c[axis]) / np.linalg.norm(sensor - face_c)
                if facing > 0.05 and not (axis == 2 and sign < 0):
                    other = [a for a in range(3) if a != axis]
                    faces.append((face_c, size, axis, other))
                    areas.append(size[other[0]] * size[other[1]] * facing)
    areas = np.array(areas) / np.sum(areas)
    which = rng.choice(len(faces), size=n, p=areas)
    pts = np.empty((n, 3))
    for f, (face_c, size, axis, other) in enumerate(faces):
        sel = which == f
        k = int(sel.sum())
        p = np.repeat(face_c[None], k, axis=0)
        for a in other:
            p[:, a] += rng.uniform(-0.5, 0.5, k) * size[a]
        if cls == "Pedestrian":              # round the slab into an elliptic cylinder
            ang = rng.uniform(-np.pi, np.pi, k)
            p[:, 0] = np.cos(ang) * size[0] / 2
            p[:, 1] = np.sin(ang) * size[1] / 2
        pts[sel] = p
    # An occluder hides a band of bearings (as seen from the sensor) on 40% of the objects.
    if rng.uniform() < 0.4 and n:
        rel = np.arctan2(pts[:, 1] - sensor[1], pts[:, 0] - sensor[0])
        lo = rng.uniform(rel.min(), rel.max())
        keep = ~((rel > lo) & (rel < lo + rng.uniform(0.3, 0.8) * (rel.max() - rel.min())))
        pts = pts[keep]
    pts += rng.normal(scale=0.015, size=pts.shape)
    return np.clip(pts, -dims / 2, dims / 2).astype(np.float32)


def synthetic_pool(cls: str, n: int, seed: int) -> ObjectSet:
    rng = np.random.default_rng(seed)
    mean_std = np.array(DIMS[cls])
    dims = np.clip(rng.normal(mean_std[:, 0], mean_std[:, 1], size=(n, 3)), 0.3, None)
    median, sigma, cap = COUNTS[cls]
    counts = np.minimum(np.exp(rng.normal(np.log(median), sigma, size=n)).astype(int), cap)
    own, mirrored = [], []
    for d, c in zip(dims, counts):
        p = _visible_surface(rng, cls, d, int(c))
        own.append(p)
        mirrored.append(mirror_canonical(p, 0.05) if MIRRORED[cls] else np.zeros((0, 3), np.float32))
    frame = [f"{i // 4:06d}" for i in range(n)]
    return ObjectSet.from_lists(frame, [i % 4 for i in range(n)], [cls] * n, dims, own, mirrored)


def write_pool(path: Path, pools: list[ObjectSet]) -> None:
    """One objects_train.parquet with every class: the gtdb columns assemble-shapes reads."""
    def rows(objs, values, offsets):
        return [np.column_stack([values[a:b], np.zeros(b - a, np.float32)]) for a, b in itertools.pairwise(offsets)]

    def column(name, fn):
        return [v for p in pools for v in fn(p)]

    table = pa.table({
        # frame ids are made unique across classes, so (frame_id, object_index) identifies an object
        "frame_id": column("frame_id", lambda p: [f"{c[0]}{f}" for c, f in zip(p.cls, p.frame_id)]),
        "object_index": pa.array(column("object_index", lambda p: p.object_index.tolist()), pa.int32()),
        "class": column("class", lambda p: list(p.cls)),
        "box_l": column("l", lambda p: p.dims[:, 0].tolist()), "box_w": column("w", lambda p: p.dims[:, 1].tolist()),
        "box_h": column("h", lambda p: p.dims[:, 2].tolist()),
        "num_points": pa.array(column("n", lambda p: p.num_points.tolist()), pa.int32()),
        "points": list_column(column("p", lambda p: rows(p, p.own_values, p.own_offsets))),
        "mirrored": list_column(column("m", lambda p: rows(p, p.mir_values, p.mir_offsets))),
    })
    write_table_atomic(with_metadata(table, {"schema": GTDB_SCHEMA, "table": "objects", "split": "train",
                                                 "fingerprint": "bench-pool"}), path)


# ---------------------------------------------------------------------------------------------- measurements
def cloud_stats(objs: ObjectSet) -> str:
    n = np.diff(objs.own_offsets) + np.diff(objs.mir_offsets)
    return f"own+mirrored points: median {np.median(n):.0f}, mean {n.mean():.0f}, max {n.max()}"


def peak_mib() -> tuple[float, float]:
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    kids = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return own, kids


def brute_pair_seconds(objs: ObjectSet, pool: SourcePool, cfg: ShapeConfig, pairs: int, seed: int) -> float:
    """Mean time of one dense H(A, B) over random (A, B) pairs (the brute-force baseline's unit of work)."""
    rng = np.random.default_rng(seed)
    valid = np.flatnonzero(pool.valid)
    t_total = 0.0
    for _ in range(pairs):
        a, b = rng.integers(len(objs)), rng.choice(valid)
        target = make_target(objs.own(a), objs.mirrored(a), objs.dims[a], cfg.voxel_size)
        t0 = time.perf_counter()
        brute_force_terms(target.cloud, target.dims, pool.source_cloud(int(b)), pool.dims[b], cfg)
        t_total += time.perf_counter() - t0
    return t_total / pairs


def kdtree_no_bound_seconds(objs: ObjectSet, pool: SourcePool, cfg: ShapeConfig, index: np.ndarray) -> float:
    """Per-target time of the prefiltered search with every candidate's half-Chamfer evaluated in full."""
    ccfg = cfg.for_class("Car")
    t0 = time.perf_counter()
    for i in index:
        target = make_target(objs.own(i), objs.mirrored(i), objs.dims[i], cfg.voxel_size)
        cand = candidates(target, pool, cfg, int(i))
        extra = new_voxels(pool, cand, target.vox, target.dims)
        iou = size_iou(target.dims, pool.dims[cand])
        ch = np.array([pool.trees[c].query(target.cloud)[0].sum() if len(target.cloud) else 0.0 for c in cand])
        with np.errstate(divide="ignore"):
            h = ch - ccfg.alpha * iou + np.where(extra > 0, ccfg.beta / np.maximum(extra, 1), np.inf)
        np.lexsort((cand, h))[:3]
    return (time.perf_counter() - t0) / len(index)


def agreement(objs: ObjectSet, pool: SourcePool, cfg: ShapeConfig, index: np.ndarray, topks: list[int]
              ) -> tuple[float, dict[int, tuple[float, float, float, float]]]:
    """Exhaustive top-3 per target, then for each K: (ordered equal, same set, same best, seconds/target)."""
    cfg = cfg.for_class("Car")
    exhaustive = ShapeConfig(**{**cfg.__dict__, "topk": None})
    t0 = time.perf_counter()
    truth, targets = [], []
    for i in index:
        target = make_target(objs.own(i), objs.mirrored(i), objs.dims[i], cfg.voxel_size)
        targets.append(target)
        truth.append(select_sources(target, pool, exhaustive, int(i)).sources.tolist())
    t_exh = (time.perf_counter() - t0) / len(index)
    out = {}
    for k in topks:
        kc = ShapeConfig(**{**cfg.__dict__, "topk": k})
        t0 = time.perf_counter()
        got = [select_sources(t, pool, kc, int(i)).sources.tolist() for t, i in zip(targets, index)]
        dt = (time.perf_counter() - t0) / len(index)
        out[k] = (np.mean([g == t for g, t in zip(got, truth)]), np.mean([set(g) == set(t) for g, t in zip(got, truth)]),
                  np.mean([g[:1] == t[:1] for g, t in zip(got, truth)]), dt)
    return t_exh, out


def run_benchmark(args: argparse.Namespace) -> None:
    cfg = ShapeConfig(topk=args.topk) if args.topk else ShapeConfig()
    classes = [c for c in ("Car", "Pedestrian", "Cyclist") if c in args.classes.split(",")]
    print(f"config: {cfg}")
    print(f"scale {args.scale}, workers {args.workers}, chunk size {args.chunk_size}, "
          f"load average at start {os.getloadavg()[0]:.1f}")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        gtdb, out = Path(tmp) / "gtdb", Path(tmp) / "out"
        t0 = time.perf_counter()
        pools = {c: synthetic_pool(c, max(8, round(KITTI_COUNTS[c] * args.scale)), args.seed + j)
                 for j, c in enumerate(classes)}
        write_pool(gtdb / "objects_train.parquet", list(pools.values()))
        print(f"generated pool in {time.perf_counter() - t0:.0f} s")
        for c in classes:
            print(f"  {c}: {len(pools[c])} objects, {cloud_stats(pools[c])}")
        for c in classes:
            cpu0 = os.times()
            t0 = time.perf_counter()
            [summary] = assemble_shapes(gtdb, out / c, PaperHeuristic(cfg), targets=("train",), classes=(c,),
                                        workers=args.workers, chunk_size=args.chunk_size, progress=args.progress)
            wall = time.perf_counter() - t0
            cpu1 = os.times()
            cpu = sum(cpu1[:4]) - sum(cpu0[:4])          # user + system, this process and its workers
            table = pq.read_table(summary.path, columns=["num_borrowed"])
            n = len(pools[c])
            pairs = n * min(cfg.topk or n, n - 1)
            rows.append((c, n, wall, cpu, pairs / wall, summary.with_sources,
                         int(table.column("num_borrowed").to_numpy().sum())))
        own_mib, kid_mib = peak_mib()

        # baselines and agreement on subsets, in this process (single core)
        objs = objects_from_table(read_objects(gtdb / "objects_train.parquet"), ("Car",)) if "Car" in classes \
            else None
    print()
    print(f"load average at the end: {os.getloadavg()[0]:.1f} (2 cores; > 2 means other jobs shared them)")
    print("| class | targets | wall s | CPU s (all processes) | CPU s / workers | pairs/s (wall) | "
          "targets with sources | borrowed points |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for c, n, wall, cpu, pps, ws, bp in rows:
        print(f"| {c} | {n} | {wall:.1f} | {cpu:.1f} | {cpu / args.workers:.1f} | {pps:,.0f} | {ws} | {bp:,} |")
    print(f"\npeak RSS: parent {own_mib:,.0f} MiB, largest worker {kid_mib:,.0f} MiB")
    if objs is None:
        return

    pool = SourcePool(objs, cfg.voxel_size, cfg.min_points, cfg.ground_clearance)
    n = len(objs)
    rng = np.random.default_rng(args.seed + 100)
    car_wall = rows[0][2]
    pair_s = brute_pair_seconds(objs, pool, cfg.for_class("Car"), args.brute_pairs, args.seed)
    n_src = int(pool.valid.sum())
    brute_total = pair_s * n * n_src
    subset = np.sort(rng.choice(n, size=min(n, args.subset), replace=False))
    no_bound = kdtree_no_bound_seconds(objs, pool, cfg, subset[: max(4, len(subset) // 4)])
    topks = sorted({64, 128, cfg.topk or 256, 512})
    t_exh, agree = agreement(objs, pool, cfg, subset, topks)
    per_target = car_wall / n
    print("\nCar pool, baselines (single process unless stated):")
    print("| method | measured on | s / target | whole pool (est.) | vs ours |")
    print("|---|---|---:|---:|---:|")
    print(f"| ours, default, {args.workers} workers (Parquet runner) | all {n} targets | {per_target:.4f} | "
          f"{car_wall:.0f} s (measured) | 1x |")
    print(f"| dense brute force, all {n_src} sources | {args.brute_pairs} random pairs, "
          f"{pair_s * 1e3:.2f} ms/pair | {pair_s * n_src:.1f} | {brute_total / 3600:,.1f} h | "
          f"{brute_total / car_wall:,.0f}x |")
    print(f"| KD-tree, same prefilter, no branch and bound | {max(4, len(subset) // 4)} targets | {no_bound:.4f} | "
          f"{no_bound * n:.0f} s | {no_bound * n / car_wall:.1f}x |")
    print(f"| ours, no prefilter (exact exhaustive) | {len(subset)} targets | {t_exh:.4f} | {t_exh * n:.0f} s | "
          f"{t_exh * n / car_wall:.1f}x |")
    print(f"\nCar, prefilter vs exhaustive top-3 on {len(subset)} random targets (single process):")
    print("| K | top-3 identical (order) | same set | same best | s / target |")
    print("|---:|---:|---:|---:|---:|")
    for k, (same, same_set, best, dt) in agree.items():
        mark = " (default)" if k == cfg.topk else ""
        print(f"| {k}{mark} | {same:.1%} | {same_set:.1%} | {best:.1%} | {dt:.4f} |")
    if args.scale < 1:
        full = KITTI_COUNTS["Car"]
        cpu_per_target = rows[0][3] / n
        print(f"\nextrapolation to {full} cars: {cpu_per_target:.4f} CPU-s per target x {full} / {args.workers} "
              f"workers = about {cpu_per_target * full / args.workers:.0f} s on idle cores (the pool-wide prefilter "
              f"grows with the pool, so this is a lower bound; rerun with --scale 1 to measure)")


# ---------------------------------------------------------------------------------------------- real gtdb
def spread_table(gtdb: Path, cfg: ShapeConfig) -> None:
    """Per class: the spread (IQR over a target's candidates, median over targets) of each raw term."""
    train = read_objects(gtdb / "objects_train.parquet")
    print(f"voxel size {cfg.voxel_size} m, fit {cfg.fit}, min_points {cfg.min_points}, every train source scored")
    print("| class | targets | sources | |P_A| median | IQR chamfer (sum) | IQR chamfer (mean) | IQR IoU | "
          "IQR 1/extra | alpha = IQR C / IQR IoU | beta = IQR C / IQR (1/extra) |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    per_bucket: dict[str, list] = {}
    for cls in ("Car", "Pedestrian", "Cyclist"):
        src = objects_from_table(train, (cls,))
        pool = SourcePool(src, cfg.voxel_size, cfg.min_points, cfg.ground_clearance)
        stats = []
        for split in ("train", "val"):
            path = gtdb / f"objects_{split}.parquet"
            if not path.is_file():
                continue
            objs = objects_from_table(read_objects(path), (cls,))
            for i in range(len(objs)):
                exclude = pool.index_of(objs.frame_id[i], objs.object_index[i]) if split == "train" else -1
                target = make_target(objs.own(i), objs.mirrored(i), objs.dims[i], cfg.voxel_size)
                cand = candidates(target, pool, ShapeConfig(**{**cfg.__dict__, "topk": None}), exclude)
                if len(cand) < 3 or len(target.cloud) == 0:
                    continue
                extra = new_voxels(pool, cand, target.vox, target.dims if cfg.fit == "clip" else None)
                ok = extra > 0
                cand, extra = cand[ok], extra[ok]
                ch = np.array([half_chamfer(target.cloud, pool.source_cloud(int(c))) for c in cand])
                iou = size_iou(target.dims, pool.dims[cand])

                def iqr(x):
                    q1, q3 = np.percentile(x, [25, 75])
                    return q3 - q1

                stats.append((len(target.cloud), iqr(ch), iqr(ch / len(target.cloud)), iqr(iou), iqr(1.0 / extra)))
                per_bucket.setdefault(cls, []).append(stats[-1])
        if not stats:
            continue
        s = np.array(stats)
        med = np.median(s, axis=0)
        print(f"| {cls} | {len(s)} | {int(pool.valid.sum())} | {med[0]:.0f} | {med[1]:.2f} | {med[2]:.4f} | "
              f"{med[3]:.3f} | {med[4]:.4f} | {med[1] / med[3]:.0f} | {med[1] / med[4]:.0f} |")
    print("\nCar chamfer-sum IQR by target size (the sum grows with |P_A|):")
    print("| |P_A| | targets | median IQR chamfer (sum) | median IQR IoU | median IQR 1/extra |")
    print("|---|---:|---:|---:|---:|")
    s = np.array(per_bucket.get("Car", []))
    for lo, hi in ((0, 100), (100, 1000), (1000, 10 ** 9)):
        sel = (s[:, 0] >= lo) & (s[:, 0] < hi) if len(s) else np.zeros(0, bool)
        if sel.any():
            m = np.median(s[sel], axis=0)
            print(f"| {lo}-{hi if hi < 10 ** 9 else ''} | {int(sel.sum())} | {m[1]:.2f} | {m[3]:.3f} | {m[4]:.4f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of the KITTI-size pool")
    ap.add_argument("--classes", default="Car,Pedestrian,Cyclist")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--chunk-size", type=int, default=64)
    ap.add_argument("--topk", type=int, default=None)
    ap.add_argument("--subset", type=int, default=60, help="targets for the exhaustive agreement check")
    ap.add_argument("--brute-pairs", type=int, default=200, help="random pairs timed for the dense brute force")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--min-points", type=int, default=ShapeConfig().min_points, help="--spread-gtdb: sources")
    ap.add_argument("--progress", action="store_true")
    ap.add_argument("--spread-gtdb", type=Path, default=None, help="print the term spread table of a real gtdb")
    args = ap.parse_args()
    if args.spread_gtdb is not None:
        spread_table(args.spread_gtdb, ShapeConfig(min_points=args.min_points))
        return
    run_benchmark(args)


if __name__ == "__main__":
    main()
