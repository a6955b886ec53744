"""The Waymo Open Dataset 3D detection metric (AP and APH, LEVEL_1 / LEVEL_2, per class and per range) without
TensorFlow, with the rules of the official C++ metric (waymo-open-dataset src/waymo_open_dataset/metrics/).

Per frame and breakdown shard (a class, or a class and a range bucket of each box's own centre), at each of the
101 score cutoffs 0, 0.01, ..., 0.99, 1: predictions with score >= cutoff are matched one-to-one to the ground
truths by the assignment of largest total IoU among pairs with IoU >= the class threshold; matched predictions
are TPs (with heading accuracy 1 - |d heading| / pi), the others FPs; unmatched ground truths of level <= L are
the FNs of LEVEL_L. Counts summed over frames give a precision / recall point per cutoff; AP is the area under
the interpolated curve sampled at least every 0.05 recall. Every rule and its source: docs/waymo.md.

No torch here: the module runs in numpy-only environments.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from btc_prep.errors import InputError
from btc_prep.gtdb import open_split
from btc_prep.parquet_io import read_verified, table_metadata
from btc_prep.runtime import write_bytes_atomic
from btc_prep.waymo.difficulty import LEVEL_1, LEVEL_2, detection_level, evaluated
from btc_prep.waymo.frame import WAYMO_CLASSES

from .kitti import list_ids
from .waymo_match import shard_counts, to_devkit_boxes

# config: metrics/tools/compute_detection_metrics_main.cc GetConfig (= wod_detection_evaluator.py defaults)
IOU_THRESHOLDS = {"Vehicle": 0.7, "Pedestrian": 0.5, "Cyclist": 0.5}
SCORE_CUTOFFS = np.array([i * 0.01 for i in range(100)] + [1.0], dtype=np.float32)
RECALL_DELTA = 0.05  # protos/metrics.proto desired_recall_delta default
LEVELS = (LEVEL_1, LEVEL_2)
LEVEL_NAMES = {LEVEL_1: "LEVEL_1", LEVEL_2: "LEVEL_2"}
ALL_RANGES = "all"
# breakdown_generator.cc BreakdownGeneratorRange: |centre| in the vehicle frame, [0, 30), [30, 50), [50, inf)
RANGES = {"0-30m": (0.0, 30.0), "30-50m": (30.0, 50.0), "50m+": (50.0, math.inf)}
BOX_COLUMNS = ("x", "y", "z", "l", "w", "h", "yaw")


@dataclass(frozen=True)
class GroundTruthFrame:
    """Labelled boxes of one frame: (M, 7) vehicle-frame LiDAR boxes (centre, l, w, h, heading), class names,
    levels from btc_prep.waymo.difficulty.detection_level and num_lidar_points_in_box (boxes with no point are
    not evaluated)."""

    frame_id: str
    boxes: np.ndarray
    names: tuple[str, ...]
    levels: np.ndarray
    num_lidar_points: np.ndarray

    def __post_init__(self):
        n = len(self.names)
        if np.shape(self.boxes) != (n, 7) or np.shape(self.levels) != (n,) or np.shape(self.num_lidar_points) != (n,):
            raise ValueError(f"frame {self.frame_id}: boxes {np.shape(self.boxes)}, levels {np.shape(self.levels)}, "
                             f"num_lidar_points {np.shape(self.num_lidar_points)} for {n} names")
        if not np.isin(self.levels, LEVELS).all():
            raise ValueError(f"frame {self.frame_id}: levels must be 1 or 2, got {np.unique(self.levels)}")


@dataclass(frozen=True)
class PredictionFrame:
    """Detections of one frame: (P, 7) vehicle-frame boxes, class names, scores."""

    frame_id: str
    boxes: np.ndarray
    names: tuple[str, ...]
    scores: np.ndarray

    def __post_init__(self):
        n = len(self.names)
        if np.shape(self.boxes) != (n, 7) or np.shape(self.scores) != (n,):
            raise ValueError(f"frame {self.frame_id}: boxes {np.shape(self.boxes)}, scores {np.shape(self.scores)} "
                             f"for {n} names")


@dataclass(frozen=True)
class WaymoCurve:
    """One breakdown shard at one level: the point of every score cutoff and the AP / APH they give."""

    ap: float
    aph: float
    n_gt: int  # evaluated ground truths of level <= this level
    tp: np.ndarray  # (cutoffs,) int64
    fp: np.ndarray
    fn: np.ndarray
    precision: np.ndarray  # (cutoffs,) float32, as the official ToDetectionMetrics sets them
    recall: np.ndarray
    precision_ha: np.ndarray


@dataclass(frozen=True)
class WaymoReport:
    """curves[(class, range, level)], range ALL_RANGES or a RANGES key, level 1 or 2."""

    classes: tuple[str, ...]
    n_frames: int
    curves: dict[tuple[str, str, int], WaymoCurve]
    missing_predictions: tuple[str, ...] = ()
    score_cutoffs: np.ndarray = field(default_factory=lambda: SCORE_CUTOFFS.copy())

    def format(self) -> str:
        """AP / APH in percent, overall and per range, one row per class and level."""
        lines = [f"frames: {self.n_frames}"]
        if self.missing_predictions:
            lines.append(f"frames without a prediction entry (counted as no detections): "
                         f"{len(self.missing_predictions)} [{list_ids(self.missing_predictions)}]")
        lines.append("Waymo 3D detection (official metric), AP / APH in %; IoU " +
                     ", ".join(f"{c} {IOU_THRESHOLDS[c]:.1f}" for c in self.classes))
        head = f"{'class':<11}{'level':<9}{'GT':>8}{'AP':>8}{'APH':>8}"
        for name in RANGES:
            head += f" | {name + ' AP':>11}{'APH':>7}"
        lines.append(head)
        for cls in self.classes:
            for level in LEVELS:
                c = self.curves[(cls, ALL_RANGES, level)]
                row = f"{cls:<11}{LEVEL_NAMES[level]:<9}{c.n_gt:>8}{100 * c.ap:>8.2f}{100 * c.aph:>8.2f}"
                for name in RANGES:
                    r = self.curves[(cls, name, level)]
                    row += f" | {100 * r.ap:>11.2f}{100 * r.aph:>7.2f}"
                lines.append(row)
        empty = [f"{cls} {name}" for (cls, name, level), c in self.curves.items() if level == LEVEL_2 and c.n_gt == 0]
        if empty:
            lines.append("no ground truth (AP 0 by the official rule): " + ", ".join(empty))
        return "\n".join(lines) + "\n"

    def to_json_dict(self) -> dict:
        classes: dict = {}
        for (cls, rng, level), c in self.curves.items():
            classes.setdefault(cls, {}).setdefault(rng, {})[LEVEL_NAMES[level]] = {
                "ap": float(c.ap), "aph": float(c.aph), "n_gt": c.n_gt,
                "tp": c.tp.tolist(), "fp": c.fp.tolist(), "fn": c.fn.tolist(),
                "precision": [float(v) for v in c.precision], "recall": [float(v) for v in c.recall],
                "precision_ha": [float(v) for v in c.precision_ha]}
        return {"dataset": "waymo", "n_frames": self.n_frames, "missing_predictions": list(self.missing_predictions),
                "protocol": {"matcher": "hungarian (largest total IoU)", "iou_thresholds": IOU_THRESHOLDS,
                             "box_type": "3D", "recall_delta": RECALL_DELTA,
                             "score_cutoffs": [float(v) for v in self.score_cutoffs],
                             "ranges_m": {k: [lo, None if math.isinf(hi) else hi] for k, (lo, hi) in RANGES.items()},
                             "ap_scale": "fraction"},
                "classes": classes}

    def write_json(self, path: str | Path) -> None:
        """Atomic write (temp file + rename)."""
        text = json.dumps(self.to_json_dict(), indent=1, allow_nan=False)
        write_bytes_atomic(path, (text + "\n").encode())


# ----------------------------------------------------------------------------------------------------- AP
def pr_points(tp: np.ndarray, fp: np.ndarray, fn: np.ndarray, sum_ha: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(precision, recall, heading-weighted precision) per cutoff, float32 (detection_metrics.cc
    ToDetectionMetrics): 0 without a prediction; a point of recall 0 gets precision 1."""
    tp, fp, fn = (np.asarray(a, np.int64) for a in (tp, fp, fn))
    n_pred, n_gt = tp + fp, tp + fn
    with np.errstate(invalid="ignore", divide="ignore"):
        precision = np.where(n_pred > 0, tp.astype(np.float32) / n_pred.astype(np.float32), 0).astype(np.float32)
        precision_ha = np.where(n_pred > 0, np.asarray(sum_ha, np.float32) / n_pred.astype(np.float32),
                                0).astype(np.float32)
        recall = np.where(n_gt > 0, tp.astype(np.float32) / n_gt.astype(np.float32), 0).astype(np.float32)
    precision[recall == 0] = 1.0
    precision_ha[recall == 0] = 1.0
    return precision, recall, precision_ha


