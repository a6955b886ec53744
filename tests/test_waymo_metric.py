"""The Waymo detection metric: difficulty rule, IoU, assignment, hand-worked AP / APH, levels, range buckets,
a brute-force reference on random scenes, and `btc-eval --dataset waymo` on a tiny gtdb built here."""

from __future__ import annotations

import itertools
import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
from click.testing import CliRunner

from btc_model.evaluation.waymo import (IOU_THRESHOLDS, RANGES, SCORE_CUTOFFS, GroundTruthFrame, PredictionFrame,
                                        average_precision, evaluate_waymo, pr_points)
from btc_model.evaluation.waymo_match import (WEIGHT_SCALE, heading_accuracy, max_weight_assignment, pairwise_iou,
                                              to_devkit_boxes)
from btc_prep.gtdb import GTDB_SCHEMA
from btc_prep.parquet_io import with_metadata, write_table
from btc_prep.waymo.difficulty import detection_level, evaluated
from cli.eval import main as eval_cli


def _iou(a, b) -> np.ndarray:
    return pairwise_iou(to_devkit_boxes(np.asarray(a, float)), to_devkit_boxes(np.asarray(b, float)))


def _gt(fid, boxes, names=None, levels=None, points=None) -> GroundTruthFrame:
    boxes = np.asarray(boxes, float).reshape(-1, 7)
    n = len(boxes)
    return GroundTruthFrame(fid, boxes, tuple(names or ["Vehicle"] * n),
                            np.asarray(levels if levels is not None else [1] * n, np.int8),
                            np.asarray(points if points is not None else [100] * n, np.int64))


def _pred(fid, boxes, scores, names=None) -> PredictionFrame:
    boxes = np.asarray(boxes, float).reshape(-1, 7)
    return PredictionFrame(fid, boxes, tuple(names or ["Vehicle"] * len(boxes)), np.asarray(scores, float))


CAR = [10.0, 2.0, 1.0, 4.5, 2.0, 1.6, 0.4]


# ------------------------------------------------------------------------------------------ difficulty
def test_detection_level_follows_the_official_tool():
    stated = np.array([0, 0, 0, 0, 1, 1, 2, 2], np.int8)
    points = np.array([0, 1, 5, 6, 3, 0, 100, 6])
    # not stated: <= 5 points is LEVEL_2; a stated level stays whatever the point count
    np.testing.assert_array_equal(detection_level(stated, points), [2, 2, 2, 1, 1, 1, 2, 2])
    assert detection_level(stated, points).dtype == np.int8
    np.testing.assert_array_equal(evaluated(points), [False, True, True, True, True, False, True, True])
    with pytest.raises(ValueError, match="outside"):
        detection_level(np.array([3]), np.array([10]))
    with pytest.raises(ValueError, match="differ"):
        detection_level(np.array([0, 1]), np.array([10]))


# ------------------------------------------------------------------------------------------------- IoU
def _grid_iou(a, b, n=400) -> float:
    """Dense midpoint sampling of the union's bounding box: independent of the polygon clipping."""
    def inside(p, box):
        x, y, z, length, w, h, yaw = box
        c, s = math.cos(yaw), math.sin(yaw)
        u = (p[:, 0] - x) * c + (p[:, 1] - y) * s
        v = -(p[:, 0] - x) * s + (p[:, 1] - y) * c
        return (abs(u) <= length / 2) & (abs(v) <= w / 2)
    r = max(math.hypot(a[3], a[4]), math.hypot(b[3], b[4]))
    lo, hi = min(a[0], b[0]) - r, max(a[0], b[0]) + r
    lo_y, hi_y = min(a[1], b[1]) - r, max(a[1], b[1]) + r
    xs = lo + (np.arange(n) + 0.5) * (hi - lo) / n
    ys = lo_y + (np.arange(n) + 0.5) * (hi_y - lo_y) / n
    pts = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    cell = (hi - lo) * (hi_y - lo_y) / n / n
    bev = (inside(pts, a) & inside(pts, b)).sum() * cell
    dz = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
    inter = bev * dz
    return inter / (a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter)


