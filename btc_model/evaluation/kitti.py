"""KITTI 3D-object AP with the semantics of the official devkit (devkit_object/cpp/evaluate_object.cpp).

Per class (Car, Pedestrian, Cyclist), difficulty (easy, moderate, hard) and metric (image bbox, BEV, 3D;
AOS on the image metric), over all frames:
  cleanData          ground truth -> 0 valid / 1 ignored (neighbour class, too hard) / -1 other class;
                     detections -> 0 valid / 1 ignored (2D height < min) / -1 other class; DontCare regions.
  computeStatistics  greedy assignment, ground truth in file order, TP / FP / FN and orientation similarity.
  getThresholds      41 score thresholds at (nearly) evenly spaced recall 0, 1/40, ..., 1.
  precision          tp / (tp + fp) per threshold, then max over all thresholds to the right.
  AP                 R11: mean of samples 0, 4, ..., 40; R40: mean of samples 1..40; x 100.
docs/evaluation.md states every rule and where OpenPCDet's python evaluator differs.

No torch here: this module runs in numpy-only environments.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from collections.abc import Mapping, Sequence

import numpy as np

from btc_prep.errors import InputError
from btc_prep.jit import njit
from btc_prep.kitti import Labels, read_image_set, read_label

from .iou import camera_boxes, frame_overlaps

CLASSES = ("Car", "Pedestrian", "Cyclist")
# Ground truth of these classes is neither a TP nor a FN for the evaluated class (strcasecmp in the devkit).
NEIGHBOUR_CLASS = {"Car": "Van", "Pedestrian": "Person_sitting"}
DONTCARE = "DontCare"
DIFFICULTIES = ("easy", "moderate", "hard")
MIN_HEIGHT = (40, 25, 25)  # pixels; ints as in the devkit
MAX_OCCLUSION = (0, 1, 2)
MAX_TRUNCATION = (0.15, 0.3, 0.5)
METRICS = ("bbox", "bev", "3d")
KINDS = ("bbox", "bev", "3d", "aos")  # result slots: the three overlaps, then AOS (image metric)
N_SAMPLE_PTS = 41

# Minimum overlap per class for (bbox, bev, 3d). "strict" is the devkit's MIN_OVERLAP; "loose" is the
# devkit's commented-out alternative, which OpenPCDet prints as the second block (e.g. Car AP@0.70, 0.50, 0.50).
OVERLAP_SETS: dict[str, dict[str, tuple[float, float, float]]] = {
    "strict": {"Car": (0.7, 0.7, 0.7), "Pedestrian": (0.5, 0.5, 0.5), "Cyclist": (0.5, 0.5, 0.5)},
    "loose": {"Car": (0.7, 0.5, 0.5), "Pedestrian": (0.5, 0.25, 0.25), "Cyclist": (0.5, 0.25, 0.25)},
}
INVALID_ALPHA = -10.0  # any detection with this alpha switches AOS off, as in the devkit
MISSING_COORD = -1000.0  # the devkit's "no 3D box" sentinel


# ----------------------------------------------------------------------------------------------
# results
@dataclass(frozen=True)
class EvalResult:
    """All numbers of one evaluation.

    Arrays are indexed [class, overlap set, kind, difficulty(, sample)] with kind in KINDS
    (bbox, bev, 3d, aos). Entries the devkit does not evaluate are NaN and `evaluated` is False there:
    a class never detected (for that metric), or AOS switched off. `recall` is the raw recall at each
    threshold (AOS rows repeat the bbox recall); samples beyond the number of thresholds are 0.
    """

    classes: tuple[str, ...]
    overlap_sets: tuple[str, ...]
    min_overlaps: np.ndarray  # (n_sets, 3 metrics, n_classes)
    precision: np.ndarray  # (n_classes, n_sets, 4, 3, 41)
    recall: np.ndarray  # (n_classes, n_sets, 4, 3, 41)
    ap_r11: np.ndarray  # (n_classes, n_sets, 4, 3), percent
    ap_r40: np.ndarray  # (n_classes, n_sets, 4, 3), percent
    evaluated: np.ndarray  # (n_classes, 4) bool
    n_gt: np.ndarray  # (n_classes, 3) valid ground-truth objects (recall denominator)
    n_thresholds: np.ndarray  # (n_classes, n_sets, 3 metrics, 3)
    compute_aos: bool
    n_frames: int
    frame_ids: tuple[str, ...] = ()
    missing_predictions: tuple[str, ...] = ()
    n_detections: dict[str, int] = field(default_factory=dict)
    # Further metric groups computed elsewhere (e.g. occupancy precision / recall / F1 of the model's Omega);
    # printed and written to JSON next to the APs. Add with with_extra().
    extra: dict[str, dict[str, float]] = field(default_factory=dict)

    def with_extra(self, group: str, metrics: Mapping[str, float]) -> EvalResult:
        """A copy with one more metric group, e.g. result.with_extra("occupancy", {"f1": 0.8})."""
        if group in self.extra:
            raise ValueError(f"metric group {group!r} already present")
        values = {str(k): float(v) for k, v in metrics.items()}
        return dataclasses.replace(self, extra={**self.extra, group: values})

    def ap(self, cls: str, kind: str, difficulty: str, overlap_set: str = "strict",
           recall_points: int = 40) -> float | None:
        """AP in percent, or None where the devkit does not evaluate (or the value is undefined)."""
        if recall_points not in (11, 40):
            raise ValueError("recall_points must be 11 or 40")
        table = self.ap_r40 if recall_points == 40 else self.ap_r11
        value = table[self.classes.index(cls), self.overlap_sets.index(overlap_set), KINDS.index(kind),
                      DIFFICULTIES.index(difficulty)]
        return None if math.isnan(value) else float(value)

    def summary(self) -> dict[str, float | None]:
        """Flat keys like OpenPCDet's logs: 'Car_3d/moderate_R40', 'Car_bev/easy_R11' (strict set only)."""
        out: dict[str, float | None] = {}
        names = {"bbox": "image", "bev": "bev", "3d": "3d", "aos": "aos"}
        for cls in self.classes:
            for kind in KINDS:
                for diff in DIFFICULTIES:
                    for pts in (11, 40):
                        out[f"{cls}_{names[kind]}/{diff}_R{pts}"] = self.ap(cls, kind, diff, self.overlap_sets[0], pts)
        return out


