"""KITTI AP protocol: hand-computed tiny cases, difficulty boundaries, perfect predictions, and a literal
per-threshold port of the devkit's eval_class (no caching, plain Python) on random frames."""

from __future__ import annotations

import math

import numpy as np
import pytest

from btc_model.evaluation import evaluate
from btc_model.evaluation.iou import bev_overlap, box3d_overlap, camera_boxes, image_overlap
from btc_prep.kitti import Labels


# ----------------------------------------------------------------------------------------------
# label builders
def _obj(name="Car", x=0.0, z=20.0, top=100.0, height=60.0, left=None, width=80.0, trunc=0.0, occ=0,
         alpha=0.3, ry=0.1, dims=(1.5, 1.6, 3.9), score=None, dx=0.0) -> dict:
    """One object; the 2D box and the 3D box move together with x so different objects never overlap."""
    left = 100.0 + 10.0 * x if left is None else left
    return dict(name=name, trunc=trunc, occ=occ, alpha=alpha, bbox=(left + dx, top, left + dx + width, top + height),
                dims=dims, loc=(x + dx / 100.0, 1.6, z), ry=ry, score=score)


def _labels(objs: list[dict], with_score: bool) -> Labels:
    if not objs:
        return Labels.empty(with_score=with_score)
    return Labels(
        names=[o["name"] for o in objs], truncated=np.array([o["trunc"] for o in objs], float),
        occluded=np.array([o["occ"] for o in objs], np.int64), alpha=np.array([o["alpha"] for o in objs], float),
        bbox=np.array([o["bbox"] for o in objs], float), dimensions=np.array([o["dims"] for o in objs], float),
        location=np.array([o["loc"] for o in objs], float), rotation_y=np.array([o["ry"] for o in objs], float),
        score=np.array([o["score"] for o in objs], float) if with_score else None)


def _dontcare(left: float, top: float, right: float, bottom: float) -> dict:
    return dict(name="DontCare", trunc=-1.0, occ=-1, alpha=-10.0, bbox=(left, top, right, bottom),
                dims=(-1.0, -1.0, -1.0), loc=(-1000.0, -1000.0, -1000.0), ry=-10.0, score=None)


def _det(o: dict, score: float, **changes) -> dict:
    d = dict(o, score=score)
    d.update(changes)
    return d


def _run(gt_frames, det_frames, classes=("Car",), **kw):
    return evaluate([_labels(f, False) for f in gt_frames], [_labels(f, True) for f in det_frames],
                    classes=classes, **kw)


def _aps(result, cls="Car", kind="bbox", diff="moderate", overlap_set="strict"):
    return result.ap(cls, kind, diff, overlap_set, 11), result.ap(cls, kind, diff, overlap_set, 40)


FOUR_CARS = [_obj(x=float(k) * 8) for k in range(4)]
FOUR_SCORES = (0.9, 0.8, 0.7, 0.6)


def _four_tps() -> list[dict]:
    return [_det(o, s) for o, s in zip(FOUR_CARS, FOUR_SCORES)]


# ----------------------------------------------------------------------------------------------
# hand-computed cases (4 valid cars in one frame; thresholds are the 4 TP scores)
def test_one_true_positive_fewer_gt_than_recall_points():
    gt = [_obj()]
    r = _run([gt], [[_det(gt[0], 0.9)]])
    # one threshold, precision [1, 0, ..., 0]: R11 counts sample 0, R40 does not
    for kind in ("bbox", "bev", "3d", "aos"):
        assert _aps(r, kind=kind) == (pytest.approx(100 / 11), 0.0)
    assert r.n_thresholds[0, 0, 0, 1] == 1


def test_four_true_positives():
    r = _run([FOUR_CARS], [_four_tps()])
    # precision 1 at 4 thresholds -> R11 = 1/11 (sample 0 only), R40 = 3/40
    for kind in ("bbox", "bev", "3d", "aos"):
        assert _aps(r, kind=kind) == (pytest.approx(100 / 11), pytest.approx(7.5))