def average_precision(precision: Sequence[float], recall: Sequence[float], recall_delta: float = RECALL_DELTA
                      ) -> float:
    """Area under the PR curve, as metrics_utils.cc ComputeMeanAveragePrecision computes it.

    The best precision per recall (with (0, 1) added) is made monotone from high recall down; where two
    neighbouring recalls are more than recall_delta apart, points of the higher recall's precision are put in
    every recall_delta below it; the point at recall 0 takes the precision of the next one; then trapezoids.
    Arithmetic in float32 as there, so results agree to the last digit.
    """
    delta = np.float32(recall_delta)
    best: dict[np.float32, np.float32] = {np.float32(0.0): np.float32(1.0)}
    for p, r in zip(np.asarray(precision, np.float32), np.asarray(recall, np.float32)):
        best[r] = max(best.get(r, np.float32(0.0)), p)
    curve: list[tuple[np.float32, np.float32]] = []  # (precision, recall), recall descending
    last = min(best)
    top = np.float32(0.0)
    for r in sorted(best, reverse=True):
        while last - r > delta + np.float32(1e-6):
            last = np.float32(last - delta)
            curve.append((top, last))
        top = max(best[r], top)
        curve.append((top, r))
        last = r
    if len(curve) >= 2:
        curve[-1] = (curve[-2][0], curve[-1][1])
    area = np.float32(0.0)
    for (p0, r0), (p1, r1) in itertools.pairwise(curve):
        area = np.float32(float(area) + 0.5 * float(r0 - r1) * float(p0 + p1))
    return float(area)


