"""Sim-to-real box heights: the synth_tiny demo model trained on synthetic frames, run on the real KITTI sample.

    python benchmarks/bench_sim2real.py [--frames 128] [--epochs 8] [--threads 1] [--out DIR]
    python benchmarks/bench_sim2real.py --stats     # only the sample-vs-synthetic statistics table

Two models are trained with the demo's recipe (btc_model.demo.run_demo: synth -> build-gtdb ->
assemble-shapes -> bake-labels -> train), one per synthetic rig: LevelRig (the baseline: one fixed
calibration, ground level in the LiDAR frame) and KittiRig (the sample's calibrations, ground level in the
rectified camera frame where KITTI's labels are, the measured rings). Both run on the 13 real frames of
../shared/kitti_sample (a gtdb of its train and val splits); per variant the table gives the median box-bottom
height error (prediction minus GT, LiDAR z of the box bottom) over the GT cars matched by a Car detection whose
BEV centre is within 1 m (greedy by score, one detection per car), the number matched, and the KITTI Car
moderate 3D / BEV AP (R40, IoU 0.7) on those 13 frames. Target: |median| <= 3 cm with KittiRig.
The two trainings run in two processes side by side (one torch thread each by default).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from btc_prep.geometry import camera_to_lidar_boxes, points_in_boxes
from btc_prep.kitti import KittiLayout, read_calib, read_image_set, read_label, read_velodyne
from btc_prep.synth import RIGS, generate_frame
from btc_prep.synth_scene import CAR_SIZE, CYCLIST_SIZE, PEDESTRIAN_SIZE, SynthConfig

SYNTH_SIZES = {"Car": CAR_SIZE, "Pedestrian": PEDESTRIAN_SIZE, "Cyclist": CYCLIST_SIZE}


# ------------------------------------------------------------------------------------------------ statistics
def _sample_frames(kitti: Path) -> list[str]:
    return sorted(read_image_set(kitti / "ImageSets" / "train.txt") + read_image_set(kitti / "ImageSets" / "val.txt"))


def ground_line(kitti: Path, names: tuple[str, ...] | None = None) -> tuple[float, float, float, int]:
    """Least-squares y = a + b z of the label bottoms (rectified camera) over every non-DontCare object (or the
    classes `names`): (a, b, residual RMS, objects)."""
    y, z = [], []
    layout = KittiLayout(kitti)
    for fid in _sample_frames(kitti):
        labels = read_label(layout.label(fid))
        for name, loc in zip(labels.names, labels.location):
            if name != "DontCare" and (names is None or name in names):
                y.append(loc[1])
                z.append(loc[2])
    a_mat = np.stack([np.ones(len(z)), z], axis=1)
    (a, b), *_ = np.linalg.lstsq(a_mat, np.array(y), rcond=None)
    rms = float(np.sqrt(np.mean((np.array(y) - a_mat @ (a, b)) ** 2)))
    return float(a), float(b), rms, len(y)


def _scan_ground(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(z = c0 x + c1 y + c2 fitted to the road ahead, |residual| per point): 4 rounds of least squares on the
    points within 15 cm of the previous fit, starting from everything below z = -1.3 m."""
    r = np.hypot(points[:, 0], points[:, 1])
    near = (points[:, 0] > 3) & (r < 30) & (np.abs(points[:, 1]) < 10)
    sel = near & (points[:, 2] < -1.3)
    design = np.c_[points[:, 0], points[:, 1], np.ones(len(points))]
    for _ in range(4):
        coef = np.linalg.lstsq(design[sel], points[sel, 2], rcond=None)[0]
        res = np.abs(points[:, 2] - design @ coef)
        sel = near & (res < 0.15)
    return coef, res


def ring_elevations(points: np.ndarray) -> np.ndarray:
    """Median elevation (deg) of each ring of a KITTI scan: a ring is a run of rising azimuth (scans start and
    end facing forward, ring after ring)."""
    yaw = np.arctan2(points[:, 1], points[:, 0]) % (2 * np.pi)
    rings = np.split(np.arange(len(points)), np.flatnonzero(np.diff(yaw) < -np.pi) + 1)
    elev = np.degrees(np.arctan2(points[:, 2], np.hypot(points[:, 0], points[:, 1])))
    return np.array([np.median(elev[r]) for r in rings])