def test_one_false_positive():
    fp = _det(_obj(x=60.0), 0.75)
    r = _run([FOUR_CARS], [_four_tps() + [fp]])
    # precision at thresholds 0.9 0.8 0.7 0.6 = 1, 1, 3/4, 4/5 -> max to the right 1, 1, .8, .8
    assert _aps(r) == (pytest.approx(100 / 11), pytest.approx((1 + 0.8 + 0.8) / 40 * 100))
    np.testing.assert_allclose(r.precision[0, 0, 0, 1, :5], [1, 1, 0.8, 0.8, 0])
    np.testing.assert_allclose(r.recall[0, 0, 0, 1, :5], [0.25, 0.5, 0.75, 1.0, 0])


def test_duplicate_detection_is_a_false_positive():
    dup = _det(FOUR_CARS[0], 0.85, dx=4.0)  # 2D IoU with car 0 = 76/84 > 0.7
    r = _run([FOUR_CARS], [_four_tps() + [dup]])
    # at 0.8: tp 2, fp 1; at 0.7: 3/4; at 0.6: 4/5 -> 1, .8, .8, .8
    assert _aps(r) == (pytest.approx(100 / 11), pytest.approx(2.4 / 40 * 100))


def test_neighbour_class_is_ignored_not_false_positive():
    van = _obj(name="Van", x=40.0)
    det_on_van = _det(dict(van, name="Car"), 0.95)
    r = _run([FOUR_CARS + [van]], [_four_tps() + [det_on_van]])
    assert _aps(r) == (pytest.approx(100 / 11), pytest.approx(7.5))
    # the same detection on a Truck (not a neighbour class) is a false positive: 1/2 2/3 3/4 4/5 -> 0.8
    truck = dict(van, name="Truck")
    r2 = _run([FOUR_CARS + [truck]], [_four_tps() + [det_on_van]])
    assert _aps(r2) == (pytest.approx(80 / 11), pytest.approx(0.8 * 3 / 40 * 100))
    # Person_sitting for Pedestrian
    peds = [_obj(name="Pedestrian", x=float(k) * 8, dims=(1.7, 0.6, 0.8)) for k in range(4)]
    sitting = _obj(name="Person_sitting", x=40.0, dims=(1.2, 0.6, 0.8))
    dets = [_det(p, s) for p, s in zip(peds, FOUR_SCORES)] + [_det(dict(sitting, name="Pedestrian"), 0.95)]
    r3 = _run([peds + [sitting]], [dets], classes=("Pedestrian",))
    assert _aps(r3, cls="Pedestrian") == (pytest.approx(100 / 11), pytest.approx(7.5))
    # a Van detection is simply not a Car detection
    r4 = _run([FOUR_CARS], [_four_tps() + [_det(dict(FOUR_CARS[0], name="Van"), 0.99)]])
    assert _aps(r4) == (pytest.approx(100 / 11), pytest.approx(7.5))


def test_detection_in_dontcare_region():
    fp_obj = _obj(x=60.0)
    l, t, r_, b = fp_obj["bbox"]
    dc = _dontcare(l - 5, t - 5, r_ + 5, b + 5)  # contains the detection's 2D box
    res = _run([FOUR_CARS + [dc]], [_four_tps() + [_det(fp_obj, 0.95)]])
    # bbox: the detection overlaps DontCare -> ignored; BEV / 3D: DontCare has no 3D box -> false positive
    assert _aps(res, kind="bbox") == (pytest.approx(100 / 11), pytest.approx(7.5))
    fp_curve = (0.8 * 3) / 40 * 100  # 1/2, 2/3, 3/4, 4/5 -> 0.8 everywhere
    assert _aps(res, kind="bev") == (pytest.approx(80 / 11), pytest.approx(fp_curve))
    assert _aps(res, kind="3d") == (pytest.approx(80 / 11), pytest.approx(fp_curve))
    # a DontCare label that carries a real 3D box suppresses BEV / 3D too (the devkit uses the metric's overlap)
    dc3d = dict(dc, dims=fp_obj["dims"], loc=fp_obj["loc"], ry=fp_obj["ry"])
    res2 = _run([FOUR_CARS + [dc3d]], [_four_tps() + [_det(fp_obj, 0.95)]])
    assert _aps(res2, kind="bev") == (pytest.approx(100 / 11), pytest.approx(7.5))
    # overlap with DontCare is intersection over the detection's area: a large box half inside is a FP
    half = _obj(x=60.0, width=80.0)
    dc_half = _dontcare(half["bbox"][0], half["bbox"][1], half["bbox"][0] + 40, half["bbox"][3])
    res3 = _run([FOUR_CARS + [dc_half]], [_four_tps() + [_det(half, 0.95)]])
    assert _aps(res3, kind="bbox") == (pytest.approx(80 / 11), pytest.approx(fp_curve))