# ----------------------------------------------------------------------------------------------
# numba kernels: one curve = one class x difficulty x metric x min overlap over all frames
_NO_DETECTION = -10000000.0


@njit()
def _frame_statistics(ig_gt: np.ndarray, ig_det: np.ndarray, is_dc: np.ndarray, score: np.ndarray,
                      gt_alpha: np.ndarray, det_alpha: np.ndarray, iou: np.ndarray, ioa: np.ndarray,
                      base: int, min_overlap: float, thresh: float, compute_fp: bool, compute_aos: bool,
                      assigned: np.ndarray, tp_scores: np.ndarray, n_tp_scores: int
                      ) -> tuple[int, int, int, float, int]:
    """computeStatistics for one frame. Returns tp, fp, fn, similarity (-1: none), new n_tp_scores."""
    nd = ig_det.shape[0]
    ng = ig_gt.shape[0]
    for j in range(nd):
        assigned[j] = False
    tp = 0
    fp = 0
    fn = 0
    similarity = 0.0
    for i in range(ng):
        if ig_gt[i] == -1:
            continue
        det_idx = -1
        valid_detection = _NO_DETECTION
        max_overlap = 0.0
        assigned_ignored_det = False
        for j in range(nd):
            if ig_det[j] == -1 or assigned[j]:
                continue
            if compute_fp and score[j] < thresh:
                continue
            overlap = iou[base + j * ng + i]
            if overlap <= min_overlap:
                continue
            if not compute_fp:
                if score[j] > valid_detection:
                    det_idx = j
                    valid_detection = score[j]
            elif (overlap > max_overlap or assigned_ignored_det) and ig_det[j] == 0:
                max_overlap = overlap
                det_idx = j
                valid_detection = 1.0
                assigned_ignored_det = False
            elif valid_detection == _NO_DETECTION and ig_det[j] == 1:
                det_idx = j
                valid_detection = 1.0
                assigned_ignored_det = True
        if valid_detection == _NO_DETECTION:
            if ig_gt[i] == 0:
                fn += 1
        elif ig_gt[i] == 1 or ig_det[det_idx] == 1:
            assigned[det_idx] = True
        else:
            tp += 1
            if not compute_fp:
                tp_scores[n_tp_scores] = score[det_idx]
                n_tp_scores += 1
            if compute_aos:
                similarity += (1.0 + math.cos(gt_alpha[i] - det_alpha[det_idx])) / 2.0
            assigned[det_idx] = True
    if compute_fp:
        for j in range(nd):
            if not (assigned[j] or ig_det[j] != 0 or score[j] < thresh):
                fp += 1
        nstuff = 0
        for i in range(ng):
            if not is_dc[i]:
                continue
            for j in range(nd):
                if assigned[j] or ig_det[j] != 0 or score[j] < thresh:
                    continue
                if ioa[base + j * ng + i] > min_overlap:
                    assigned[j] = True
                    nstuff += 1
        fp -= nstuff
        # FPs add similarity 0; a frame with neither TP nor FP does not contribute.
        if compute_aos and tp == 0 and fp == 0:
            similarity = -1.0
    return tp, fp, fn, similarity, n_tp_scores