# --------------------------------------------------------------------------------------------- evaluation
def _vehicle_range(boxes: np.ndarray) -> np.ndarray:
    return np.sqrt((np.asarray(boxes, np.float64)[:, :3] ** 2).sum(axis=1))


@dataclass
class _Side:
    """The boxes of one side (ground truth or predictions) of one class, all frames, frame-major."""

    frame: np.ndarray  # (N,) frame index
    boxes: np.ndarray  # (N, 7) LiDAR boxes
    score: np.ndarray  # (N,) float32 (ground truth: zeros)
    level: np.ndarray  # (N,) int8 (predictions: zeros)

    def select(self, keep: np.ndarray) -> _Side:
        return _Side(self.frame[keep], self.boxes[keep], self.score[keep], self.level[keep])

    def offsets(self, n_frames: int) -> np.ndarray:
        return np.searchsorted(self.frame, np.arange(n_frames + 1)).astype(np.int64)


def _side(frames: list, index: dict[str, int], cls: str, is_gt: bool) -> _Side:
    parts_f, parts_b, parts_s, parts_l = [], [], [], []
    for fr in frames:
        keep = np.array([n == cls for n in fr.names], dtype=bool)
        if is_gt:
            keep &= evaluated(fr.num_lidar_points)
        boxes = np.asarray(fr.boxes, np.float64).reshape(-1, 7)[keep]
        parts_f.append(np.full(len(boxes), index[fr.frame_id], np.int64))
        parts_b.append(boxes)
        parts_s.append(np.zeros(len(boxes), np.float32) if is_gt else np.asarray(fr.scores, np.float32)[keep])
        parts_l.append(np.asarray(fr.levels, np.int8)[keep] if is_gt else np.zeros(len(boxes), np.int8))
    if not frames:
        return _Side(np.zeros(0, np.int64), np.zeros((0, 7)), np.zeros(0, np.float32), np.zeros(0, np.int8))
    side = _Side(np.concatenate(parts_f), np.concatenate(parts_b), np.concatenate(parts_s), np.concatenate(parts_l))
    # frame-major, highest score first; stable, so equal scores keep their input order
    return side.select(np.lexsort((-side.score.astype(np.float64), side.frame)))


def _curves(gt: _Side, pred: _Side, n_frames: int, threshold: float) -> dict[int, WaymoCurve]:
    tp, fp, fn1, fn2, sum_ha = shard_counts(
        pred.offsets(n_frames), to_devkit_boxes(pred.boxes), pred.score, np.ascontiguousarray(pred.boxes[:, 6]),
        gt.offsets(n_frames), to_devkit_boxes(gt.boxes), gt.level, np.ascontiguousarray(gt.boxes[:, 6]),
        np.float32(threshold), SCORE_CUTOFFS)
    out = {}
    for level, fn in ((LEVEL_1, fn1), (LEVEL_2, fn2)):
        precision, recall, precision_ha = pr_points(tp, fp, fn, sum_ha)
        out[level] = WaymoCurve(ap=average_precision(precision, recall), aph=average_precision(precision_ha, recall),
                                n_gt=int((gt.level <= level).sum()), tp=tp, fp=fp, fn=fn, precision=precision,
                                recall=recall, precision_ha=precision_ha)
    return out