def test_gt_height_boundaries():
    heights = {40.0: (0, 1, 1), 40.01: (1, 1, 1), 25.0: (0, 0, 0), 25.01: (0, 1, 1)}
    for h, expected in heights.items():
        gt = [_obj(height=h)]
        r = _run([gt], [[_det(gt[0], 0.9)]])
        assert tuple(r.n_gt[0]) == expected, h
        # an object ignored for a difficulty is neither TP nor FP there: AP 0 only because n_gt is 0
        for di, diff in enumerate(("easy", "moderate", "hard")):
            assert _aps(r, diff=diff) == ((pytest.approx(100 / 11), 0.0) if expected[di] else (0.0, 0.0))


def test_truncation_and_occlusion_boundaries():
    cases = {("trunc", 0.15): (1, 1, 1), ("trunc", 0.16): (0, 1, 1), ("trunc", 0.3): (0, 1, 1),
             ("trunc", 0.31): (0, 0, 1), ("trunc", 0.5): (0, 0, 1), ("trunc", 0.51): (0, 0, 0),
             ("occ", 0): (1, 1, 1), ("occ", 1): (0, 1, 1), ("occ", 2): (0, 0, 1), ("occ", 3): (0, 0, 0)}
    for (field, value), expected in cases.items():
        gt = [_obj(**{field: value})]
        r = _run([gt], [[_det(gt[0], 0.9)]])
        assert tuple(r.n_gt[0]) == expected, (field, value)


def test_detection_height_boundary():
    gt = [_obj(height=30.0)]  # valid for moderate
    small = _run([gt], [[_det(gt[0], 0.9, bbox=(gt[0]["bbox"][0], 100.0, gt[0]["bbox"][2], 124.99))]])
    # int(24.99) = 24 < 25: ignored detection; it still absorbs the ground truth (no TP, no FN)
    assert _aps(small) == (0.0, 0.0)
    assert small.n_thresholds[0, 0, 0, 1] == 0
    exact = _run([gt], [[_det(gt[0], 0.9, bbox=(gt[0]["bbox"][0], 100.0, gt[0]["bbox"][2], 125.0))]])
    assert _aps(exact) == (pytest.approx(100 / 11), 0.0)
    # a small detection of another class is an ignored detection too and absorbs a valid Car
    ped_on_car = _run([gt], [[_det(gt[0], 0.9, name="Pedestrian", bbox=(gt[0]["bbox"][0], 100.0,
                                                                        gt[0]["bbox"][2], 124.0))]],
                      classes=("Car", "Pedestrian"))
    assert ped_on_car.evaluated[0].tolist() == [False, False, False, False]  # no Car detection at all


def test_empty_frames_and_frames_with_only_false_positives():
    base = _run([FOUR_CARS], [_four_tps()])
    with_empty = _run([[], FOUR_CARS, []], [[], _four_tps(), []])
    np.testing.assert_array_equal(base.ap_r40, with_empty.ap_r40)
    fp_only = _run([FOUR_CARS, []], [_four_tps(), [_det(_obj(), 0.95)]])
    assert _aps(fp_only) == (pytest.approx(80 / 11), pytest.approx(0.8 * 3 / 40 * 100))


def test_class_without_detections_is_not_evaluated():
    cyc = _obj(name="Cyclist", x=50.0, dims=(1.7, 0.6, 1.8))
    r = _run([FOUR_CARS + [cyc]], [_four_tps()], classes=("Car", "Cyclist"))
    assert r.evaluated[1].tolist() == [False, False, False, False]
    assert r.ap("Cyclist", "3d", "moderate") is None
    assert r.n_gt[1].tolist() == [1, 1, 1]
    # no detections at all: nothing is evaluated
    none = _run([FOUR_CARS], [[]])
    assert not none.evaluated.any() and not none.compute_aos