def bottom_line(x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares box-bottom height z = c0 + c1 x (LiDAR frame): (coefficients, their covariance, RMS)."""
    design = np.c_[np.ones(len(x)), x]
    coef = np.linalg.lstsq(design, z, rcond=None)[0]
    res = z - design @ coef
    var = float(res @ res) / max(len(x) - 2, 1)
    return coef, var * np.linalg.inv(design.T @ design), float(np.sqrt(var))


def _car_bottoms(boxes: np.ndarray, names: list[str]) -> np.ndarray:
    cars = boxes[[k for k, n in enumerate(names) if n == "Car"]]
    return np.c_[cars[:, 0], cars[:, 2] - cars[:, 5] / 2]


def _quantiles(v: np.ndarray) -> str:
    q = np.percentile(v, [10, 50, 90])
    return f"{v.mean():.3f} ({q[0]:.2f} / {q[1]:.2f} / {q[2]:.2f})"


def real_statistics(kitti: Path) -> dict:
    """Sizes, intensities (ground: within 8 cm of the scan's road fit, outside every box grown by 0.3 m, within
    40 m; objects: inside their box with its lowest 10 cm cut off), rings and ground of the sample."""
    layout = KittiLayout(kitti)
    sizes: dict[str, list] = {}
    ground, objects = [], {}
    rings, scan_planes, bottoms = [], [], []
    for fid in _sample_frames(kitti):
        labels, calib, points = read_label(layout.label(fid)), read_calib(layout.calib(fid)), \
            read_velodyne(layout.velodyne(fid))
        keep = [k for k, n in enumerate(labels.names) if n != "DontCare"]
        boxes = camera_to_lidar_boxes(labels.location[keep], labels.dimensions[keep], labels.rotation_y[keep], calib)
        bottoms.append(_car_bottoms(boxes, [labels.names[k] for k in keep]))
        for k in keep:
            sizes.setdefault(labels.names[k], []).append(labels.dimensions[k][[2, 1, 0]])
        coef, res = _scan_ground(points)
        scan_planes.append(coef)
        grown = boxes.copy()
        grown[:, 3:6] += 0.3
        in_any = points_in_boxes(points, grown).any(axis=1)
        ground.append(points[(res < 0.08) & ~in_any & (np.hypot(points[:, 0], points[:, 1]) < 40), 3])
        cut = boxes.copy()
        cut[:, 2] += 0.05
        cut[:, 5] -= 0.1
        inside = points_in_boxes(points, cut)
        for j, k in enumerate(keep):
            objects.setdefault(labels.names[k], []).append(points[inside[:, j], 3])
        rings.append(ring_elevations(points))
    return {"sizes": {k: np.array(v) for k, v in sizes.items()}, "ground_intensity": np.concatenate(ground),
            "object_intensity": {k: np.concatenate(v) for k, v in objects.items()},
            "rings": np.array([r for r in rings if len(r) == 64]), "scan_planes": np.array(scan_planes),
            "car_bottoms": np.concatenate(bottoms)}


def synthetic_statistics(frames: int) -> dict:
    """The same quantities on KittiRig frames, from the caster's own point owners; car bottoms of both rigs."""
    config = SynthConfig()
    ground, objects = [], {}
    bottoms = {type(rig).__name__: np.concatenate([_car_bottoms(f.boxes_lidar, f.labels.names) for f in
                                     (generate_frame(config, i, rig) for i in range(frames))])
               for rig in RIGS.values()}
    for i in range(frames):
        frame = generate_frame(config, i)
        r = np.hypot(frame.points[:, 0], frame.points[:, 1])
        plane = RIGS["kitti"].frame_geometry(config, i).ground
        on_ground = np.abs(frame.points[:, :3] @ np.array(plane.normal) - plane.offset) < 0.04
        ground.append(frame.points[(frame.point_object < 0) & on_ground & (r < 40), 3])
        for j, name in enumerate(frame.labels.names):
            objects.setdefault(name, []).append(frame.points[frame.point_object == j, 3])
    return {"ground_intensity": np.concatenate(ground),
            "object_intensity": {k: np.concatenate(v) for k, v in objects.items()}, "car_bottoms": bottoms}


def print_statistics(kitti: Path, synth_frames: int) -> None:
    real = real_statistics(kitti)
    synth = synthetic_statistics(synth_frames)
    a, b, rms, n = ground_line(kitti)
    ca, cb, crms, cn = ground_line(kitti, ("Car",))
    print(f"label-bottom fit, all {n} objects: y = {a:.4f} + {b:.5f} z (RMS {rms:.3f} m); "
          f"{cn} cars only: y = {ca:.4f} + {cb:.5f} z (RMS {crms:.3f} m)")
    planes = real["scan_planes"]
    print(f"scan road fit z = c0 x + c1 y + c2, median over frames: c0 {np.median(planes[:, 0]):.4f}, "
          f"c1 {np.median(planes[:, 1]):.4f}, c2 {np.median(planes[:, 2]):.3f} m")
    real_bottoms = real["car_bottoms"]
    at = float(real_bottoms[:, 0].mean())
    coef, cov, rms = bottom_line(*real_bottoms.T)
    print(f"car bottoms, LiDAR frame, z = c0 + c1 x at the sample cars' mean x = {at:.1f} m: sample "
          f"({len(real_bottoms)} cars) {coef[0]:.3f} + {coef[1]:.4f} x = {coef @ (1, at):.3f} m "
          f"(+- {np.sqrt(np.array((1, at)) @ cov @ (1, at)):.3f} m s.e., RMS {rms:.3f} m)", end="")
    for name, v in synth["car_bottoms"].items():
        c, _, r = bottom_line(*v.T)
        print(f"; {name} ({len(v)} cars) {c[0]:.3f} + {c[1]:.4f} x = {c @ (1, at):.3f} m (RMS {r:.3f} m)", end="")
    print()
    print("\nsizes (l, w, h) mean / std     sample                                   synthetic default")
    for name, v in sorted(real["sizes"].items(), key=lambda kv: -len(kv[1])):
        mean = ", ".join(f"{x:.2f}" for x in v.mean(axis=0))
        std = ", ".join(f"{x:.2f}" for x in v.std(axis=0, ddof=1)) if len(v) > 1 else "-"
        syn = SYNTH_SIZES.get(name)
        syn_text = f"({', '.join(map(str, syn[0]))}) / ({', '.join(map(str, syn[1]))})" if syn else "-"
        print(f"  {name:<12} n={len(v):<3} ({mean}) / ({std}){'':<6} {syn_text}")
    print("\nintensity mean (p10 / p50 / p90)  sample                      synthetic (KittiRig)")
    print(f"  ground          {_quantiles(real['ground_intensity']):<30} {_quantiles(synth['ground_intensity'])}")
    for name in ("Car", "Pedestrian", "Cyclist"):
        if name in real["object_intensity"] and name in synth["object_intensity"]:
            print(f"  {name:<15} {_quantiles(real['object_intensity'][name]):<30} "
                  f"{_quantiles(synth['object_intensity'][name])}")
    rings = real["rings"]
    med = np.median(rings, axis=0)
    level = np.degrees(RIGS["level"].frame_geometry(SynthConfig(), 0).elevations)
    print(f"\nrings ({len(rings)} scans with 64 rings): top {med[0]:.2f}, ring 32 {med[31]:.2f}, "
          f"ring 33 {med[32]:.2f}, bottom {med[-1]:.2f} deg; LevelRig beams {level[0]:.2f}, {level[31]:.2f}, {level[32]:.2f}, "
          f"{level[-1]:.2f}; |measured - LevelRig| max {np.abs(med - level).max():.2f}, "
          f"mean {np.abs(med - level).mean():.2f} deg")


# ------------------------------------------------------------------------------------------------ sim to real
def train_variant(rig_name: str, out: Path, frames: int, epochs: int, seed: int, threads: int) -> tuple[Path, float]:
    """Train the demo model on `frames` synthetic frames of the rig; (checkpoint, seconds)."""
    import numba
    import torch

    from btc_model.demo import KittiDemo, run_demo

    torch.set_num_threads(threads)
    numba.set_num_threads(min(threads, numba.config.NUMBA_NUM_THREADS))
    t0 = time.perf_counter()
    with open(out.parent / f"{out.name}.log", "w") as log_file:
        run_demo(out, frames=frames, seed=seed, epochs=epochs, progress=False, dataset=KittiDemo(frames, rig=rig_name),
                 log=lambda msg: print(msg, file=log_file, flush=True))
    return out / "run" / "latest.pt", time.perf_counter() - t0


def _match_heights(pred: np.ndarray, scores: np.ndarray, gt: np.ndarray, max_dist: float = 1.0) -> list[float]:
    """Bottom-height errors (pred - gt, m) of GT boxes matched greedily (highest score first) to the nearest free
    prediction whose BEV centre lies within max_dist."""
    errors = []
    free = np.ones(len(gt), dtype=bool)
    for p in np.argsort(-scores, kind="stable"):
        if not free.any():
            break
        d = np.hypot(gt[:, 0] - pred[p, 0], gt[:, 1] - pred[p, 1])
        d[~free] = np.inf
        g = int(np.argmin(d))
        if d[g] < max_dist:
            free[g] = False
            errors.append(float((pred[p, 2] - pred[p, 5] / 2) - (gt[g, 2] - gt[g, 5] / 2)))
    return errors


def evaluate_on_sample(checkpoint: Path, kitti: Path, gtdb: Path, threads: int) -> dict:
    import torch

    from btc_model.data.dataset import DataSources
    from btc_model.evaluation import evaluate
    from btc_model.evaluation.kitti import DIFFICULTIES, KINDS
    from btc_model.infer import ground_truth_labels, run_inference
    from btc_model.train import dataset_from_config, model_from_checkpoint

    torch.set_num_threads(threads)
    model = model_from_checkpoint(checkpoint).eval()
    ids, preds, gts, errors = [], [], [], []
    layout = KittiLayout(kitti)
    for split in ("train", "val"):
        dataset = dataset_from_config(model.config, DataSources(kitti, gtdb, split), training=False)
        inference = run_inference(model, dataset)
        ids += inference.frame_ids
        preds += inference.predictions
        gt_labels = ground_truth_labels(dataset, inference.frame_ids)
        gts += gt_labels
        for fid, found, labels in zip(inference.frame_ids, inference.detections, gt_labels):
            cars = [k for k, n in enumerate(labels.names) if n == "Car"]
            gt_boxes = camera_to_lidar_boxes(labels.location[cars], labels.dimensions[cars], labels.rotation_y[cars],
                                             read_calib(layout.calib(fid)))
            mine = [k for k, n in enumerate(found.names) if n == "Car"]
            errors += _match_heights(found.boxes[mine], found.scores[mine], gt_boxes)
    result = evaluate(gts, preds, classes=("Car",), frame_ids=ids)
    moderate = DIFFICULTIES.index("moderate")
    return {"median_error": float(np.median(errors)) if errors else float("nan"), "matched": len(errors),
            "cars": sum(n == "Car" for g in gts for n in g.names),
            "ap3d": float(result.ap_r40[0, 0, KINDS.index("3d"), moderate]),
            "apbev": float(result.ap_r40[0, 0, KINDS.index("bev"), moderate]),
            "errors": errors}


def _variant(args: tuple[str, Path, int, int, int, int, Path, Path]) -> dict:
    rig_name, out, frames, epochs, seed, threads, kitti, gtdb = args
    checkpoint, seconds = train_variant(rig_name, out, frames, epochs, seed, threads)
    return {"rig": rig_name, "train_seconds": seconds, **evaluate_on_sample(checkpoint, kitti, gtdb, threads)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--kitti", default=str(REPO.parent / "shared" / "kitti_sample"))
    parser.add_argument("--frames", type=int, default=128, help="synthetic frames per variant (half train)")
    parser.add_argument("--epochs", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads per variant (two run side by side)")
    parser.add_argument("--sequential", action="store_true", help="train the variants one after the other")
    parser.add_argument("--out", default=None, help="keep the runs here (default: a temporary folder)")
    parser.add_argument("--stats", action="store_true", help="print the statistics table only")
    parser.add_argument("--stats-frames", type=int, default=20, help="synthetic frames for the statistics")
    args = parser.parse_args()
    kitti = Path(args.kitti)
    if not (kitti / "ImageSets" / "train.txt").is_file():
        sys.exit(f"error: {kitti}: no KITTI sample there (ImageSets/train.txt)")
    print_statistics(kitti, args.stats_frames)
    if args.stats:
        return
    from btc_prep.gtdb import build_gtdb

    with contextlib.ExitStack() as stack:
        out = Path(args.out) if args.out else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        out.mkdir(parents=True, exist_ok=True)
        gtdb = out / "sample_gtdb"
        for split in ("train", "val"):
            build_gtdb(kitti, split, gtdb)
        tasks = [(name, out / name, args.frames, args.epochs, args.seed, args.threads, kitti, gtdb)
                 for name in ("level", "kitti")]
        t0 = time.perf_counter()
        if args.sequential:
            rows = [_variant(t) for t in tasks]
        else:
            os.environ.setdefault("OMP_NUM_THREADS", str(args.threads))
            with ProcessPoolExecutor(len(tasks), mp_context=get_context("spawn")) as pool:
                rows = list(pool.map(_variant, tasks))
        wall = time.perf_counter() - t0
        (out / "sim2real.json").write_text(json.dumps(rows, indent=1) + "\n")
    print(f"\nsim2real: synth_tiny, {args.frames} synthetic frames x {args.epochs} epochs per rig, seed {args.seed}, "
          f"evaluated on the {rows[0]['cars']} GT cars of the {len(_sample_frames(kitti))} sample frames; "
          f"{wall:.0f} s wall")
    print(f"{'rig':<8} {'median bottom error (cm)':>25} {'matched':>8} {'Car mod. 3D AP':>15} "
          f"{'BEV AP (R40)':>13} {'train s':>8}")
    base = rows[0]
    for row in rows:
        print(f"{row['rig']:<8} {100 * row['median_error']:>25.1f} {row['matched']:>8d} {row['ap3d']:>15.2f} "
              f"{row['apbev']:>13.2f} {row['train_seconds']:>8.0f}")
    ratio = abs(rows[1]["median_error"]) / abs(base["median_error"]) if base["median_error"] else float("nan")
    print(f"|median| kitti / level: {ratio:.2f}; target |median| <= 3 cm: "
          f"{'met' if abs(rows[1]['median_error']) <= 0.03 else 'not met'}")


if __name__ == "__main__":
    main()