def _frame_index(gt: Sequence[GroundTruthFrame], pred: Sequence[PredictionFrame]) -> dict[str, int]:
    for what, frames in (("ground truth", gt), ("predictions", pred)):
        ids = [f.frame_id for f in frames]
        if len(set(ids)) != len(ids):
            dup = next(i for i in ids if ids.count(i) > 1)
            raise ValueError(f"{what}: frame {dup} given twice")
    return {fid: k for k, fid in enumerate(sorted({f.frame_id for f in gt} | {f.frame_id for f in pred}))}


def evaluate_waymo(gt: Sequence[GroundTruthFrame], pred: Sequence[PredictionFrame],
                   classes: Sequence[str] = WAYMO_CLASSES, missing_predictions: Sequence[str] = ()) -> WaymoReport:
    """AP / APH of every class, level and range bucket over the frames of gt and pred (a frame on one side
    only is evaluated with nothing on the other, as the official tool does). Predictions of other classes are
    ignored."""
    unknown = [c for c in classes if c not in WAYMO_CLASSES]
    if unknown or not classes:
        raise ValueError(f"classes {unknown or 'empty'}: choose from {', '.join(WAYMO_CLASSES)}")
    index = _frame_index(gt, pred)
    n_frames = len(index)
    curves: dict[tuple[str, str, int], WaymoCurve] = {}
    for cls in classes:
        g, p = _side(list(gt), index, cls, True), _side(list(pred), index, cls, False)
        for level, curve in _curves(g, p, n_frames, IOU_THRESHOLDS[cls]).items():
            curves[(cls, ALL_RANGES, level)] = curve
        g_range, p_range = _vehicle_range(g.boxes), _vehicle_range(p.boxes)
        for name, (lo, hi) in RANGES.items():
            shard = _curves(g.select((g_range >= lo) & (g_range < hi)), p.select((p_range >= lo) & (p_range < hi)),
                            n_frames, IOU_THRESHOLDS[cls])
            for level, curve in shard.items():
                curves[(cls, name, level)] = curve
    return WaymoReport(tuple(classes), n_frames, curves, tuple(missing_predictions))


# ------------------------------------------------------------------------------------------------- files
def _columns(table: pa.Table, path: Path, names: Sequence[str]) -> dict[str, np.ndarray]:
    missing = [n for n in names if n not in table.column_names]
    if missing:
        raise InputError(path, f"missing column(s) {', '.join(missing)}")
    out = {}
    for n in names:
        col = table.column(n)
        if col.null_count:
            raise InputError(path, f"column {n} has {col.null_count} null value(s)")
        out[n] = np.asarray(col.to_pylist(), dtype=object) if pa.types.is_string(col.type) else col.to_numpy()
    return out


def _check_classes(path: Path, names: np.ndarray) -> None:
    bad = sorted(set(names.tolist()) - set(WAYMO_CLASSES))
    if bad:
        raise InputError(path, f"unknown class {bad[0]!r} (expected {', '.join(WAYMO_CLASSES)})")


def _check_finite(path: Path, cols: dict[str, np.ndarray], names: Sequence[str]) -> None:
    for n in names:
        values = np.asarray(cols[n], np.float64)
        if not np.isfinite(values).all():
            raise InputError(path, f"column {n}: {int((~np.isfinite(values)).sum())} non-finite value(s)")


def _split_by_frame(frame_ids: np.ndarray, order: Sequence[str]) -> dict[str, np.ndarray]:
    rows: dict[str, list[int]] = {fid: [] for fid in order}
    for k, fid in enumerate(frame_ids.tolist()):
        rows[fid].append(k)
    return {fid: np.array(r, dtype=np.int64) for fid, r in rows.items()}


_GT_BOX = ("box_x", "box_y", "box_z", "box_l", "box_w", "box_h", "box_yaw")