def test_aos_off_when_any_alpha_is_invalid_and_aos_value():
    dets = _four_tps()
    dets[2] = dict(dets[2], alpha=-10.0)
    r = _run([FOUR_CARS], [dets])
    assert not r.compute_aos and r.ap("Car", "aos", "moderate") is None
    assert r.ap("Car", "bbox", "moderate") == pytest.approx(7.5)
    # orientation error of pi/2 on every TP: similarity (1 + cos)/2 = 1/2
    turned = [dict(d, alpha=d["alpha"] + math.pi / 2) for d in _four_tps()]
    r2 = _run([FOUR_CARS], [turned])
    assert _aps(r2, kind="aos") == (pytest.approx(50 / 11), pytest.approx(0.5 * 3 / 40 * 100))


def test_loose_overlap_set():
    # shifted 3D boxes: 3D IoU between 0.5 and 0.7 -> FN / FP at 0.7, TP at 0.5; bbox untouched
    dets = [dict(d, loc=(d["loc"][0] + 0.6, d["loc"][1], d["loc"][2])) for d in _four_tps()]
    iou3 = box3d_overlap(camera_boxes([dets[0]["loc"]], [dets[0]["dims"]], [dets[0]["ry"]]),
                         camera_boxes([FOUR_CARS[0]["loc"]], [FOUR_CARS[0]["dims"]], [FOUR_CARS[0]["ry"]]))[0, 0]
    assert 0.5 < iou3 < 0.7
    r = _run([FOUR_CARS], [dets], overlap_sets=("strict", "loose"))
    assert r.ap("Car", "3d", "moderate", "strict", 11) == 0.0
    assert r.ap("Car", "3d", "moderate", "loose", 11) == pytest.approx(100 / 11)
    assert r.min_overlaps[:, :, 0].tolist() == [[0.7, 0.7, 0.7], [0.7, 0.5, 0.5]]


@pytest.mark.parametrize("n, tied", [(1, False), (2, True), (13, True), (40, False), (41, False), (41, True),
                                     (60, False), (97, True)])
def test_perfect_predictions(n: int, tied: bool):
    """All GT detected exactly: 100 with >= 41 valid objects, (n-1)/40 (R40) and ceil(n/4)/11 (R11) below."""
    rng = np.random.default_rng(n)
    gt_frames, det_frames = [], []
    for start in range(0, n, 7):  # up to 7 valid cars per frame, plus objects that must be ignored
        cars = [_obj(x=8.0 * k, alpha=float(rng.uniform(-3, 3)), ry=float(rng.uniform(-3, 3)))
                for k in range(min(7, n - start))]
        extra = [_obj(x=70.0, occ=3), _obj(name="Van", x=80.0), _obj(x=90.0, height=20.0),
                 _obj(name="Pedestrian", x=100.0, dims=(1.7, 0.6, 0.8)), _dontcare(5, 5, 50, 50)]
        gt_frames.append(cars + extra)
        objs = [o for o in cars + extra if o["name"] != "DontCare"]
        det_frames.append([_det(o, 1.0 if tied else float(rng.uniform(0.05, 1))) for o in objs])
    r = _run(gt_frames, det_frames, classes=("Car", "Pedestrian"), overlap_sets=("strict", "loose"))
    assert r.n_gt[0].tolist() == [n, n, n]
    m = min(n, 41)
    want = (100.0, 100.0) if n >= 41 else (pytest.approx(100 * math.ceil(m / 4) / 11), pytest.approx(100 * (m - 1) / 40))
    for kind in ("bbox", "bev", "3d", "aos"):
        for diff in ("easy", "moderate", "hard"):
            for s in ("strict", "loose"):
                assert _aps(r, kind=kind, diff=diff, overlap_set=s) == want


# ----------------------------------------------------------------------------------------------
# literal port of the devkit's eval_class (every threshold recomputed; overlaps from the tested iou module)
_LIMITS = ((40, 0, 0.15), (25, 1, 0.3), (25, 2, 0.5))
_NEIGHBOUR = {"Car": "Van", "Pedestrian": "Person_sitting"}


