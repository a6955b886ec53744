"""Seconds per stage of one training iteration and one inference of a config (default: the paper's KITTI Car
config) on a full-size real KITTI frame and on a synthetic one.

    python benchmarks/bench_train.py [--config kitti_car] [--threads 2] [--repeats 3]

Stages: data (load, GT sampling, augmentation, labels, voxels, collate), omega, fusion, psi, bev, rpn,
proposals (decode + rotated NMS), roi (sampling in training, f_geo, pooling, refinement), loss, backward
(training) and detect (final score threshold + per-class NMS, inference). Best of --repeats after one warm-up.
Issue 7's target for the finished detector's inference: <= 1.5 s per frame on 2 cores.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
from pathlib import Path

import torch

from btc_model.config import load_config
from btc_model.data.collate import collate
from btc_model.data.dataset import DataSources
from btc_model.detector import BtcDet
from btc_model.timing import StageTimer
from btc_model.train import dataset_from_config
from btc_prep.gtdb import build_gtdb
from btc_prep.synth import write_dataset
from btc_prep.synth_scene import SynthConfig

REPO = Path(__file__).resolve().parents[1]
TRAIN_STAGES = ("data", "omega", "fusion", "psi", "bev", "rpn", "proposals", "roi", "loss", "backward")
INFER_STAGES = ("data", "omega", "fusion", "psi", "bev", "rpn", "proposals", "roi", "detect")


def train_step(model: BtcDet, dataset, index: int) -> dict[str, float]:
    timer = StageTimer()
    model.train()
    with timer("data"):
        batch = collate([dataset[index]])
    output = model(batch, timer)
    with timer("loss"):
        losses = model.loss(output, batch)
    with timer("backward"):
        model.zero_grad(set_to_none=True)
        losses["total"].backward()
    return dict(timer.seconds)


@torch.no_grad()
def infer_step(model: BtcDet, dataset, index: int) -> dict[str, float]:
    timer = StageTimer()
    model.eval()
    with timer("data"):
        batch = collate([dataset[index]])
    output = model(batch, timer)
    with timer("detect"):
        model.detect(output)
    return dict(timer.seconds)


def best(fn, repeats: int) -> dict[str, float]:
    fn()  # warm-up: JIT caches, allocator
    runs = [fn() for _ in range(repeats)]
    total = min(runs, key=lambda r: sum(r.values()))
    return total


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(REPO / "btc_model" / "configs" / "kitti_car.toml"))
    parser.add_argument("--kitti", default=str(REPO.parent / "shared" / "kitti_sample"))
    parser.add_argument("--frame", default="000008", help="real frame (from the sample's train or val split)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    config = load_config(args.config)
    torch.manual_seed(0)
    model = BtcDet(config)

    columns: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        kitti = Path(args.kitti)
        if (kitti / "ImageSets" / "train.txt").is_file():
            for split in ("train", "val"):
                build_gtdb(kitti, split, tmp / "kitti_gtdb")
            split = "train" if args.frame in (kitti / "ImageSets" / "train.txt").read_text().split() else "val"
            sources = DataSources(kitti, tmp / "kitti_gtdb", split)
            train_ds = dataset_from_config(config, sources, training=True)
            test_ds = dataset_from_config(config, sources, training=False)
            index = train_ds.frame_ids().index(args.frame)
            columns[f"KITTI {args.frame} train"] = best(lambda: train_step(model, train_ds, index), args.repeats)
            columns[f"KITTI {args.frame} infer"] = best(lambda: infer_step(model, test_ds, index), args.repeats)
        synth = dataclasses.replace(SynthConfig(), frames=4, train_fraction=1.0)
        write_dataset(tmp / "synth", synth, progress=False)
        build_gtdb(tmp / "synth", "train", tmp / "synth_gtdb")
        sources = DataSources(tmp / "synth", tmp / "synth_gtdb", "train")
        train_ds = dataset_from_config(config, sources, training=True)
        test_ds = dataset_from_config(config, sources, training=False)
        columns["synth train"] = best(lambda: train_step(model, train_ds, 0), args.repeats)
        columns["synth infer"] = best(lambda: infer_step(model, test_ds, 0), args.repeats)

    names = list(columns)
    print(f"config {args.config}, torch threads {args.threads}, best of {args.repeats}; seconds")
    print(f"{'stage':<12}" + "".join(f"{n:>20}" for n in names))
    for stage in dict.fromkeys(TRAIN_STAGES + INFER_STAGES):
        print(f"{stage:<12}" + "".join(f"{columns[n].get(stage, float('nan')):>20.3f}" for n in names))
    print(f"{'total':<12}" + "".join(f"{sum(columns[n].values()):>20.3f}" for n in names))
    for n in names:
        if n.endswith("infer"):
            total = sum(columns[n].values())
            print(f"{n}: {total:.2f} s per frame = {total / 1.5:.2f}x the 1.5 s target")


if __name__ == "__main__":
    main()
