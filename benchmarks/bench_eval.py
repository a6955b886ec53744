"""Benchmark: KITTI evaluation (btc_model.evaluation, numba) vs a straightforward pure-numpy implementation.

3769 synthetic frames (the size of KITTI val) with KITTI-like object counts (about 4 cars per frame, some
pedestrians, cyclists, vans, DontCare regions) and noisy detections (misses, localisation noise, duplicates,
false positives), both overlap sets like OpenPCDet's log. Timed:
  - btc-eval in a fresh process with an empty numba cache (cold: JIT compile) and again (cache hit);
  - evaluate() in-process, first call and warm;
  - the numpy baseline (same semantics, no numba) in-process; both must give identical APs.
Target: <= ~19 s warm for 3769 frames, i.e. >= 3x faster than OpenPCDet's python evaluator
(about 15 s per 1000 frames after JIT on this machine).

    .venv/bin/python benchmarks/bench_eval.py [--frames 3769] [--seed 0]
"""

from __future__ import annotations

import argparse
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from btc_model.evaluation import evaluate
from btc_model.evaluation.kitti import (CLASSES, MAX_OCCLUSION, MAX_TRUNCATION, MIN_HEIGHT, N_SAMPLE_PTS,
                                        NEIGHBOUR_CLASS, OVERLAP_SETS, ap_from_precision)
from btc_prep.kitti import Labels, write_label

REPO = Path(__file__).resolve().parents[1]
# A KITTI-like camera-2 projection (focal length, principal point) and image size.
P2 = np.array([[721.5, 0.0, 609.6, 44.9], [0.0, 721.5, 172.9, 0.2], [0.0, 0.0, 1.0, 0.003]])
IMAGE_W, IMAGE_H = 1242, 375
DIMS = {"Car": (1.53, 1.63, 3.88), "Van": (2.2, 1.9, 5.1), "Pedestrian": (1.76, 0.66, 0.84),
        "Cyclist": (1.74, 0.6, 1.76)}
MEAN_COUNT = {"Car": 3.9, "Pedestrian": 0.6, "Cyclist": 0.2, "Van": 0.4}


# ----------------------------------------------------------------------------------------------
# synthetic frames
def _project_box(loc: np.ndarray, dims: np.ndarray, ry: float) -> tuple[np.ndarray, float] | None:
    """2D box (clipped to the image) and truncation of a camera box; None when behind or outside."""
    h, w, l = dims
    xs = np.array([1, 1, -1, -1, 1, 1, -1, -1]) * l / 2
    zs = np.array([1, -1, -1, 1, 1, -1, -1, 1]) * w / 2
    ys = np.array([0, 0, 0, 0, -1, -1, -1, -1]) * h
    c, s = math.cos(ry), math.sin(ry)
    pts = np.stack([c * xs + s * zs + loc[0], ys + loc[1], -s * xs + c * zs + loc[2]], axis=1)
    if np.any(pts[:, 2] < 0.5):
        return None
    uvw = pts @ P2[:, :3].T + P2[:, 3]
    uv = uvw[:, :2] / uvw[:, 2:3]
    full = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
    clipped = np.array([max(full[0], 0), max(full[1], 0), min(full[2], IMAGE_W - 1), min(full[3], IMAGE_H - 1)])
    if clipped[2] <= clipped[0] + 1 or clipped[3] <= clipped[1] + 1:
        return None
    area = (full[2] - full[0]) * (full[3] - full[1])
    trunc = 1.0 - (clipped[2] - clipped[0]) * (clipped[3] - clipped[1]) / area
    return clipped, float(np.clip(trunc, 0.0, 1.0))


