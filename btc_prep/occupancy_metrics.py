"""Occupancy estimation metrics of the paper's Appendix E (Table E): precision, recall, F1, accuracy over the
voxels of R_OC u R_SM, and object coverage, at thresholds 0.3 / 0.5 / 0.7.

A voxel is predicted positive when P(O_S) > t (strictly). Object coverage is the share of the given GT boxes
that contain (voxel centre inside the box, faces inclusive) at least one voxel of R_OC u R_SM with P > t.
Counts are summed over frames before the ratios are taken (micro average); a ratio with a zero
denominator is nan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .spherical import SphericalGrid, box_voxel_max

THRESHOLDS = (0.3, 0.5, 0.7)


@dataclass(frozen=True)
class OccupancyMetrics:
    threshold: float
    precision: float
    recall: float
    f1: float
    accuracy: float
    object_coverage: float
    tp: int
    fp: int
    fn: int
    tn: int
    num_boxes: int
    covered_boxes: int


def _ratio(num: int, den: int) -> float:
    return num / den if den else float("nan")


def dense_probability(coords: np.ndarray, prob: np.ndarray, grid: SphericalGrid) -> np.ndarray:
    """Scatter sparse predictions ((K, 3) voxel coordinates, (K,) P) into a dense float32 grid (0 elsewhere)."""
    out = np.zeros(grid.shape, dtype=np.float32)
    c = np.asarray(coords, dtype=np.intp).reshape(-1, 3)
    out[c[:, 0], c[:, 1], c[:, 2]] = np.asarray(prob, dtype=np.float32).reshape(-1)
    return out


class OccupancyEvaluator:
    """Accumulates the Table E counts over frames: call add() per frame, then result()."""

    def __init__(self, grid: SphericalGrid, thresholds: tuple[float, ...] = THRESHOLDS):
        self.grid = grid
        self.thresholds = tuple(float(t) for t in thresholds)
        n = len(self.thresholds)
        self._conf = np.zeros((n, 4), dtype=np.int64)  # tp, fp, fn, tn
        self._covered = np.zeros(n, dtype=np.int64)
        self._boxes = 0

    def add(self, prob: np.ndarray, region: np.ndarray, target: np.ndarray, boxes: np.ndarray) -> None:
        """prob: dense (n_r, n_phi, n_theta) P(O_S); region: dense bool R_OC u R_SM; target: dense O_S-bar (0/1);
        boxes: (M, 7) LiDAR GT boxes for object coverage."""
        shape = self.grid.shape
        for name, a in (("prob", prob), ("region", region), ("target", target)):
            if np.shape(a) != shape:
                raise ValueError(f"{name} has shape {np.shape(a)}, expected the grid shape {shape}")
        region = np.asarray(region, dtype=bool)
        p = np.asarray(prob)[region]
        y = np.asarray(target)[region] != 0
        masked = np.where(region, np.asarray(prob, dtype=np.float64), -np.inf)
        box_max = box_voxel_max(masked, boxes, self.grid)
        for i, t in enumerate(self.thresholds):
            pred = p > t
            tp = int(np.count_nonzero(pred & y))
            fp = int(np.count_nonzero(pred & ~y))
            fn = int(np.count_nonzero(~pred & y))
            self._conf[i] += (tp, fp, fn, len(p) - tp - fp - fn)
            self._covered[i] += int(np.count_nonzero(box_max > t))
        self._boxes += len(box_max)

    def result(self) -> list[OccupancyMetrics]:
        out = []
        for i, t in enumerate(self.thresholds):
            tp, fp, fn, tn = (int(v) for v in self._conf[i])
            precision, recall = _ratio(tp, tp + fp), _ratio(tp, tp + fn)
            f1 = _ratio(2 * tp, 2 * tp + fp + fn)
            out.append(OccupancyMetrics(threshold=t, precision=precision, recall=recall, f1=f1,
                                        accuracy=_ratio(tp + tn, tp + fp + fn + tn),
                                        object_coverage=_ratio(int(self._covered[i]), self._boxes),
                                        tp=tp, fp=fp, fn=fn, tn=tn, num_boxes=self._boxes,
                                        covered_boxes=int(self._covered[i])))
        return out


def occupancy_metrics(prob: np.ndarray, region: np.ndarray, target: np.ndarray, boxes: np.ndarray,
                      grid: SphericalGrid, thresholds: tuple[float, ...] = THRESHOLDS) -> list[OccupancyMetrics]:
    """Table E metrics of a single frame (see OccupancyEvaluator for several)."""
    ev = OccupancyEvaluator(grid, thresholds)
    ev.add(prob, region, target, boxes)
    return ev.result()


def format_table(metrics: list[OccupancyMetrics]) -> str:
    """The metrics as the paper's Table E (percentages)."""
    lines = ["threshold  precision  recall    F1        accuracy  coverage"]
    for m in metrics:
        vals = [m.precision, m.recall, m.f1, m.accuracy, m.object_coverage]
        # 0 / 0 (nothing predicted, say) is undefined: n/a, not nan
        lines.append(f"{m.threshold:<9.2f}  " + "  ".join("   n/a   " if math.isnan(v) else f"{100 * v:6.1f} % "
                                                           for v in vals))
    return "\n".join(lines)
