"""BtcDet against its base detector BtcDet_1 (no Omega, nothing fused) on heavily occluded synthetic scenes,
trained with the same seed and budget and evaluated on held-out frames; plus the full model's inference time
on a real KITTI frame.

    python benchmarks/bench_ablation.py [--frames 160] [--epochs 8] [--config synth_tiny]

Both variants use the same config apart from the variant's occupancy fields. The split is made heavier in
occlusion than the default synthetic scenes (more parked cars, walls, bushes). Paper Table 4: BtcDet
86.57 vs BtcDet_1 83.71 (3D AP R11, Car moderate, KITTI val), +2.86.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
import tomllib
from pathlib import Path

import torch

from btc_model.config import config_from_dict, load_config
from btc_model.data.collate import collate
from btc_model.data.dataset import DataSources
from btc_model.detector import BtcDet
from btc_model.infer import evaluate_model
from btc_model.train import dataset_from_config, train
from btc_prep.gtdb import build_gtdb
from btc_prep.synth import write_dataset
from btc_prep.synth_scene import SynthConfig

REPO = Path(__file__).resolve().parents[1]


def heavy_occlusion(frames: int, seed: int, x_max: float) -> SynthConfig:
    return dataclasses.replace(SynthConfig(), frames=frames, seed=seed, train_fraction=0.5,
                               distance_range=(5.0, 0.95 * x_max), cars=(5, 10), parked_cars=(3, 8),
                               walls=(1, 4), bushes=(2, 6), poles=(2, 8))


def variant_config(path: Path, variant: str, epochs: int):
    raw = tomllib.loads(path.read_text())
    raw["variant"] = variant
    raw.setdefault("optim", {})["epochs"] = epochs
    return config_from_dict(raw)


@torch.no_grad()
def inference_seconds(config_path: Path, kitti: Path, frame: str, seed: int, repeats: int = 3) -> tuple[float, int] | None:
    """(best seconds per frame, P(O_S)_perp voxels fused into Psi) of the untrained model; the second says how
    much work the random Omega adds (an untrained Omega may fuse nothing or up to max_fused_voxels)."""
    if not (kitti / "ImageSets" / "val.txt").is_file():
        return None
    config = load_config(config_path)
    torch.manual_seed(seed)
    model = BtcDet(config).eval()
    with tempfile.TemporaryDirectory() as tmp:
        split = "train" if frame in (kitti / "ImageSets" / "train.txt").read_text().split() else "val"
        build_gtdb(kitti, split, tmp)
        dataset = dataset_from_config(config, DataSources(kitti, Path(tmp), split), training=False)
        index = dataset.frame_ids().index(frame)
        times, fused = [], 0
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            batch = collate([dataset[index]])
            output = model(batch)
            model.detect(output)
            times.append(time.perf_counter() - t0)
            fused = 0 if output.occupancy_cartesian is None else output.occupancy_cartesian.num_sites
    return min(times[1:]), fused


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(REPO / "btc_model" / "configs" / "synth_tiny.toml"))
    parser.add_argument("--frames", type=int, default=160, help="half train, half held-out")
    parser.add_argument("--epochs", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--kitti", default=str(REPO.parent / "shared" / "kitti_sample"))
    parser.add_argument("--kitti-config", default=str(REPO / "btc_model" / "configs" / "kitti_car.toml"))
    parser.add_argument("--frame", default="000008")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config_path = Path(args.config)

    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        x_max = load_config(config_path).data.point_cloud_range[3]
        write_dataset(tmp / "data", heavy_occlusion(args.frames, args.seed, x_max), progress=False, workers=2)
        for split in ("train", "val"):
            build_gtdb(tmp / "data", split, tmp / "gtdb")
        sources = DataSources(tmp / "data", tmp / "gtdb", "train")
        for variant in ("BtcDet", "BtcDet_1"):
            config = variant_config(config_path, variant, args.epochs)
            t0 = time.perf_counter()
            run = train(config, sources, tmp / variant, progress=False)
            seconds = time.perf_counter() - t0
            val = dataset_from_config(config, dataclasses.replace(sources, split="val"), training=False)
            result, inference = evaluate_model(run.model.eval(), val)
            rows[variant] = (result, inference, seconds)

    print(f"synthetic heavy-occlusion split: {args.frames // 2} train / {args.frames - args.frames // 2} held-out "
          f"frames, {args.epochs} epochs, seed {args.seed}, config {config_path.name}")
    print(f"{'variant':<10}{'3D R40 mod':>12}{'3D R11 mod':>12}{'BEV R40 mod':>13}{'recall@0.7':>12}{'train s':>10}"
          f"{'occ F1@0.5':>12}")
    for variant, (result, inference, seconds) in rows.items():
        r40, r11 = result.ap("Car", "3d", "moderate", recall_points=40), result.ap("Car", "3d", "moderate",
                                                                                   recall_points=11)
        bev = result.ap("Car", "bev", "moderate", recall_points=40)
        f1 = next((f"{m.f1:.2f}" for m in inference.occupancy if abs(m.threshold - 0.5) < 1e-9), "-")
        print(f"{variant:<10}{r40 or 0:>12.2f}{r11 or 0:>12.2f}{bev or 0:>13.2f}{inference.recall[0.7]:>12.3f}"
              f"{seconds:>10.0f}{f1:>12}")
    a, b = rows["BtcDet"][0], rows["BtcDet_1"][0]
    for points in (40, 11):
        diff = (a.ap("Car", "3d", "moderate", recall_points=points) or 0) - \
               (b.ap("Car", "3d", "moderate", recall_points=points) or 0)
        print(f"BtcDet - BtcDet_1, 3D R{points} moderate: {diff:+.2f} AP (paper, KITTI val R11: +2.86)")
    timing = inference_seconds(Path(args.kitti_config), Path(args.kitti), args.frame, args.seed)
    if timing is not None:
        print(f"full model ({Path(args.kitti_config).name}, untrained, seed {args.seed}) inference on KITTI "
              f"{args.frame}, {args.threads} threads: {timing[0]:.2f} s per frame (target <= 1.5 s), "
              f"{timing[1]} occupancy voxels fused into Psi")


if __name__ == "__main__":
    main()