def _frame(rng: np.random.Generator) -> tuple[Labels, Labels]:
    gt_rows, det_rows = [], []
    for cls, mean in MEAN_COUNT.items():
        for _ in range(rng.poisson(mean)):
            for _attempt in range(10):
                loc = np.array([rng.uniform(-15, 15), rng.normal(1.7, 0.1), rng.uniform(4, 60)])
                dims = np.array(DIMS[cls]) * rng.normal(1, 0.05, 3)
                ry = float(rng.uniform(-np.pi, np.pi))
                proj = _project_box(loc, dims, ry)
                if proj is not None:
                    break
            else:
                continue
            bbox, trunc = proj
            occ = int(rng.choice(4, p=[0.55, 0.25, 0.15, 0.05]))
            alpha = ry - math.atan2(loc[0], loc[2])
            gt_rows.append((cls, round(trunc, 2), occ, alpha, bbox, dims, loc, ry, None))
            if cls == "Van" or rng.uniform() > 0.88:  # missed (the detector knows no vans)
                continue
            sigma = 0.02 + 0.002 * loc[2]
            for dup in range(1 + int(rng.uniform() < 0.05)):
                dloc = loc + np.array([rng.normal(0, sigma), rng.normal(0, 0.05), rng.normal(0, 1.5 * sigma)])
                ddims = dims * rng.normal(1, 0.04, 3)
                dry = ry + rng.normal(0, 0.08) + (np.pi if rng.uniform() < 0.03 else 0.0)
                dproj = _project_box(dloc, ddims, dry)
                if dproj is None:
                    continue
                score = float(np.clip(rng.beta(5, 1.5) - 0.3 * dup, 0.01, 1.0))
                det_rows.append((cls, 0.0, 0, dry - math.atan2(dloc[0], dloc[2]), dproj[0], ddims, dloc, dry, score))
    for _ in range(rng.poisson(3.0)):  # false positives, mostly low scores
        cls = ("Car", "Pedestrian", "Cyclist")[int(rng.choice(3, p=[0.7, 0.2, 0.1]))]
        loc = np.array([rng.uniform(-20, 20), rng.normal(1.7, 0.1), rng.uniform(4, 70)])
        ry = float(rng.uniform(-np.pi, np.pi))
        proj = _project_box(loc, np.array(DIMS[cls]), ry)
        if proj is not None:
            det_rows.append((cls, 0.0, 0, ry - math.atan2(loc[0], loc[2]), proj[0], np.array(DIMS[cls]), loc, ry,
                             float(rng.beta(1.2, 4))))
    for _ in range(rng.poisson(2.5)):  # DontCare regions
        left, top = rng.uniform(0, IMAGE_W - 60), rng.uniform(150, 220)
        gt_rows.append(("DontCare", -1.0, -1, -10.0, np.array([left, top, left + rng.uniform(10, 60),
                                                               top + rng.uniform(5, 30)]),
                        np.array([-1.0, -1.0, -1.0]), np.array([-1000.0, -1000.0, -1000.0]), -10.0, None))
    return _to_labels(gt_rows, False), _to_labels(det_rows, True)


def _to_labels(rows: list, with_score: bool) -> Labels:
    if not rows:
        return Labels.empty(with_score=with_score)
    return Labels(names=[r[0] for r in rows], truncated=np.array([r[1] for r in rows]),
                  occluded=np.array([r[2] for r in rows], np.int64), alpha=np.array([r[3] for r in rows]),
                  bbox=np.array([r[4] for r in rows]), dimensions=np.array([r[5] for r in rows]),
                  location=np.array([r[6] for r in rows]), rotation_y=np.array([r[7] for r in rows]),
                  score=np.array([r[8] for r in rows]) if with_score else None)


def synthetic_frames(n_frames: int, seed: int) -> tuple[list[Labels], list[Labels]]:
    rng = np.random.default_rng(seed)
    pairs = [_frame(rng) for _ in range(n_frames)]
    return [g for g, _ in pairs], [p for _, p in pairs]


# ----------------------------------------------------------------------------------------------
# pure-numpy baseline with the same semantics (no numba): vectorised overlaps, loops over frames / objects
def _np_corners(box: np.ndarray) -> np.ndarray:
    """(P, 7) camera boxes -> (P, 4, 2) (x, z) corners, devkit rotation."""
    c, s = np.cos(box[:, 6])[:, None], np.sin(box[:, 6])[:, None]
    u = np.array([1, 1, -1, -1])[None] * box[:, 5:6] / 2
    v = np.array([1, -1, -1, 1])[None] * box[:, 4:5] / 2
    return np.stack([c * u + s * v + box[:, 0:1], -s * u + c * v + box[:, 2:3]], axis=-1)