def _devkit_port(gt: list[Labels], det: list[Labels], cls: str, diff: int, metric: int, min_ov: float,
                 aos: bool) -> tuple[list[float], list[float]]:
    min_h, max_occ, max_tr = _LIMITS[diff]
    frames = []
    n_gt = 0
    for g, d in zip(gt, det):
        ig_gt = []
        for k, name in enumerate(g.names):
            valid = 1 if name == cls else (0 if _NEIGHBOUR.get(cls) == name else -1)
            height = g.bbox[k, 3] - g.bbox[k, 1]
            hard = g.occluded[k] > max_occ or g.truncated[k] > max_tr or height <= min_h
            if valid == 1 and not hard:
                ig_gt.append(0)
                n_gt += 1
            elif valid == 0 or (hard and valid == 1):
                ig_gt.append(1)
            else:
                ig_gt.append(-1)
        dc = [k for k, name in enumerate(g.names) if name == "DontCare"]
        ig_det = []
        for k, name in enumerate(d.names):
            if int(abs(d.bbox[k, 1] - d.bbox[k, 3])) < min_h:
                ig_det.append(1)
            else:
                ig_det.append(0 if name == cls else -1)
        if metric == 0:
            ov, ov_dc = image_overlap(d.bbox, g.bbox), image_overlap(d.bbox, g.bbox, 0)
        else:
            fn = bev_overlap if metric == 1 else box3d_overlap
            db = camera_boxes(d.location, d.dimensions, d.rotation_y)
            gb = camera_boxes(g.location, g.dimensions, g.rotation_y)
            ov, ov_dc = fn(db, gb), fn(db, gb, 0)
        frames.append((g, d, ig_gt, ig_det, dc, ov, ov_dc))

    def stats(frame, compute_fp, thresh):
        g, d, ig_gt, ig_det, dc, ov, ov_dc = frame
        assigned = [False] * len(d)
        below = [compute_fp and d.score[j] < thresh for j in range(len(d))]
        tp = fp = fn = 0
        v, deltas = [], []
        for i in range(len(g)):
            if ig_gt[i] == -1:
                continue
            det_idx, valid_det, max_ov, took_ignored = -1, None, 0.0, False
            for j in range(len(d)):
                if ig_det[j] == -1 or assigned[j] or below[j]:
                    continue
                o = ov[j, i]
                if not compute_fp and o > min_ov and (valid_det is None or d.score[j] > valid_det):
                    det_idx, valid_det = j, d.score[j]
                elif compute_fp and o > min_ov and (o > max_ov or took_ignored) and ig_det[j] == 0:
                    max_ov, det_idx, valid_det, took_ignored = o, j, 1.0, False
                elif compute_fp and o > min_ov and valid_det is None and ig_det[j] == 1:
                    det_idx, valid_det, took_ignored = j, 1.0, True
            if valid_det is None and ig_gt[i] == 0:
                fn += 1
            elif valid_det is not None and (ig_gt[i] == 1 or ig_det[det_idx] == 1):
                assigned[det_idx] = True
            elif valid_det is not None:
                tp += 1
                v.append(d.score[det_idx])
                deltas.append(g.alpha[i] - d.alpha[det_idx])
                assigned[det_idx] = True
        sim = 0.0
        if compute_fp:
            fp = sum(1 for j in range(len(d)) if not (assigned[j] or ig_det[j] in (-1, 1) or below[j]))
            stuff = 0
            for i in dc:
                for j in range(len(d)):
                    if assigned[j] or ig_det[j] in (-1, 1) or below[j]:
                        continue
                    if ov_dc[j, i] > min_ov:
                        assigned[j] = True
                        stuff += 1
            fp -= stuff
            sim = sum([0.0] * fp + [(1 + math.cos(x)) / 2 for x in deltas]) if (tp or fp) else -1.0
        return tp, fp, fn, sim, v

    scores = sorted((s for f in frames for s in stats(f, False, 0.0)[4]), reverse=True)
    thresholds, current = [], 0.0
    for i, s in enumerate(scores):
        left = (i + 1) / n_gt
        right = (i + 2) / n_gt if i < len(scores) - 1 else left
        if (right - current) < (current - left) and i < len(scores) - 1:
            continue
        thresholds.append(s)
        current += 1.0 / 40.0
    prec, orient = [0.0] * 41, [0.0] * 41
    for t, th in enumerate(thresholds):
        tp = fp = 0
        sim = 0.0
        for f in frames:
            a, b, _, s, _ = stats(f, True, th)
            tp, fp = tp + a, fp + b
            if s != -1:
                sim += s
        prec[t] = tp / (tp + fp) if tp + fp else float("nan")
        orient[t] = sim / (tp + fp) if tp + fp else float("nan")
    for t in range(len(thresholds)):
        prec[t] = max(prec[t:])
        orient[t] = max(orient[t:])
    return prec, (orient if aos else [])


