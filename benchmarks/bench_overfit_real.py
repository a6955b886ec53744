"""Real-geometry learning check: the paper-size Car config (kitti_car) trained on the real sample's train frames
and evaluated on those same frames. A model that cannot overfit six frames has a broken path somewhere between
calib, FOV crop, anchors, targets and the ROI head; synthetic scenes, whose calib is fixed, cannot show that.

    python benchmarks/bench_overfit_real.py [--epochs 100] [--batch-size 2] [--threads 2] [--eval-every 30]
        [--lr LR] [--bn-momentum 0.1] [--seed S]

AP on six frames. The devkit samples the precision-recall curve at 41 thresholds taken from the true positives,
so n < 41 valid objects cap AP_R40 at 100 (n - 1) / 40, even for perfect boxes (docs/evaluation.md); the
sample's 6 train frames have 11 moderate cars, a cap of 25.0. The AP is therefore computed with every frame and
its predictions listed K times, K the smallest count that gives each difficulty >= 41 valid cars: that is the
same precision-recall curve (every count scales by K), sampled without the cap. The label files themselves as
detections score 100 on it, which this run checks and prints as its first row. The single-copy AP (the capped
one) is printed beside it.

Augmentation is off (the point is memorising these frames, not generalising). The baseline measured in the same
run is the untrained model (step 0) on the same frames. Training runs in pieces of --eval-every steps, each
resumed from the last one's checkpoint (which equals an uninterrupted run, schedule included), with an evaluation
between pieces; it stops early once the target is met. Target: 3D AP >= 90 (Car moderate, R40, on
the repeated frames).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from btc_model.config import load_config
from btc_model.data.dataset import DataSources
from btc_model.detector import BtcDet
from btc_model.evaluation import evaluate
from btc_model.infer import ground_truth_labels, run_inference
from btc_model.train import dataset_from_config, train
from btc_prep.gtdb import build_gtdb
from btc_prep.kitti import Labels
from btc_prep.shapes import PaperHeuristic, ShapeConfig, assemble_shapes

REPO = Path(__file__).resolve().parents[1]
TARGET = ("3D R40 moderate", 90.0)
MIN_VALID = 41  # the devkit's recall samples: fewer valid objects cap the AP (docs/evaluation.md)


def scores(gt: list[Labels], predictions: list[Labels], copies: int) -> dict[str, float]:
    """Car AP of the predictions with every frame listed `copies` times, and the single-copy 3D R40 moderate."""
    result = evaluate(gt * copies, predictions * copies, classes=("Car",))
    single = evaluate(gt, predictions, classes=("Car",))
    out = {f"3D R40 {d}": result.ap("Car", "3d", d, recall_points=40) or 0.0 for d in ("easy", "moderate", "hard")}
    out["BEV R40 moderate"] = result.ap("Car", "bev", "moderate", recall_points=40) or 0.0
    out["3D R11 moderate"] = result.ap("Car", "3d", "moderate", recall_points=11) or 0.0
    out["single copy 3D R40 mod"] = single.ap("Car", "3d", "moderate", recall_points=40) or 0.0
    return out


def labels_as_detections(gt: list[Labels]) -> list[Labels]:
    return [dataclasses.replace(g, score=np.ones(len(g))) for g in gt]


def copies_needed(gt: list[Labels]) -> int:
    n_valid = evaluate(gt, labels_as_detections(gt), classes=("Car",)).n_gt[0]
    if n_valid.min() < 1:
        raise SystemExit(f"a difficulty has no valid car in these frames ({n_valid.tolist()}): nothing to overfit")
    return math.ceil(MIN_VALID / n_valid.min())


def model_scores(model: BtcDet, frames, gt: list[Labels], copies: int) -> tuple[dict[str, float], float]:
    inference = run_inference(model.eval(), frames)
    return scores(gt, inference.predictions, copies), inference.recall[0.7]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="kitti_car")
    parser.add_argument("--kitti", default=str(REPO.parent / "shared" / "kitti_sample"))
    parser.add_argument("--epochs", type=int, default=100)
    parser.add_argument("--batch-size", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--eval-every", type=int, default=30, help="optimizer steps between evaluations")
    parser.add_argument("--lr", type=float, default=None,
                        help="peak learning rate of the detector (default: the config's, scaled by batch size / "
                             "the config's batch size; Omega's occ_lr scales alike)")
    parser.add_argument("--seed", type=int, default=None,
                        help="the run's seed (initialisation, data order, RoI sampling; default: the config's)")
    parser.add_argument("--bn-momentum", type=float, default=0.1,
                        help="BatchNorm momentum (the config's 0.01 settles only after thousands of steps)")
    args = parser.parse_args()
    for name in ("epochs", "batch_size", "threads", "eval_every"):
        if getattr(args, name) < 1:
            parser.error(f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}")
    if args.lr is not None and args.lr <= 0:
        parser.error(f"--lr must be positive, got {args.lr}")
    if not 0 < args.bn_momentum <= 1:
        parser.error(f"--bn-momentum must be in (0, 1], got {args.bn_momentum}")
    torch.set_num_threads(args.threads)
    kitti = Path(args.kitti)
    if not (kitti / "ImageSets" / "train.txt").is_file():
        raise SystemExit(f"{kitti}: no KITTI sample (ImageSets/train.txt); pass --kitti")

    base = load_config(args.config)
    augment = dataclasses.replace(base.data.augment, gt_sampling=False, flip_probability=0.0,
                                  rotation_range=(0.0, 0.0), scale_range=(1.0, 1.0))
    # BatchNorm momentum 0.1 as in the tiny configs: the released 0.01 keeps 0.99^n of the initial running
    # statistics after n steps (38 % after 100), and an eval-mode forward on such statistics gave proposals
    # scoring 1.0 at places metres away from any car (3D AP 0); recomputing the statistics on the same weights
    # gave sane proposals.
    # The linear scaling rule for the learning rates: kitti_car's 0.01 is for batch 8. At batch 1 and lr 0.01
    # the RPN's losses rose while the one-cycle warm-up passed 0.003 and stood still from step 30 to 180.
    scale = (args.lr / base.optim.lr) if args.lr is not None else args.batch_size / base.optim.batch_size
    config = dataclasses.replace(base, seed=base.seed if args.seed is None else args.seed,
                                 data=dataclasses.replace(base.data, augment=augment),
                                 model=dataclasses.replace(base.model, bn_momentum=args.bn_momentum),
                                 optim=dataclasses.replace(base.optim, epochs=args.epochs, batch_size=args.batch_size,
                                                           lr=base.optim.lr * scale, occ_lr=base.optim.occ_lr * scale))
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        build_gtdb(kitti, "train", tmp / "gtdb")
        assemble_shapes(tmp / "gtdb", tmp / "shapes", PaperHeuristic(ShapeConfig()), targets=("train",),
                        classes=("Car",))
        sources = DataSources(kitti, tmp / "gtdb", "train", tmp / "shapes")
        frames = dataset_from_config(config, sources, training=False)
        gt = ground_truth_labels(frames, [f["frame_id"] for f in frames.frames])
        copies = copies_needed(gt)
        rows = {"label files as detections": (scores(gt, labels_as_detections(gt), copies), None)}
        torch.manual_seed(config.seed)
        rows["untrained (baseline)"] = model_scores(BtcDet(config), frames, gt, copies)
        seconds, run = 0.0, None
        while run is None or (run.state.epoch < config.optim.epochs and not met(rows)):
            t0 = time.perf_counter()
            goal = (0 if run is None else run.state.step) + args.eval_every
            run = train(config, sources, tmp / "run", resume=run is not None, max_steps=goal, progress=True)
            seconds += time.perf_counter() - t0
            label = f"after {run.state.step} steps"
            rows[label] = model_scores(run.model, frames, gt, copies)
            values, recall = rows[label]
            print(f"step {run.state.step}: {TARGET[0]} {values[TARGET[0]]:.2f} (single copy "
                  f"{values['single copy 3D R40 mod']:.2f}), detection recall@0.7 {recall:.3f}", flush=True)

    names = list(rows["label files as detections"][0])
    print(f"{args.config} on the {len(frames)} train frames of {kitti}, evaluated on the same frames listed {copies} "
          f"times; "
          f"batch {args.batch_size}, up to {args.epochs} epochs, lr {config.optim.lr:g} (Omega {config.optim.occ_lr:g}), "
          f"BN momentum {args.bn_momentum:g}, seed {config.seed}, no augmentation, "
          f"{args.threads} threads, "
          f"{seconds:.0f} s training ({seconds / max(run.state.step, 1):.2f} s per step)")
    print(f"{'model':<26}" + "".join(f"{n:>24}" for n in names) + f"{'recall@0.7':>12}")
    for label, (values, recall) in rows.items():
        print(f"{label:<26}" + "".join(f"{values[n]:>24.2f}" for n in names)
              + (f"{recall:>12.3f}" if recall is not None else f"{'-':>12}"))
    print(f"target {TARGET[0]} >= {TARGET[1]:g}: {'met' if met(rows) else 'NOT met'} after {run.state.step} steps")


def met(rows: dict) -> bool:
    return list(rows.values())[-1][0][TARGET[0]] >= TARGET[1]


if __name__ == "__main__":
    main()