def test_iou_hand_values_and_heading_convention():
    box = np.array([0.0, 0.0, 0.0, 4.0, 2.0, 2.0, 0.0])
    assert _iou([box], [box])[0, 0] == pytest.approx(1.0, abs=1e-12)
    turned = box.copy()
    turned[6] = math.pi / 2  # 2 x 2 square shared: 4 / (8 + 8 - 4)
    assert _iou([box], [turned])[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    # length along the heading: l=4, w=2 at 90 degrees is l=2, w=4 at 0
    swapped = np.array([0.0, 0.0, 0.0, 2.0, 4.0, 2.0, 0.0])
    assert _iou([turned], [swapped])[0, 0] == pytest.approx(1.0, abs=1e-12)
    up = box.copy()
    up[2] = 1.0  # half the height shared: 8 / (16 + 16 - 8)
    assert _iou([box], [up])[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    ahead = box.copy()
    ahead[0] = 2.0  # half the length shared along +x
    assert _iou([box], [ahead])[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    tiny = box.copy()
    tiny[5] = 0.01  # metrics/iou.cc: a dimension <= 0.01 overlaps nothing
    assert _iou([box], [tiny])[0, 0] == 0.0
    touching = box.copy()
    touching[2] = 2.0
    assert _iou([box], [touching])[0, 0] == 0.0


def test_iou_matches_dense_sampling_on_random_rotated_boxes():
    rng = np.random.default_rng(7)
    for _ in range(12):
        a = np.array([*rng.uniform(-2, 2, 2), rng.uniform(-0.5, 0.5), *rng.uniform(1, 5, 2), rng.uniform(1, 2),
                      rng.uniform(-math.pi, math.pi)])
        b = a + np.concatenate([rng.normal(0, 0.6, 3), rng.normal(0, 0.3, 3), rng.normal(0, 0.8, 1)])
        b[3:6] = np.abs(b[3:6])
        assert _iou([a], [b])[0, 0] == pytest.approx(_grid_iou(a, b), abs=6e-3)


def test_heading_accuracy_wraps():
    assert heading_accuracy(0.3, 0.3) == 1.0
    assert heading_accuracy(0.0, math.pi) == 0.0
    assert heading_accuracy(3.0, -3.0) == pytest.approx(1 - (2 * math.pi - 6.0) / math.pi)
    assert heading_accuracy(0.1 + 4 * math.pi, 0.1) == pytest.approx(1.0)
    assert heading_accuracy(math.pi / 2, 0.0) == pytest.approx(0.5)


# ------------------------------------------------------------------------------------------ assignment
def _best_total(weight: np.ndarray) -> int:
    rows, cols = weight.shape
    best = 0
    for perm in itertools.permutations(range(max(rows, cols)), rows):
        best = max(best, sum(int(weight[i, j]) for i, j in enumerate(perm) if j < cols))
    return best


def test_assignment_is_optimal_against_exhaustive_search():
    rng = np.random.default_rng(0)
    for _ in range(300):
        r, c = rng.integers(0, 6), rng.integers(0, 6)
        w = rng.integers(0, 10, (r, c)) * (rng.random((r, c)) < 0.6)
        match = max_weight_assignment(w.astype(np.int64))
        cols = [j for j in match if j >= 0]
        assert len(cols) == len(set(cols))
        assert all(w[i, j] > 0 for i, j in enumerate(match) if j >= 0)
        assert sum(int(w[i, j]) for i, j in enumerate(match) if j >= 0) == _best_total(w)


def test_assignment_prefers_total_iou_over_a_greedy_pick():
    # the best single pair (9) would leave the other prediction unmatched: 5 + 6 > 9
    w = np.array([[9, 5], [6, 0]], np.int64)
    np.testing.assert_array_equal(max_weight_assignment(w), [1, 0])


# ------------------------------------------------------------------------------------------ hand cases
def test_perfect_predictions_give_one():
    gt = [_gt("f0", [CAR, [30.0, -5.0, 1.0, 0.9, 0.8, 1.7, 2.0]], names=["Vehicle", "Pedestrian"])]
    pred = [_pred("f0", gt[0].boxes, [0.8, 0.7], names=["Vehicle", "Pedestrian"])]
    rep = evaluate_waymo(gt, pred)
    for cls in ("Vehicle", "Pedestrian"):
        for level in (1, 2):
            c = rep.curves[(cls, "all", level)]
            assert (c.ap, c.aph) == (pytest.approx(1.0, abs=1e-6), pytest.approx(1.0, abs=1e-6))
    assert rep.curves[("Cyclist", "all", 2)].ap == 0.0  # no ground truth: 0, as the official metric says


def test_heading_flipped_by_pi_is_a_tp_with_no_heading_credit():
    flipped = np.array(CAR)
    flipped[6] -= math.pi
    rep = evaluate_waymo([_gt("f0", [CAR])], [_pred("f0", [flipped], [0.9])])
    c = rep.curves[("Vehicle", "all", 1)]
    assert c.ap == pytest.approx(1.0, abs=1e-6) and c.aph == pytest.approx(0.0, abs=1e-6)
    assert c.tp[0] == 1 and c.fp[0] == 0


def test_two_ground_truths_three_predictions_by_hand():
    # GT A and B (LEVEL_1). p1 (0.905) on A with the right heading; p2 (0.805) far from everything; p3 (0.605)
    # on B turned by pi/2 (heading accuracy 0.5).
    #   cutoff <= 0.60: p1 p2 p3  TP 2 FP 1 FN 0  P 2/3  R 1    P_ha (1 + 0.5) / 3 = 0.5
    #   0.61 .. 0.80:   p1 p2     TP 1 FP 1 FN 1  P 1/2  R 1/2  P_ha 1/2
    #   0.81 .. 0.90:   p1        TP 1 FP 0 FN 1  P 1    R 1/2  P_ha 1
    #   >= 0.91:        none      R 0 -> P 1
    # Best precision per recall: {0: 1, 1/2: 1, 1: 2/3}. From recall 1 down: (2/3, 1), filler points of 2/3 at
    # 0.95 ... 0.55, (1, 1/2), fillers of 1 down to 0.05, (1, 0).
    # AP = 0.45 * 2/3 + 0.05 * (2/3 + 1) / 2 + 0.5 * 1 = 0.841667; APH (1/2 at recall 1) = 0.225 + 0.0375 + 0.5.
    a = np.array(CAR)
    b = np.array([25.0, -6.0, 1.0, 4.0, 1.9, 1.5, -1.0])
    far = np.array([60.0, 40.0, 1.0, 4.0, 1.9, 1.5, 0.0])
    b_turned = b.copy()
    b_turned[3], b_turned[4], b_turned[6] = b[4], b[3], b[6] + math.pi / 2  # the same rectangle, heading +90
    assert _iou([b], [b_turned])[0, 0] == pytest.approx(1.0, abs=1e-9)
    rep = evaluate_waymo([_gt("f0", [a, b])], [_pred("f0", [a, far, b_turned], [0.905, 0.805, 0.605])])
    c = rep.curves[("Vehicle", "all", 1)]
    cut = SCORE_CUTOFFS
    for lo, hi, tp, fp, fn in ((0.0, 0.605, 2, 1, 0), (0.61, 0.805, 1, 1, 1), (0.81, 0.905, 1, 0, 1),
                               (0.91, 1.01, 0, 0, 2)):
        sel = (cut >= lo) & (cut < hi)
        assert (c.tp[sel] == tp).all() and (c.fp[sel] == fp).all() and (c.fn[sel] == fn).all(), (lo, hi)
    assert c.ap == pytest.approx(0.45 * 2 / 3 + 0.05 * (2 / 3 + 1) / 2 + 0.5, abs=1e-6)
    assert c.aph == pytest.approx(0.225 + 0.0375 + 0.5, abs=1e-6)


def test_average_precision_interpolation_rules():
    # one point (P 0.5, R 0.8): the fake (1, 0) point takes precision 0.5, so AP = 0.8 * 0.5 (not 0.4125)
    assert average_precision([0.5], [0.8]) == pytest.approx(0.4, abs=1e-6)
    # two points far apart in recall: fillers carry the higher recall's precision 0.5 down to 0.25, then a
    # trapezoid to (1, 0.2): 0.75 * 0.5 + 0.05 * 0.75 + 0.2 (plain trapezoids would give 0.8)
    assert average_precision([1.0, 0.5], [0.2, 1.0]) == pytest.approx(0.6125, abs=1e-6)
    # precision is made monotone from high recall down: a dip at lower recall is lifted
    assert average_precision([0.2, 1.0], [0.5, 1.0]) == pytest.approx(1.0, abs=1e-6)
    assert average_precision([], []) == 0.0
    # the expectations of the official metrics_utils_test.cc ComputeMeanAveragePrecision
    assert average_precision([0.1], [0.2]) == pytest.approx(0.2 * 0.1, abs=1e-6)
    two = 0.05 * 0.8 + 0.1 * 0.2 + (0.1 - 0.05) * 0.5 * 0.05
    assert average_precision([0.1, 0.05], [0.2, 1.0]) == pytest.approx(two, abs=1e-6)
    assert average_precision([0.1, 0.05], [0.2, 1.0], 1.0) == pytest.approx(0.2 * 0.1 + 0.5 * 0.15 * 0.8, abs=1e-6)
    assert average_precision([0.1, 0.0, 0.05], [0.2, 0.4, 1.0]) == pytest.approx(two, abs=1e-6)
    p, r, _ = pr_points(np.array([0, 3]), np.array([0, 1]), np.array([4, 1]), np.array([0.0, 2.0]))
    np.testing.assert_allclose(p, [1.0, 0.75])  # recall 0 -> precision 1
    np.testing.assert_allclose(r, [0.0, 0.75])


def test_level_membership():
    # A LEVEL_1 matched; B LEVEL_2 missed; C stated LEVEL_1 but 0 points (not evaluated: its prediction is a FP);
    # D LEVEL_2 matched: its TP counts at LEVEL_1 too (TPs do not depend on the level, only FNs do).
    boxes = np.array([CAR, [20.0, 0, 1, 4, 2, 1.5, 0], [30.0, 5, 1, 4, 2, 1.5, 0], [40.0, -5, 1, 4, 2, 1.5, 0]])
    gt = [_gt("f0", boxes, levels=[1, 2, 1, 2], points=[50, 3, 0, 4])]
    pred = [_pred("f0", boxes[[0, 2, 3]], [0.9, 0.7, 0.8])]
    rep = evaluate_waymo(gt, pred)
    l1, l2 = rep.curves[("Vehicle", "all", 1)], rep.curves[("Vehicle", "all", 2)]
    assert (l1.n_gt, l2.n_gt) == (1, 3)
    assert (l1.tp[0], l1.fp[0], l1.fn[0]) == (2, 1, 0)
    assert (l2.tp[0], l2.fp[0], l2.fn[0]) == (2, 1, 1)
    assert l1.recall[0] == pytest.approx(1.0) and l2.recall[0] == pytest.approx(2 / 3)


def test_range_buckets_use_each_box_own_3d_centre_distance():
    near = np.array([29.0, 0.0, 8.0, 4.5, 2.0, 1.6, 0.0])  # 29 m on the ground, |centre| 30.08 m: 30-50 m
    assert 30 <= np.linalg.norm(near[:3]) < 50
    edge_gt = np.array([0.0, 29.95, 0.0, 4.5, 2.0, 1.6, 0.0])
    edge_pred = edge_gt.copy()
    edge_pred[1] = 30.05  # IoU 0.96, but on the other side of 30 m
    far = np.array([70.0, 0.0, 0.0, 4.5, 2.0, 1.6, 0.0])
    gt = [_gt("a", [near, far]), _gt("b", [edge_gt])]
    pred = [_pred("a", [near, far], [0.9, 0.9]), _pred("b", [edge_pred], [0.9])]
    rep = evaluate_waymo(gt, pred)
    assert rep.curves[("Vehicle", "all", 1)].ap == pytest.approx(1.0, abs=1e-6)
    mid, close, big = (rep.curves[("Vehicle", r, 1)] for r in ("30-50m", "0-30m", "50m+"))
    # 30-50 m: `near` matched, `edge_pred` a FP; 0-30 m: `edge_gt` missed with nothing to match; 50 m+: `far`
    assert (mid.n_gt, mid.tp[0], mid.fp[0], mid.fn[0]) == (1, 1, 1, 0)
    assert (close.n_gt, close.tp[0], close.fp[0], close.fn[0]) == (1, 0, 0, 1) and close.ap == 0.0
    assert (big.n_gt, big.tp[0], big.ap) == (1, 1, pytest.approx(1.0, abs=1e-6))
    assert set(RANGES) == {"0-30m", "30-50m", "50m+"}


def test_report_format_and_json():
    rep = evaluate_waymo([_gt("f0", [CAR])], [_pred("f0", [CAR], [0.5])], classes=("Vehicle",))
    text = rep.format()
    assert "Vehicle    LEVEL_1" in text and "100.00" in text and "Pedestrian" not in text.split("IoU")[1][20:]
    doc = json.loads(json.dumps(rep.to_json_dict()))
    assert doc["classes"]["Vehicle"]["all"]["LEVEL_2"]["ap"] == pytest.approx(1.0, abs=1e-6)
    assert len(doc["protocol"]["score_cutoffs"]) == 101 and doc["protocol"]["ranges_m"]["50m+"] == [50.0, None]


# --------------------------------------------------------------------------- brute-force reference
def _injections(n_rows: int, n_cols: int, used: frozenset = frozenset()):
    """Every assignment of rows to distinct columns or to None."""
    if n_rows == 0:
        yield ()
        return
    for rest in _injections(n_rows - 1, n_cols, used):
        yield (None, *rest)
    for j in range(n_cols):
        if j not in used:
            for rest in _injections(n_rows - 1, n_cols, used | {j}):
                yield (j, *rest)


def _reference_counts(gt, pred, cls, lo, hi):
    """Plain loops: per cutoff and frame, keep predictions with score >= cutoff, try every one-to-one
    assignment, keep the one of largest total quantised IoU, count."""
    thr = np.float32(IOU_THRESHOLDS[cls])
    n = len(SCORE_CUTOFFS)
    tp, fp, fn1, fn2 = (np.zeros(n, np.int64) for _ in range(4))
    ha = np.zeros(n)
    for g, p in zip(gt, pred):
        gk = [i for i, name in enumerate(g.names) if name == cls and g.num_lidar_points[i] > 0
              and lo <= np.linalg.norm(g.boxes[i, :3]) < hi]
        pk = [j for j, name in enumerate(p.names) if name == cls and lo <= np.linalg.norm(p.boxes[j, :3]) < hi]
        iou = _iou(p.boxes[pk], g.boxes[gk]) if pk and gk else np.zeros((len(pk), len(gk)))
        cache: dict = {}
        for c, cutoff in enumerate(SCORE_CUTOFFS):
            keep = tuple(a for a, j in enumerate(pk) if np.float32(p.scores[j]) >= cutoff)
            if keep not in cache:
                best, best_pairs = -1, []
                for perm in _injections(len(keep), len(gk)):
                    pairs = [(a, b) for a, b in zip(keep, perm) if b is not None and np.float32(iou[a, b]) >= thr]
                    total = sum(math.floor(float(np.float32(np.float32(iou[a, b]) * np.float32(WEIGHT_SCALE)))
                                           + 0.5) for a, b in pairs)
                    if total > best:
                        best, best_pairs = total, pairs
                cache[keep] = best_pairs
            pairs = cache[keep]
            matched = {b for _, b in pairs}
            tp[c] += len(pairs)
            fp[c] += len(keep) - len(pairs)
            fn2[c] += len(gk) - len(matched)
            fn1[c] += sum(1 for b in range(len(gk)) if b not in matched and g.levels[gk[b]] == 1)
            ha[c] += sum(heading_accuracy(p.boxes[pk[a], 6], g.boxes[gk[b], 6]) for a, b in pairs)
    return tp, fp, fn1, fn2, ha


def _random_scene(rng, n_frames):
    gt, pred = [], []
    for f in range(n_frames):
        n_g = int(rng.integers(0, 4))
        names = [str(rng.choice(["Vehicle", "Pedestrian"])) for _ in range(n_g)]
        centres = rng.uniform(-60, 60, (n_g, 2))
        boxes = [[*c, rng.uniform(0, 2), *((rng.uniform(3.5, 5), rng.uniform(1.6, 2.2), rng.uniform(1.4, 2))
                  if nm == "Vehicle" else (rng.uniform(0.5, 1), rng.uniform(0.5, 1), rng.uniform(1.5, 1.9))),
                  rng.uniform(-math.pi, math.pi)] for c, nm in zip(centres, names)]
        boxes = np.array(boxes).reshape(-1, 7)
        gt.append(_gt(f"f{f}", boxes, names, levels=rng.integers(1, 3, n_g), points=rng.integers(0, 4, n_g)))
        p_boxes, p_names = [], []
        for k in range(n_g):  # 0-3 noisy copies of each ground truth (several close to the same box)
            for _ in range(int(rng.integers(0, 4))):
                b = boxes[k].copy()
                b[:2] += rng.normal(0, 0.12 * b[4], 2)
                b[3:6] *= rng.uniform(0.9, 1.1, 3)
                b[6] += rng.choice([0.0, math.pi]) + rng.normal(0, 0.2)
                p_boxes.append(b)
                p_names.append(names[k] if rng.random() < 0.9 else "Cyclist")
        for _ in range(int(rng.integers(0, 2))):  # clutter
            p_boxes.append([*rng.uniform(-60, 60, 2), 1.0, 4.0, 2.0, 1.5, 0.0])
            p_names.append("Vehicle")
        # scores on a coarse grid, so some tie with each other and with the cutoffs
        scores = np.round(rng.uniform(0, 1, len(p_boxes)), 2)
        pred.append(_pred(f"f{f}", np.array(p_boxes).reshape(-1, 7), scores, p_names))
    return gt, pred


def test_random_scenes_match_brute_force_reference():
    rng = np.random.default_rng(11)
    gt, pred = _random_scene(rng, 40)
    rep = evaluate_waymo(gt, pred)
    total_tp = 0
    for cls in ("Vehicle", "Pedestrian", "Cyclist"):
        for rng_name, (lo, hi) in {"all": (0.0, math.inf), **RANGES}.items():
            tp, fp, fn1, fn2, ha = _reference_counts(gt, pred, cls, lo, hi)
            for level, fn in ((1, fn1), (2, fn2)):
                c = rep.curves[(cls, rng_name, level)]
                np.testing.assert_array_equal(c.tp, tp, err_msg=f"{cls} {rng_name}")
                np.testing.assert_array_equal(c.fp, fp, err_msg=f"{cls} {rng_name}")
                np.testing.assert_array_equal(c.fn, fn, err_msg=f"{cls} {rng_name} L{level}")
                precision, recall, precision_ha = pr_points(tp, fp, fn, ha)
                assert c.ap == pytest.approx(average_precision(precision, recall), abs=1e-7)
                assert c.aph == pytest.approx(average_precision(precision_ha, recall), abs=1e-6)
            total_tp += tp[0]
    assert total_tp > 20  # the scenes exercised real matches


# --------------------------------------------------------------------------------------------------- CLI
ORIGIN = np.array([1.43, 0.0, 2.18])  # a TOP lidar origin in the vehicle frame


def write_waymo_gtdb(out: Path, split: str, frames: dict[str, list[tuple[str, list[float], int, int]]],
                     fingerprint: str = "f" * 64) -> None:
    """A gtdb pair in the documented Waymo layout: frames (frame_id, sensor_x/y/z) and objects (class, sensor-
    frame box_*, difficulty = detection_level, num_lidar_points_in_box, stated_difficulty). frames maps a frame
    id to (class, vehicle-frame box, stated difficulty, num points) tuples."""
    out.mkdir(parents=True, exist_ok=True)
    meta = dict(schema=GTDB_SCHEMA, split=split, data_root="/nowhere", fingerprint=fingerprint, dataset="waymo")
    ids = sorted(frames)
    frame_cols = {"frame_id": pa.array(ids, pa.string())}
    for k, axis in enumerate("xyz"):
        frame_cols[f"sensor_{axis}"] = pa.array([float(ORIGIN[k])] * len(ids), pa.float64())
    rows = [(fid, i, *obj) for fid in ids for i, obj in enumerate(frames[fid])]
    boxes = np.array([r[3] for r in rows], float).reshape(-1, 7)
    boxes[:, :3] -= ORIGIN
    stated = np.array([r[4] for r in rows], np.int8)
    points = np.array([r[5] for r in rows], np.int32)
    obj_cols = {"frame_id": pa.array([r[0] for r in rows], pa.string()),
                "object_index": pa.array([r[1] for r in rows], pa.int32()),
                "class": pa.array([r[2] for r in rows], pa.string())}
    for k, name in enumerate(("box_x", "box_y", "box_z", "box_l", "box_w", "box_h", "box_yaw")):
        obj_cols[name] = pa.array(boxes[:, k], pa.float64())
    obj_cols["difficulty"] = pa.array(detection_level(stated, points), pa.int8())
    obj_cols["num_lidar_points_in_box"] = pa.array(points, pa.int32())
    obj_cols["stated_difficulty"] = pa.array(stated, pa.int8())
    write_table(with_metadata(pa.table(frame_cols), {**meta, "table": "frames"}), out / f"frames_{split}.parquet")
    write_table(with_metadata(pa.table(obj_cols), {**meta, "table": "objects"}), out / f"objects_{split}.parquet")


def write_detections(path: Path, rows: list[tuple[str, str, float, list[float]]], frame_ids: list[str],
                     drop: str | None = None) -> None:
    cols: dict[str, list] = {"frame_id": [r[0] for r in rows], "class": [r[1] for r in rows],
                             "score": [r[2] for r in rows]}
    for k, name in enumerate(("x", "y", "z", "l", "w", "h", "yaw")):
        cols[name] = [float(r[3][k]) for r in rows]
    table = pa.table({k: pa.array(v, pa.string() if k in ("frame_id", "class") else pa.float64())
                      for k, v in cols.items() if k != drop})
    write_table(with_metadata(table, {"schema": "btcdet.detections/1", "frame_ids": frame_ids}), path)


PED = [15.0, -3.0, 0.9, 0.9, 0.8, 1.8, 1.0]


@pytest.fixture
def waymo_files(tmp_path):
    gtdb = tmp_path / "gtdb"
    write_waymo_gtdb(gtdb, "validation", {"s_1": [("Vehicle", CAR, 0, 120), ("Pedestrian", PED, 0, 4)],
                                          "s_2": [("Vehicle", [40.0, 3.0, 1.0, 4.2, 1.9, 1.5, 2.0], 1, 0)]})
    pred = tmp_path / "det.parquet"
    write_detections(pred, [("s_1", "Vehicle", 0.9, CAR), ("s_1", "Pedestrian", 0.6, PED)], ["s_1", "s_2"])
    return gtdb, pred, tmp_path


def test_cli_waymo_reads_sensor_frame_gt_and_vehicle_frame_predictions(waymo_files):
    gtdb, pred, tmp = waymo_files
    out = tmp / "r.json"
    res = CliRunner().invoke(eval_cli, ["--dataset", "waymo", "--gtdb", str(gtdb), "--pred", str(pred),
                                        "--out-json", str(out)])
    assert res.exit_code == 0, res.output
    assert res.output.startswith("frames: 2\n")
    doc = json.loads(out.read_text())
    # the boxes meet only once the TOP origin is added back to the ground truth (2.18 m up)
    assert doc["classes"]["Vehicle"]["all"]["LEVEL_1"]["ap"] == pytest.approx(1.0, abs=1e-6)
    # the pedestrian has 4 points and no stated level: LEVEL_2 only; s_2's car has no point: not evaluated
    assert doc["classes"]["Pedestrian"]["all"]["LEVEL_1"]["n_gt"] == 0
    assert doc["classes"]["Pedestrian"]["all"]["LEVEL_2"]["ap"] == pytest.approx(1.0, abs=1e-6)
    assert doc["classes"]["Vehicle"]["all"]["LEVEL_2"]["n_gt"] == 1
    res = CliRunner().invoke(eval_cli, ["--dataset", "waymo", "--gtdb", str(gtdb), "--pred", str(pred),
                                        "--classes", "Pedestrian"])
    assert res.exit_code == 0 and "Vehicle" not in res.output.split("IoU")[1]


def _run(args):
    return CliRunner().invoke(eval_cli, ["--dataset", "waymo", *args])


def test_cli_waymo_bad_inputs(waymo_files):
    gtdb, pred, tmp = waymo_files
    base = ["--gtdb", str(gtdb)]
    bad = tmp / "bad.parquet"
    write_detections(bad, [("s_9", "Vehicle", 0.9, CAR)], ["s_1", "s_2", "s_9"])
    res = _run([*base, "--pred", str(bad)])
    assert res.exit_code == 1 and f"error: {bad}: frame s_9 is not in split 'validation'" in res.output
    write_detections(bad, [("s_1", "Vehicle", 0.9, CAR)], ["s_1"])
    res = _run([*base, "--pred", str(bad)])
    assert res.exit_code == 1 and "no entry in frame_ids for 1 of 2 frames of split 'validation': s_2" in res.output
    res = _run([*base, "--pred", str(bad), "--allow-missing"])
    assert res.exit_code == 0 and "warning:" in res.stderr and "frames: 2" in res.stdout
    write_detections(bad, [("s_1", "Truck", 0.9, CAR)], ["s_1", "s_2"])
    res = _run([*base, "--pred", str(bad)])
    assert res.exit_code == 1 and f"{bad}: unknown class 'Truck'" in res.output
    write_detections(bad, [("s_1", "Vehicle", 0.9, CAR)], ["s_1", "s_2"], drop="yaw")
    res = _run([*base, "--pred", str(bad)])
    assert res.exit_code == 1 and f"{bad}: missing column(s) yaw" in res.output
    write_detections(bad, [("s_2", "Vehicle", 0.9, CAR)], ["s_1"])
    res = _run([*base, "--pred", str(bad)])
    assert res.exit_code == 1 and "frame s_2, which metadata frame_ids does not list" in res.output
    res = _run([*base, "--pred", str(pred), "--split", "training"])
    assert res.exit_code == 1 and "frames_training.parquet" in res.output
    res = _run([*base, "--pred", str(pred), "--loose"])
    assert res.exit_code == 2 and "--loose: not an option of --dataset waymo" in res.output
    res = _run([*base, "--pred", str(pred), "--classes", "Car"])
    assert res.exit_code == 2 and "Car: choose from Vehicle, Pedestrian, Cyclist" in res.output
    res = _run(["--pred", str(pred)])
    assert res.exit_code == 2 and "needs --gtdb and --pred" in res.output
    res = _run([*base, "--pred", str(pred), "--config", "kitti_car"])
    assert res.exit_code == 2 and "--config, --out-dir, --device and --workers go with --checkpoint" in res.output
    res = _run([*base, "--pred", str(pred), "--checkpoint", str(pred)])
    assert res.exit_code == 2 and "either --checkpoint or --pred" in res.output
    res = _run([*base, "--pred", str(pred), "--out-json", str(pred)])
    assert res.exit_code == 1 and pred.stat().st_size > 0


def test_cli_waymo_refuses_kitti_gtdb_and_mismatched_pair(waymo_files):
    gtdb, pred, tmp = waymo_files
    objects = gtdb / "objects_validation.parquet"
    other = tmp / "other"
    write_waymo_gtdb(other, "validation", {"s_1": [("Vehicle", CAR, 0, 120)]}, fingerprint="e" * 64)
    (other / "frames_validation.parquet").replace(gtdb / "frames_validation.parquet")
    res = _run(["--gtdb", str(gtdb), "--pred", str(pred)])
    assert res.exit_code == 1 and f"{objects}: comes from another build-gtdb run" in res.output
    kitti = tmp / "kitti"
    write_waymo_gtdb(kitti, "validation", {"s_1": [("Vehicle", CAR, 0, 120)]})
    for table in ("frames", "objects"):
        path = kitti / f"{table}_validation.parquet"
        t = pa.parquet.read_table(path)
        meta = json.loads(t.schema.metadata[b"btcdet"])
        meta.pop("dataset")
        write_table(t.replace_schema_metadata({b"btcdet": json.dumps(meta).encode()}), path)
    res = _run(["--gtdb", str(kitti), "--pred", str(pred)])
    assert res.exit_code == 1 and "is a kitti gtdb table, not a Waymo one" in res.output