def _random_scene(rng: np.random.Generator, n_frames: int) -> tuple[list[Labels], list[Labels]]:
    names = ["Car", "Car", "Car", "Pedestrian", "Pedestrian", "Cyclist", "Van", "Person_sitting", "Truck"]
    gt_frames, det_frames = [], []
    for _ in range(n_frames):
        gts, dets = [], []
        for k in range(int(rng.integers(0, 10))):
            name = names[int(rng.integers(len(names)))]
            height = float(rng.choice([24.0, 25.0, 26.0, 39.5, 40.0, 41.0, 60.0, 80.0, 120.0, 150.0]))
            o = _obj(name=name, x=float(rng.uniform(-15, 15)), z=float(rng.uniform(8, 40)),
                     top=float(rng.uniform(100, 200)), height=height, left=float(rng.uniform(0, 1100)),
                     width=float(rng.uniform(20, 150)), trunc=float(rng.choice([0.0, 0.0, 0.0, 0.15, 0.3, 0.4, 0.5, 0.7])),
                     occ=int(rng.choice([0, 0, 0, 1, 1, 2, 3])), alpha=float(rng.uniform(-3, 3)), ry=float(rng.uniform(-3, 3)))
            gts.append(o)
            if rng.uniform() < 0.75:  # a noisy detection, sometimes of a confusable class
                dname = name if rng.uniform() < 0.85 else names[int(rng.integers(len(names)))]
                j = rng.normal(0, 1, 6)
                l, t, r_, b = o["bbox"]
                dets.append(_det(o, float(np.round(rng.uniform(0, 1), 1)), name=dname,
                                 bbox=(l + 2 * j[0], t + 2 * j[1], r_ + 2 * j[2], b + 2 * j[3]),
                                 loc=(o["loc"][0] + 0.15 * j[4], o["loc"][1], o["loc"][2] + 0.15 * j[5]),
                                 alpha=o["alpha"] + 0.3 * j[0], ry=o["ry"] + 0.2 * j[1]))
                if rng.uniform() < 0.15:  # duplicate
                    dets.append(dict(dets[-1], score=float(np.round(rng.uniform(0, 1), 1))))
        for _ in range(int(rng.integers(0, 3))):  # false positives
            o = _obj(name=names[int(rng.integers(3))], x=float(rng.uniform(-15, 15)), left=float(rng.uniform(0, 1100)),
                     height=float(rng.uniform(15, 90)), score=float(np.round(rng.uniform(0, 1), 2)))
            dets.append(o)
        if rng.uniform() < 0.5 and dets:  # a DontCare region around one detection
            l, t, r_, b = dets[0]["bbox"]
            gts.append(_dontcare(l - 10, t - 10, r_ + 10, b + 10))
        gt_frames.append(_labels(gts, False))
        det_frames.append(_labels(dets, True))
    return gt_frames, det_frames


def test_matches_literal_devkit_port_on_random_frames():
    rng = np.random.default_rng(11)
    gt, det = _random_scene(rng, 60)
    r = evaluate(gt, det, overlap_sets=("strict", "loose"))
    assert r.evaluated[:, :3].all() and r.compute_aos
    compared = 0
    for ci, cls in enumerate(r.classes):
        for si in range(2):
            for m in range(3):
                for d in range(3):
                    if si == 1 and m == 0:
                        continue  # same bbox overlap in both sets
                    prec, orient = _devkit_port(gt, det, cls, d, m, float(r.min_overlaps[si, m, ci]), m == 0)
                    np.testing.assert_array_equal(r.precision[ci, si, m, d], prec, err_msg=f"{cls} {si} {m} {d}")
                    if m == 0:
                        np.testing.assert_array_equal(r.precision[ci, si, 3, d], orient)
                    compared += 1
    assert compared == 3 * 5 * 3
    # the scene produced non-trivial curves: many thresholds, precision strictly between 0 and 1
    assert r.n_thresholds.max() >= 15 and np.nanmax(r.ap_r40) > 30
    assert np.any((r.precision > 0.2) & (r.precision < 0.95))