def _np_bev_intersection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Intersection areas of pairs of boxes: hull of (corners inside the other box + edge crossings)."""
    ca, cb = _np_corners(a), _np_corners(b)

    def inside(p, q):  # p (P, 4, 2) inside convex q (P, 4, 2), boundary included
        e = np.roll(q, -1, axis=1) - q
        rel = p[:, :, None, :] - q[:, None, :, :]
        cr = e[:, None, :, 0] * rel[..., 1] - e[:, None, :, 1] * rel[..., 0]
        return np.all(cr >= -1e-12, axis=2) | np.all(cr <= 1e-12, axis=2)

    a0, a1 = ca[:, :, None, :], np.roll(ca, -1, axis=1)[:, :, None, :]
    b0, b1 = cb[:, None, :, :], np.roll(cb, -1, axis=1)[:, None, :, :]
    da, db = a1 - a0, b1 - b0
    den = da[..., 0] * db[..., 1] - da[..., 1] * db[..., 0]
    w = b0 - a0
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (w[..., 0] * db[..., 1] - w[..., 1] * db[..., 0]) / den
        u = (w[..., 0] * da[..., 1] - w[..., 1] * da[..., 0]) / den
    hit = (den != 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    cross = (a0 + t[..., None] * da).reshape(len(a), 16, 2)
    pts = np.concatenate([ca, cb, cross], axis=1)
    ok = np.concatenate([inside(ca, cb), inside(cb, ca), hit.reshape(len(a), 16)], axis=1)
    n_ok = ok.sum(axis=1)
    centre = np.where(n_ok[:, None] > 0, (pts * ok[..., None]).sum(axis=1) / np.maximum(n_ok, 1)[:, None], 0.0)
    ang = np.where(ok, np.arctan2(pts[..., 1] - centre[:, None, 1], pts[..., 0] - centre[:, None, 0]), np.inf)
    order = np.argsort(ang, axis=1)
    pts = np.take_along_axis(pts, order[..., None], axis=1)
    ok = np.take_along_axis(ok, order, axis=1)
    pts = np.where(ok[..., None], pts, pts[:, :1])  # unused slots repeat the first vertex: zero area
    nxt = np.roll(pts, -1, axis=1)
    area = 0.5 * np.abs(np.sum(pts[..., 0] * nxt[..., 1] - nxt[..., 0] * pts[..., 1], axis=1))
    return np.where(n_ok >= 3, area, 0.0)


def _np_overlaps(gt: Labels, det: Labels) -> tuple[np.ndarray, np.ndarray]:
    """(3, nd, ng) IoU and IoA(det) for bbox, BEV, 3D."""
    nd, ng = len(det), len(gt)
    iou, ioa = np.zeros((3, nd, ng)), np.zeros((3, nd, ng))
    if nd == 0 or ng == 0:
        return iou, ioa
    db, gb = det.bbox[:, None, :], gt.bbox[None, :, :]
    w = np.minimum(db[..., 2], gb[..., 2]) - np.maximum(db[..., 0], gb[..., 0])
    h = np.minimum(db[..., 3], gb[..., 3]) - np.maximum(db[..., 1], gb[..., 1])
    inter = np.where((w > 0) & (h > 0), w * h, 0.0)
    area_d = (db[..., 2] - db[..., 0]) * (db[..., 3] - db[..., 1])
    area_g = (gb[..., 2] - gb[..., 0]) * (gb[..., 3] - gb[..., 1])
    iou[0] = np.where(inter > 0, inter / (area_d + area_g - inter), 0.0)
    ioa[0] = np.where(inter > 0, inter / area_d, 0.0)
    dbox = np.concatenate([det.location, det.dimensions, det.rotation_y[:, None]], axis=1)
    gbox = np.concatenate([gt.location, gt.dimensions, gt.rotation_y[:, None]], axis=1)
    a = np.repeat(dbox, ng, axis=0)
    b = np.tile(gbox, (nd, 1))
    extent = (a[:, 4] > 0) & (a[:, 5] > 0) & (b[:, 4] > 0) & (b[:, 5] > 0)
    bev_inter = np.where(extent, _np_bev_intersection(a, b), 0.0)
    area_a, area_b = a[:, 4] * a[:, 5], b[:, 4] * b[:, 5]
    dy = np.minimum(a[:, 1], b[:, 1]) - np.maximum(a[:, 1] - a[:, 3], b[:, 1] - b[:, 3])
    inter3 = bev_inter * np.maximum(dy, 0.0)
    vol_a, vol_b = area_a * a[:, 3], area_b * b[:, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        iou[1] = np.where(bev_inter > 0, bev_inter / (area_a + area_b - bev_inter), 0.0).reshape(nd, ng)
        ioa[1] = np.where(bev_inter > 0, bev_inter / area_a, 0.0).reshape(nd, ng)
        iou[2] = np.where(inter3 > 0, inter3 / (vol_a + vol_b - inter3), 0.0).reshape(nd, ng)
        ioa[2] = np.where(inter3 > 0, inter3 / vol_a, 0.0).reshape(nd, ng)
    return iou, ioa


def _np_statistics(ov, ov_dc, is_dc, ig_gt, ig_det, score, dalpha, galpha, thresholds, min_ov, compute_fp, aos):
    """computeStatistics for one frame at all thresholds at once: arrays over (threshold, detection)."""
    n_t, nd = len(thresholds), len(ig_det)
    active = score[None, :] >= thresholds[:, None] if compute_fp else np.ones((n_t, nd), bool)
    usable = active & (ig_det != -1)[None, :]
    assigned = np.zeros((n_t, nd), bool)
    tp, fn, sim = np.zeros(n_t, np.int64), np.zeros(n_t, np.int64), np.zeros(n_t)
    scores_tp = []
    rows = np.arange(n_t)
    for i in np.flatnonzero(ig_gt != -1):
        cand = usable & ~assigned & (ov[:, i] > min_ov)[None, :]
        if compute_fp:
            valid = cand & (ig_det == 0)[None, :]
            key = np.where(valid, ov[None, :, i], -np.inf)
            pick_valid = np.argmax(key, axis=1)  # first maximum, like the strict '>' scan
            pick_ign = np.argmax(cand & (ig_det == 1)[None, :], axis=1)
            has_valid = valid.any(axis=1)
            found = cand.any(axis=1)
            pick = np.where(has_valid, pick_valid, pick_ign)
        else:
            key = np.where(cand, score[None, :], -np.inf)
            pick = np.argmax(key, axis=1)
            found = cand.any(axis=1)
        ignored_match = found & ((ig_gt[i] == 1) | (ig_det[pick] == 1))
        true_pos = found & ~ignored_match
        fn += (~found) & (ig_gt[i] == 0)
        tp += true_pos
        if aos:
            sim += np.where(true_pos, (1.0 + np.cos(galpha[i] - dalpha[pick])) / 2.0, 0.0)
        if not compute_fp:
            scores_tp.extend(score[pick[true_pos]].tolist())
        assigned[rows[found], pick[found]] = True
    if not compute_fp:
        return tp, None, fn, None, scores_tp
    free = active & ~assigned & (ig_det == 0)[None, :]
    fp = free.sum(axis=1)
    for i in np.flatnonzero(is_dc):
        hit = free & (ov_dc[:, i] > min_ov)[None, :]
        free &= ~hit
        fp -= hit.sum(axis=1)
    sim = np.where((tp > 0) | (fp > 0), sim, -1.0)
    return tp, fp, fn, sim, scores_tp


def numpy_evaluate(gt: list[Labels], pred: list[Labels], classes=CLASSES, overlap_sets=("strict", "loose")):
    """(ap_r11, ap_r40) arrays shaped like EvalResult's, NaN where not evaluated."""
    overlaps = [_np_overlaps(g, p) for g, p in zip(gt, pred)]
    all_alpha = np.concatenate([p.alpha for p in pred]) if pred else np.zeros(0)
    compute_aos = len(all_alpha) > 0 and not np.any(all_alpha == -10)
    ap11 = np.full((len(classes), len(overlap_sets), 4, 3), np.nan)
    ap40 = ap11.copy()
    for ci, cls in enumerate(classes):
        sel = [np.array([n == cls for n in p.names], bool) for p in pred]
        rows = [(p.bbox[s], p.location[s], p.dimensions[s]) for p, s in zip(pred, sel)]
        image_on = any(np.any(b[:, 0] >= 0) for b, _, _ in rows)
        ground = [(loc[:, 0] != -1000) & (loc[:, 2] != -1000) & (dim[:, 1] > 0) & (dim[:, 2] > 0) for _, loc, dim in rows]
        bev_on = any(np.any(g) for g in ground)
        d3_on = any(np.any(g & (loc[:, 1] != -1000) & (dim[:, 0] > 0)) for g, (_, loc, dim) in zip(ground, rows))
        metric_on = (image_on, bev_on, d3_on) if any(len(s) and s.any() for s in sel) else (False, False, False)
        for d in range(3):
            cleaned, n_valid = [], 0
            for g, p in zip(gt, pred):
                names = np.array(g.names, dtype=object)
                valid = names == cls
                neighbour = names == NEIGHBOUR_CLASS.get(cls, "\0")
                hard = ((g.occluded > MAX_OCCLUSION[d]) | (g.truncated > MAX_TRUNCATION[d])
                        | (g.bbox[:, 3] - g.bbox[:, 1] <= MIN_HEIGHT[d])) if len(g) else np.zeros(0, bool)
                ig_gt = np.full(len(g), -1, np.int64)
                ig_gt[neighbour | (valid & hard)] = 1
                ig_gt[valid & ~hard] = 0
                n_valid += int(np.sum(ig_gt == 0))
                dnames = np.array(p.names, dtype=object)
                ig_det = np.where(dnames == cls, 0, -1).astype(np.int64) if len(p) else np.zeros(0, np.int64)
                ig_det[np.trunc(np.abs(p.bbox[:, 1] - p.bbox[:, 3])) < MIN_HEIGHT[d]] = 1
                cleaned.append((ig_gt, ig_det, names == "DontCare" if len(g) else np.zeros(0, bool)))
            for si, set_name in enumerate(overlap_sets):
                for m in range(3):
                    if not metric_on[m]:
                        continue
                    min_ov = OVERLAP_SETS[set_name][cls][m]
                    aos = m == 0 and compute_aos
                    v = []
                    for (ig_gt, ig_det, is_dc), (iou, ioa), g, p in zip(cleaned, overlaps, gt, pred):
                        if len(g) and len(p):
                            v += _np_statistics(iou[m], ioa[m], is_dc, ig_gt, ig_det, p.score, p.alpha, g.alpha,
                                                np.zeros(1), min_ov, False, False)[4]
                    v = sorted(v, reverse=True)
                    thresholds, current = [], 0.0
                    for i, s in enumerate(v):
                        left = (i + 1) / n_valid
                        right = (i + 2) / n_valid if i < len(v) - 1 else left
                        if (right - current) < (current - left) and i < len(v) - 1:
                            continue
                        thresholds.append(s)
                        current += 1.0 / (N_SAMPLE_PTS - 1.0)
                    thr = np.array(thresholds)
                    tp, fp, sim = np.zeros(len(thr), np.int64), np.zeros(len(thr), np.int64), np.zeros(len(thr))
                    for (ig_gt, ig_det, is_dc), (iou, ioa), g, p in zip(cleaned, overlaps, gt, pred):
                        if len(thr) == 0:
                            break
                        a, b, _, s, _ = _np_statistics(iou[m], ioa[m], is_dc, ig_gt, ig_det, p.score, p.alpha,
                                                       g.alpha, thr, min_ov, True, aos)
                        tp += a
                        fp += b
                        sim += np.where(s != -1, s, 0.0)
                    curves = [(tp, 0)] + ([(sim, 3)] if aos else [])
                    for num, kind in curves:
                        raw = np.zeros(N_SAMPLE_PTS)
                        with np.errstate(invalid="ignore", divide="ignore"):
                            raw[:len(thr)] = num / (tp + fp)
                        filt = raw.copy()
                        for i in range(len(thr)):
                            filt[i] = raw[i] if np.isnan(raw[i]) else np.nanmax(raw[i:])
                        slot = m if kind == 0 else 3
                        ap11[ci, si, slot, d], ap40[ci, si, slot, d] = ap_from_precision(filt)
    return ap11, ap40