@njit()
def _get_thresholds(scores: np.ndarray, n_gt: int) -> np.ndarray:
    """getThresholds: scores (descending) closest to recall 0, 1/40, 2/40, ... ."""
    v = np.sort(scores)[::-1]
    out = np.empty(v.shape[0])
    m = 0
    current_recall = 0.0
    n = v.shape[0]
    for i in range(n):
        l_recall = (i + 1) / n_gt
        r_recall = (i + 2) / n_gt if i < n - 1 else l_recall
        if (r_recall - current_recall) < (current_recall - l_recall) and i < n - 1:
            continue
        out[m] = v[i]
        m += 1
        current_recall += 1.0 / (N_SAMPLE_PTS - 1.0)
    return out[:m]


@njit()
def _eval_curve(gt_off: np.ndarray, det_off: np.ndarray, pair_off: np.ndarray, ig_gt: np.ndarray,
                ig_det: np.ndarray, is_dc: np.ndarray, score: np.ndarray, gt_alpha: np.ndarray,
                det_alpha: np.ndarray, iou: np.ndarray, ioa: np.ndarray, min_overlap: float, n_gt: int,
                compute_aos: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """eval_class: returns precision, aos, recall (41 each, before the max filter) and #thresholds."""
    n_frames = gt_off.shape[0] - 1
    max_det = 1
    for f in range(n_frames):
        max_det = max(max_det, det_off[f + 1] - det_off[f])
    assigned = np.zeros(max_det, dtype=np.bool_)
    tp_scores = np.empty(max(ig_gt.shape[0], 1))
    n_scores = 0
    for f in range(n_frames):
        g0, g1, d0, d1 = gt_off[f], gt_off[f + 1], det_off[f], det_off[f + 1]
        if g1 == g0 or d1 == d0:
            continue
        r = _frame_statistics(ig_gt[g0:g1], ig_det[d0:d1], is_dc[g0:g1], score[d0:d1], gt_alpha[g0:g1],
                              det_alpha[d0:d1], iou, ioa, pair_off[f], min_overlap, 0.0, False, False,
                              assigned, tp_scores, n_scores)
        n_scores = r[4]
    thresholds = _get_thresholds(tp_scores[:n_scores], n_gt)
    n_t = thresholds.shape[0]
    tps = np.zeros(n_t, dtype=np.int64)
    fps = np.zeros(n_t, dtype=np.int64)
    fns = np.zeros(n_t, dtype=np.int64)
    sims = np.zeros(n_t)
    for f in range(n_frames):
        g0, g1, d0, d1 = gt_off[f], gt_off[f + 1], det_off[f], det_off[f + 1]
        # The statistics depend only on which relevant detections pass the threshold; thresholds are
        # descending, so that set only grows: recompute when its size changes, reuse otherwise.
        last_active = -1
        tp = fp = fn = 0
        sim = 0.0
        for t in range(n_t):
            active = 0
            for j in range(d0, d1):
                if ig_det[j] != -1 and score[j] >= thresholds[t]:
                    active += 1
            if active != last_active:
                r = _frame_statistics(ig_gt[g0:g1], ig_det[d0:d1], is_dc[g0:g1], score[d0:d1],
                                      gt_alpha[g0:g1], det_alpha[d0:d1], iou, ioa, pair_off[f], min_overlap,
                                      thresholds[t], True, compute_aos, assigned, tp_scores, 0)
                tp, fp, fn, sim = r[0], r[1], r[2], r[3]
                last_active = active
            tps[t] += tp
            fps[t] += fp
            fns[t] += fn
            if sim != -1.0:
                sims[t] += sim
    precision = np.zeros(N_SAMPLE_PTS)
    aos = np.zeros(N_SAMPLE_PTS)
    recall = np.zeros(N_SAMPLE_PTS)
    for t in range(n_t):
        # 0/0 stays NaN as in the devkit (possible only when every detection is absorbed by ignored objects)
        recall[t] = tps[t] / (tps[t] + fns[t]) if tps[t] + fns[t] > 0 else np.nan
        precision[t] = tps[t] / (tps[t] + fps[t]) if tps[t] + fps[t] > 0 else np.nan
        aos[t] = sims[t] / (tps[t] + fps[t]) if tps[t] + fps[t] > 0 else np.nan
    return precision, aos, recall, n_t


def _max_to_the_right(values: np.ndarray, n_thresholds: int) -> np.ndarray:
    """precision[i] = *max_element(precision.begin() + i, end) for i < n_thresholds (NaN-faithful)."""
    out = values.copy()
    for i in range(n_thresholds):
        best = values[i]
        for v in values[i + 1:]:
            if best < v:  # noqa: PLR1730 - max() differs with NaN; std::max_element keeps the first element
                best = v
        out[i] = best
    return out


def ap_from_precision(precision: np.ndarray) -> tuple[float, float]:
    """(AP_R11, AP_R40) in percent from a filtered 41-sample precision curve."""
    precision = np.asarray(precision, dtype=np.float64)
    # Left-to-right sums like the reference implementations (numpy's pairwise sum can differ in the last bit).
    s11 = 0.0
    for v in precision[0::4]:
        s11 += float(v)
    s40 = 0.0
    for v in precision[1:]:
        s40 += float(v)
    return s11 / 11 * 100, s40 / 40 * 100


# ----------------------------------------------------------------------------------------------
# packing the frames
@dataclass(frozen=True)
class _Packed:
    gt_off: np.ndarray
    det_off: np.ndarray
    pair_off: np.ndarray
    gt_names: np.ndarray  # object names (str)
    det_names: np.ndarray
    gt_trunc: np.ndarray
    gt_occ: np.ndarray
    gt_height: np.ndarray  # double, y2 - y1
    det_height: np.ndarray  # int32(|y1 - y2|), the devkit's truncation to int
    gt_alpha: np.ndarray
    det_alpha: np.ndarray
    det_score: np.ndarray
    det_bbox: np.ndarray
    det_box: np.ndarray
    is_dc: np.ndarray


def _concat(parts: list[np.ndarray], shape: tuple[int, ...], dtype=np.float64) -> np.ndarray:
    if not parts:
        return np.zeros((0, *shape), dtype=dtype)
    return np.ascontiguousarray(np.concatenate([np.asarray(p, dtype=dtype).reshape(-1, *shape) for p in parts]))


def _pack(gt: Sequence[Labels], pred: Sequence[Labels]) -> tuple[_Packed, np.ndarray, np.ndarray]:
    n_gt = np.array([len(g) for g in gt], dtype=np.int64)
    n_det = np.array([len(p) for p in pred], dtype=np.int64)
    gt_off = np.concatenate([[0], np.cumsum(n_gt)]).astype(np.int64)
    det_off = np.concatenate([[0], np.cumsum(n_det)]).astype(np.int64)
    pair_off = np.concatenate([[0], np.cumsum(n_gt * n_det)]).astype(np.int64)
    gt_bbox = _concat([g.bbox for g in gt], (4,))
    det_bbox = _concat([p.bbox for p in pred], (4,))
    gt_box = camera_boxes(_concat([g.location for g in gt], (3,)), _concat([g.dimensions for g in gt], (3,)),
                          _concat([g.rotation_y for g in gt], ()))
    det_box = camera_boxes(_concat([p.location for p in pred], (3,)),
                           _concat([p.dimensions for p in pred], (3,)), _concat([p.rotation_y for p in pred], ()))
    gt_names = np.array([n for g in gt for n in g.names], dtype=object)
    det_names = np.array([n for p in pred for n in p.names], dtype=object)
    is_dc = np.ascontiguousarray(gt_names == DONTCARE, dtype=np.bool_) if len(gt_names) else np.zeros(0, np.bool_)
    packed = _Packed(
        gt_off=gt_off, det_off=det_off, pair_off=pair_off, gt_names=gt_names, det_names=det_names,
        gt_trunc=_concat([g.truncated for g in gt], ()), gt_occ=_concat([g.occluded for g in gt], (), np.int64),
        gt_height=gt_bbox[:, 3] - gt_bbox[:, 1],
        det_height=np.trunc(np.abs(det_bbox[:, 1] - det_bbox[:, 3])).astype(np.int64),
        gt_alpha=_concat([g.alpha for g in gt], ()), det_alpha=_concat([p.alpha for p in pred], ()),
        det_score=_concat([p.score for p in pred], ()), det_bbox=det_bbox, det_box=det_box, is_dc=is_dc,
    )
    iou, ioa = frame_overlaps(det_off, gt_off, pair_off, det_bbox, gt_bbox, det_box, gt_box, is_dc)
    return packed, iou, ioa


def clean_data(packed: _Packed, cls: str, difficulty: int) -> tuple[np.ndarray, np.ndarray, int]:
    """cleanData for all frames at once: ignored_gt, ignored_det (int8: 0 / 1 / -1) and the valid GT count."""
    valid = packed.gt_names == cls
    neighbour = packed.gt_names == NEIGHBOUR_CLASS.get(cls, "\0")
    # The devkit_object release ignores ground truth with height <= MIN_HEIGHT (so exactly 40 px is not easy).
    too_hard = ((packed.gt_occ > MAX_OCCLUSION[difficulty]) | (packed.gt_trunc > MAX_TRUNCATION[difficulty])
                | (packed.gt_height <= MIN_HEIGHT[difficulty]))
    ig_gt = np.full(len(packed.gt_names), -1, dtype=np.int8)
    ig_gt[neighbour | (valid & too_hard)] = 1
    ig_gt[valid & ~too_hard] = 0
    # Detections: too small -> ignored whatever the class (the devkit tests the height first).
    ig_det = np.where(packed.det_names == cls, 0, -1).astype(np.int8)
    ig_det[packed.det_height < MIN_HEIGHT[difficulty]] = 1
    return ig_gt, ig_det, int(np.count_nonzero(ig_gt == 0))


def _class_evaluated(packed: _Packed, cls: str) -> tuple[bool, bool, bool]:
    """The devkit evaluates a class per metric only if some detection of it has a usable box."""
    sel = packed.det_names == cls
    if not np.any(sel):
        return False, False, False
    bbox = packed.det_bbox[sel]
    box = packed.det_box[sel]  # x, y, z, h, w, l, ry
    image = bool(np.any(bbox[:, 0] >= 0))
    ground_ok = (box[:, 0] != MISSING_COORD) & (box[:, 2] != MISSING_COORD) & (box[:, 4] > 0) & (box[:, 5] > 0)
    ground = bool(np.any(ground_ok))
    three_d = bool(np.any(ground_ok & (box[:, 1] != MISSING_COORD) & (box[:, 3] > 0)))
    return image, ground, three_d


# ----------------------------------------------------------------------------------------------
def evaluate(gt: Sequence[Labels], pred: Sequence[Labels], classes: Sequence[str] = CLASSES,
             overlap_sets: Sequence[str] = ("strict",), frame_ids: Sequence[str] = (),
             missing_predictions: Sequence[str] = ()) -> EvalResult:
    """KITTI AP of predictions (with scores) against ground truth, frame by frame in the same order.

    classes: subset of CLASSES. overlap_sets: names in OVERLAP_SETS ("strict" = the devkit's 0.7/0.5/0.5,
    "loose" = bev/3d at 0.5/0.25/0.25). frame_ids / missing_predictions are carried into the result for
    reports only.
    """
    if len(gt) != len(pred):
        raise ValueError(f"{len(gt)} ground-truth frames but {len(pred)} prediction frames")
    classes = tuple(classes)
    overlap_sets = tuple(overlap_sets)
    for cls in classes:
        if cls not in CLASSES:
            raise ValueError(f"unknown class {cls!r}; the devkit evaluates {', '.join(CLASSES)}")
    for name in overlap_sets:
        if name not in OVERLAP_SETS:
            raise ValueError(f"unknown overlap set {name!r}; known: {', '.join(OVERLAP_SETS)}")
    if not classes or not overlap_sets:
        raise ValueError("need at least one class and one overlap set")
    for k, p in enumerate(pred):
        if p.score is None:
            raise ValueError(f"prediction frame {k} has no scores (16-field label lines expected)")

    packed, iou, ioa = _pack(gt, pred)
    compute_aos = bool(len(packed.det_alpha)) and not bool(np.any(packed.det_alpha == INVALID_ALPHA))

    n_c, n_s = len(classes), len(overlap_sets)
    precision = np.full((n_c, n_s, 4, 3, N_SAMPLE_PTS), np.nan)
    recall = np.full((n_c, n_s, 4, 3, N_SAMPLE_PTS), np.nan)
    ap_r11 = np.full((n_c, n_s, 4, 3), np.nan)
    ap_r40 = np.full((n_c, n_s, 4, 3), np.nan)
    evaluated = np.zeros((n_c, 4), dtype=bool)
    n_gt_table = np.zeros((n_c, 3), dtype=np.int64)
    n_thresholds = np.zeros((n_c, n_s, 3, 3), dtype=np.int64)
    min_overlaps = np.array([[[OVERLAP_SETS[s][c][m] for c in classes] for m in range(3)] for s in overlap_sets])

    for ci, cls in enumerate(classes):
        metric_on = _class_evaluated(packed, cls)
        evaluated[ci, :3] = metric_on
        evaluated[ci, 3] = metric_on[0] and compute_aos
        for d in range(3):
            ig_gt, ig_det, n_valid = clean_data(packed, cls, d)
            n_gt_table[ci, d] = n_valid
            cache: dict[tuple[int, float], tuple] = {}
            for si, set_name in enumerate(overlap_sets):
                for m in range(3):
                    if not metric_on[m]:
                        continue
                    aos_here = m == 0 and compute_aos
                    key = (m, min_overlaps[si, m, ci])
                    if key not in cache:
                        cache[key] = _eval_curve(packed.gt_off, packed.det_off, packed.pair_off, ig_gt, ig_det,
                                                 packed.is_dc, packed.det_score, packed.gt_alpha, packed.det_alpha,
                                                 iou[m], ioa[m], float(key[1]), n_valid, aos_here)
                    prec, aos, rec, n_t = cache[key]
                    n_thresholds[ci, si, m, d] = n_t
                    filtered = _max_to_the_right(prec, n_t)
                    precision[ci, si, m, d] = filtered
                    recall[ci, si, m, d] = rec
                    ap_r11[ci, si, m, d], ap_r40[ci, si, m, d] = ap_from_precision(filtered)
                    if aos_here:
                        filtered_aos = _max_to_the_right(aos, n_t)
                        precision[ci, si, 3, d] = filtered_aos
                        recall[ci, si, 3, d] = rec
                        ap_r11[ci, si, 3, d], ap_r40[ci, si, 3, d] = ap_from_precision(filtered_aos)

    counts = {cls: int(np.count_nonzero(packed.det_names == cls)) for cls in classes}
    return EvalResult(
        classes=classes, overlap_sets=overlap_sets, min_overlaps=min_overlaps, precision=precision,
        recall=recall, ap_r11=ap_r11, ap_r40=ap_r40, evaluated=evaluated, n_gt=n_gt_table,
        n_thresholds=n_thresholds, compute_aos=compute_aos, n_frames=len(gt), frame_ids=tuple(frame_ids),
        missing_predictions=tuple(missing_predictions), n_detections=counts,
    )


# ----------------------------------------------------------------------------------------------
# files
@dataclass(frozen=True)
class Frames:
    """Ground truth and predictions of a list of frames read from label directories."""

    ids: tuple[str, ...]
    gt: list[Labels]
    pred: list[Labels]
    missing_predictions: tuple[str, ...]


MAX_LISTED = 20  # frame ids shown in messages and the table; the JSON has all


def list_ids(ids: Sequence[str]) -> str:
    """'a, b, c' for the first MAX_LISTED ids, then ', ... N more'."""
    more = len(ids) - MAX_LISTED
    return ", ".join(ids[:MAX_LISTED]) + (f", ... {more} more" if more > 0 else "")


def missing_message(missing: Sequence[str], n_frames: int) -> str:
    """'no prediction file for 2 of 13 frames: 000003, 000007'."""
    return f"no prediction file for {len(missing)} of {n_frames} frames: {list_ids(missing)}"


def load_frames(gt_dir: str | Path, pred_dir: str | Path, ids_file: str | Path | None = None,
                allow_missing: bool = False) -> Frames:
    """Read GT (15 fields) and prediction (16 fields) label files.

    Frames: the ids in ids_file (ImageSets format), else every *.txt in gt_dir. A missing GT file is an
    error. So is a missing prediction file, as in the devkit, unless allow_missing: then it is a frame
    without detections, listed in missing_predictions. No prediction file at all is always an error (an
    empty or wrong directory, not a detector that found nothing).
    """
    gt_dir, pred_dir = Path(gt_dir), Path(pred_dir)
    if not gt_dir.is_dir():
        raise InputError(gt_dir, "ground-truth label directory not found")
    if not pred_dir.is_dir():
        raise InputError(pred_dir, "prediction directory not found")
    if ids_file is not None:
        ids = read_image_set(ids_file)
    else:
        ids = sorted(p.stem for p in gt_dir.glob("*.txt"))
    if not ids:
        raise InputError(ids_file if ids_file is not None else gt_dir, "no frames to evaluate")
    gt = [read_label(gt_dir / f"{fid}.txt", with_score=False) for fid in ids]
    present = [(pred_dir / f"{fid}.txt").is_file() for fid in ids]
    if not any(present):
        n_txt = sum(1 for _ in pred_dir.glob("*.txt"))
        raise InputError(pred_dir, f"no prediction file for any of the {len(ids)} frames (looked for "
                                   f"{ids[0]}.txt, ...); the directory holds {n_txt} *.txt files")
    missing = tuple(fid for fid, ok in zip(ids, present) if not ok)
    if missing and not allow_missing:
        raise InputError(pred_dir, f"{missing_message(missing, len(ids))} (--allow-missing evaluates them as "
                                   "frames without detections)")
    pred = [read_label(pred_dir / f"{fid}.txt", with_score=True) if ok else Labels.empty(with_score=True)
            for fid, ok in zip(ids, present)]
    return Frames(tuple(ids), gt, pred, missing)