def read_waymo_ground_truth(gtdb_dir: str | Path, split: str) -> list[GroundTruthFrame]:
    """Ground truth of a Waymo gtdb split (frames and objects tables of one build), boxes moved from the
    sensor frame back to the vehicle frame by the frame's TOP lidar origin."""
    tables = open_split(gtdb_dir, split)
    fpath, opath = tables.frames_path, tables.objects_path
    if tables.dataset != "waymo":
        raise InputError(fpath, f"is a {tables.dataset} gtdb table, not a Waymo one (--dataset waymo)")
    frames = _columns(tables.frames, fpath, ("frame_id", "sensor_x", "sensor_y", "sensor_z"))
    objects = _columns(tables.objects, opath, ("frame_id", "class", *_GT_BOX, "difficulty",
                                               "num_lidar_points_in_box", "stated_difficulty"))
    _check_finite(fpath, frames, ("sensor_x", "sensor_y", "sensor_z"))
    _check_finite(opath, objects, _GT_BOX)
    _check_classes(opath, objects["class"])
    ids = frames["frame_id"].tolist()
    if len(set(ids)) != len(ids):
        raise InputError(fpath, f"frame {next(i for i in ids if ids.count(i) > 1)} listed twice")
    strays = sorted(set(objects["frame_id"].tolist()) - set(ids))
    if strays:
        raise InputError(opath, f"objects of frame {strays[0]}, which the frames table does not list")
    level = np.asarray(objects["difficulty"])
    if not np.array_equal(level, detection_level(objects["stated_difficulty"], objects["num_lidar_points_in_box"])):
        raise InputError(opath, "column difficulty disagrees with detection_level(stated_difficulty, "
                                "num_lidar_points_in_box); rebuild the gtdb")
    boxes = np.stack([np.asarray(objects[c], np.float64) for c in _GT_BOX], axis=1)
    origin = np.stack([np.asarray(frames[c], np.float64) for c in ("sensor_x", "sensor_y", "sensor_z")], axis=1)
    rows = _split_by_frame(objects["frame_id"], ids)
    out = []
    for k, fid in enumerate(ids):
        r = rows[fid]
        b = boxes[r].copy()
        b[:, :3] += origin[k]
        out.append(GroundTruthFrame(fid, b, tuple(objects["class"][r].tolist()), level[r].astype(np.int8),
                                    np.asarray(objects["num_lidar_points_in_box"])[r].astype(np.int64)))
    return out


def read_detections(path: str | Path) -> tuple[list[PredictionFrame], tuple[str, ...]]:
    """A detections table (frame_id, class, score, x, y, z, l, w, h, yaw in the vehicle frame; metadata
    frame_ids lists every processed frame) -> one PredictionFrame per listed frame, and the listed ids."""
    path = Path(path)
    meta = table_metadata(path)
    listed = meta.get("frame_ids")
    if not isinstance(listed, list) or not all(isinstance(f, str) for f in listed):
        raise InputError(path, "metadata has no frame_ids list (every frame the detector processed)")
    if len(set(listed)) != len(listed):
        raise InputError(path, f"metadata frame_ids lists frame {next(f for f in listed if listed.count(f) > 1)} "
                               "twice")
    cols = _columns(read_verified(path), path, ("frame_id", "class", "score", *BOX_COLUMNS))
    _check_finite(path, cols, ("score", *BOX_COLUMNS))
    _check_classes(path, cols["class"])
    strays = sorted(set(cols["frame_id"].tolist()) - set(listed))
    if strays:
        raise InputError(path, f"detections of frame {strays[0]}, which metadata frame_ids does not list")
    boxes = np.stack([np.asarray(cols[c], np.float64) for c in BOX_COLUMNS], axis=1)
    rows = _split_by_frame(cols["frame_id"], listed)
    frames = [PredictionFrame(fid, boxes[r], tuple(cols["class"][r].tolist()),
                              np.asarray(cols["score"], np.float64)[r]) for fid, r in rows.items()]
    return frames, tuple(listed)


@dataclass(frozen=True)
class WaymoInputs:
    gt: list[GroundTruthFrame]
    pred: list[PredictionFrame]
    missing_predictions: tuple[str, ...]  # split frames the detections table does not list


def load_waymo(gtdb_dir: str | Path, split: str, pred_path: str | Path, allow_missing: bool = False) -> WaymoInputs:
    """Ground truth of the split and the detections, checked to cover the same frames: a detected frame outside
    the split is an error; a split frame the detections do not list is one too, unless allow_missing (then it
    is a frame without detections)."""
    gt = read_waymo_ground_truth(gtdb_dir, split)
    pred, listed = read_detections(pred_path)
    split_ids = [f.frame_id for f in gt]
    outside = sorted(set(listed) - set(split_ids))
    if outside:
        raise InputError(pred_path, f"frame {outside[0]} is not in split {split!r} of {gtdb_dir}"
                                    + (f" ({len(outside)} such frames)" if len(outside) > 1 else ""))
    listed_set = set(listed)
    missing = tuple(fid for fid in split_ids if fid not in listed_set)
    if missing and not allow_missing:
        raise InputError(pred_path, f"no entry in frame_ids for {len(missing)} of {len(split_ids)} frames of split "
                                    f"{split!r}: {list_ids(missing)} (--allow-missing evaluates them as frames "
                                    "without detections)")
    return WaymoInputs(gt, pred, missing)