# ----------------------------------------------------------------------------------------------
def _cli_run(gt_dir: Path, pred_dir: Path, cache_dir: Path) -> float:
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache_dir))
    start = time.perf_counter()
    subprocess.run([sys.executable, "-m", "cli.eval", "--gt", str(gt_dir), "--pred", str(pred_dir), "--loose",
                    "--out-json", str(cache_dir.parent / "eval.json")], cwd=REPO, env=env, check=True,
                   stdout=subprocess.DEVNULL)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=3769)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    t0 = time.perf_counter()
    gt, pred = synthetic_frames(args.frames, args.seed)
    gen_s = time.perf_counter() - t0
    n_obj = {c: sum(g.names.count(c) for g in gt) / len(gt) for c in ("Car", "Pedestrian", "Cyclist", "Van",
                                                                      "DontCare")}
    n_det = sum(len(p) for p in pred) / len(pred)
    print(f"{args.frames} synthetic frames (generated in {gen_s:.1f} s); per frame: "
          + ", ".join(f"{c} {v:.2f}" for c, v in n_obj.items()) + f"; detections {n_det:.2f}")

    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        (tmp / "gt").mkdir()
        (tmp / "pred").mkdir()
        for k, (g, p) in enumerate(zip(gt, pred)):
            write_label(tmp / "gt" / f"{k:06d}.txt", g)
            write_label(tmp / "pred" / f"{k:06d}.txt", p)
        cache = tmp / "numba_cache"
        cache.mkdir()
        cli_cold = _cli_run(tmp / "gt", tmp / "pred", cache)
        cli_warm = _cli_run(tmp / "gt", tmp / "pred", cache)
        warmed = tmp / "numba_cache_warmed"
        warmed.mkdir()
        subprocess.run([sys.executable, "-m", "btc_model.evaluation.warmup"], cwd=REPO, check=True,
                       env=dict(os.environ, NUMBA_CACHE_DIR=str(warmed)))
        cli_after_warmup = _cli_run(tmp / "gt", tmp / "pred", warmed)

    t0 = time.perf_counter()
    first = evaluate(gt, pred, overlap_sets=("strict", "loose"))
    eval_first = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = evaluate(gt, pred, overlap_sets=("strict", "loose"))
    eval_warm = time.perf_counter() - t0
    t0 = time.perf_counter()
    np11, np40 = numpy_evaluate(gt, pred)
    numpy_s = time.perf_counter() - t0

    same_nan = np.array_equal(np.isnan(np11), np.isnan(result.ap_r11)) and np.array_equal(np.isnan(np40),
                                                                                           np.isnan(result.ap_r40))
    diff = max(np.nanmax(np.abs(np11 - result.ap_r11)), np.nanmax(np.abs(np40 - result.ap_r40)))
    assert np.array_equal(first.ap_r40, result.ap_r40, equal_nan=True)

    openpcdet_s = 15.0 * args.frames / 1000
    rows = [
        ("btc-eval CLI, fresh process, empty JIT cache (cold)", cli_cold),
        ("btc-eval CLI, fresh process, cached JIT", cli_warm),
        ("btc-eval CLI, first run after ./run.sh's cache warm-up", cli_after_warmup),
        ("evaluate() in-process, first call (this process)", eval_first),
        ("evaluate() in-process, warm", eval_warm),
        ("pure-numpy baseline (same semantics), in-process", numpy_s),
    ]
    print()
    print(f"| {'measurement':<56} | {'wall s':>8} | {'numpy / this':>12} |")
    print(f"|{'-' * 58}|{'-' * 10}|{'-' * 14}|")
    for name, sec in rows:
        print(f"| {name:<56} | {sec:8.2f} | {numpy_s / sec:11.1f}x |")
    print()
    print(f"APs numba vs numpy: max |difference| = {diff:.3g} (same undefined entries: {same_nan})")
    print(f"reference: OpenPCDet python evaluator ~15 s / 1000 frames -> ~{openpcdet_s:.1f} s here; "
          f"warm evaluate() is {openpcdet_s / eval_warm:.1f}x faster, the cached-JIT CLI run "
          f"{openpcdet_s / cli_warm:.1f}x (target >= 3x, <= {openpcdet_s / 3:.1f} s)")
    mod = result.ap("Car", "3d", "moderate", "strict", 40)
    print(f"sanity: Car 3D moderate AP_R40 = {mod:.2f}, Car bbox moderate AP_R40 = "
          f"{result.ap('Car', 'bbox', 'moderate'):.2f}, Pedestrian BEV moderate AP_R40 = "
          f"{result.ap('Pedestrian', 'bev', 'moderate'):.2f}")
    if diff > 1e-9 or not same_nan:
        sys.exit("numba and numpy APs differ")


if __name__ == "__main__":
    main()
