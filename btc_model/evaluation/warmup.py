"""Compile and cache the evaluator's numba kernels once, at set-up, instead of in a user's first btc-eval.

numba caches compiled kernels per argument types next to the code (cache=True); a fresh install has none,
and compiling them all costs 15-25 s. `./run.sh` calls `python -m btc_model.evaluation.warmup` after
installing; benchmarks/bench_eval.py measures a cold and a warm first run.
"""

from __future__ import annotations

import numpy as np

from btc_prep.kitti import Labels

from .kitti import CLASSES, evaluate


def _frame(rng: np.random.Generator, n: int, with_score: bool) -> Labels:
    """n plausible objects of every class: boxes in front of the camera, sizes of KITTI objects."""
    names = [CLASSES[i % len(CLASSES)] for i in range(n)]
    left = rng.uniform(0, 1000, n)
    top = rng.uniform(150, 200, n)
    bbox = np.stack([left, top, left + rng.uniform(40, 200, n), top + rng.uniform(30, 120, n)], axis=1)
    dims = np.stack([rng.uniform(1.4, 1.8, n), rng.uniform(0.6, 1.8, n), rng.uniform(0.8, 4.5, n)], axis=1)
    loc = np.stack([rng.uniform(-10, 10, n), np.full(n, 1.6), rng.uniform(5, 50, n)], axis=1)
    return Labels(names, np.zeros(n), np.zeros(n, np.int64), rng.uniform(-np.pi, np.pi, n), bbox, dims, loc,
                  rng.uniform(-np.pi, np.pi, n), rng.uniform(0, 1, n) if with_score else None)


def warm_caches() -> None:
    """One small evaluation through every kind (bbox, BEV, 3-D, AOS), both overlap sets: every kernel and the
    argument types real runs use."""
    rng = np.random.default_rng(0)
    gt = [_frame(rng, 6, False) for _ in range(2)]
    pred = [_frame(rng, 6, True) for _ in range(2)]
    pred[0] = Labels(gt[0].names, gt[0].truncated, gt[0].occluded, gt[0].alpha, gt[0].bbox, gt[0].dimensions,
                     gt[0].location, gt[0].rotation_y, np.full(len(gt[0]), 0.9))
    evaluate(gt, pred, overlap_sets=("strict", "loose"))


if __name__ == "__main__":
    warm_caches()
