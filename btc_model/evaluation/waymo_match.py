"""numba kernels of the Waymo detection metric: 3D IoU of vehicle-frame boxes, the maximum-IoU assignment and
the per-score-cutoff TP / FP / FN / heading-accuracy counts of one breakdown shard. Rules: docs/waymo.md."""

from __future__ import annotations

import math

import numpy as np

from btc_prep.jit import njit

from .iou import _MAX_VERTS, _rotated_pair

# metrics/iou.cc: a box with a dimension <= kMinBoxDim or >= kMaxBoxDim overlaps nothing.
MIN_BOX_DIM = 1e-2
MAX_BOX_DIM = 1e6
# metrics/iou.cc kMaxIoU: matching weights are IoUs quantised to integers (exact sums in the assignment).
WEIGHT_SCALE = 1_000_000
_NO_EDGE_COST_BOUND = 1 << 60


def to_devkit_boxes(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) LiDAR boxes (x, y, z centre, l, w, h, yaw) -> the (x, y_bottom, z, h, w, l, ry) layout of iou.py.

    iou.py works in the camera's (x, z) ground plane with ry turning the box clockwise seen from above (its
    +y points down); (x, y) of the LiDAR frame taken as that plane with ry = -yaw gives the same rectangle,
    and y_bottom = h/2 - z makes its vertical extent [y - h, y] the mirror of [z - h/2, z + h/2], so the
    height overlap is unchanged.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    return np.ascontiguousarray(np.stack([b[:, 0], b[:, 5] / 2.0 - b[:, 2], b[:, 1], b[:, 5], b[:, 4], b[:, 3],
                                          -b[:, 6]], axis=1))


@njit()
def _degenerate(box: np.ndarray) -> bool:
    # devkit layout: h, w, l at 3, 4, 5
    for k in range(3, 6):
        if box[k] <= MIN_BOX_DIM or box[k] >= MAX_BOX_DIM:
            return True
    return False


@njit()
def _iou(a: np.ndarray, b: np.ndarray, ca, cb, buf_a, buf_b) -> float:
    if _degenerate(a) or _degenerate(b):
        return 0.0
    r = _rotated_pair(a, b, ca, cb, buf_a, buf_b)
    inter, vol_a, vol_b = r[3], r[4], r[5]
    union = vol_a + vol_b - inter
    if inter <= 0.0 or union <= 1e-6:
        return 0.0
    return min(max(inter / union, 0.0), 1.0)


@njit()
def pairwise_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 7) x (M, 7) devkit-layout boxes (to_devkit_boxes) -> (N, M) float64 3D IoU."""
    out = np.zeros((a.shape[0], b.shape[0]))
    ca = np.empty((4, 2))
    cb = np.empty((4, 2))
    buf_a = np.empty((_MAX_VERTS, 2))
    buf_b = np.empty((_MAX_VERTS, 2))
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            out[i, j] = _iou(a[i], b[j], ca, cb, buf_a, buf_b)
    return out


@njit()
def max_weight_assignment(weight: np.ndarray) -> np.ndarray:
    """Rows matched to columns so the sum of (non-negative integer) weights is largest; (R,) column per row,
    -1 where a row is unmatched or only a zero-weight pair was left for it.

    Shortest-augmenting-path Hungarian method with potentials on costs -weight, rows added one at a time
    (the matrix is transposed first when it has more rows than columns); O(n^2 m) and exact in integers.
    """
    n_rows, n_cols = weight.shape
    out = np.full(n_rows, -1, np.int64)
    if n_rows == 0 or n_cols == 0:
        return out
    flip = n_rows > n_cols
    w = np.ascontiguousarray(weight.T) if flip else np.ascontiguousarray(weight)
    n, m = w.shape
    u = np.zeros(n + 1, np.int64)
    v = np.zeros(m + 1, np.int64)
    row_of = np.zeros(m + 1, np.int64)  # 1-based row assigned to column j (0: none); column 0 is the root
    way = np.zeros(m + 1, np.int64)
    min_slack = np.empty(m + 1, np.int64)
    used = np.empty(m + 1, np.bool_)
    for i in range(1, n + 1):
        row_of[0] = i
        j0 = 0
        min_slack[:] = _NO_EDGE_COST_BOUND
        used[:] = False
        while True:
            used[j0] = True
            i0 = row_of[j0]
            delta = _NO_EDGE_COST_BOUND
            j1 = 0
            for j in range(1, m + 1):
                if not used[j]:
                    slack = -w[i0 - 1, j - 1] - u[i0] - v[j]
                    if slack < min_slack[j]:
                        min_slack[j] = slack
                        way[j] = j0
                    if min_slack[j] < delta:
                        delta = min_slack[j]
                        j1 = j
            for j in range(m + 1):
                if used[j]:
                    u[row_of[j]] += delta
                    v[j] -= delta
                else:
                    min_slack[j] -= delta
            j0 = j1
            if row_of[j0] == 0:
                break
        while j0 != 0:
            j1 = way[j0]
            row_of[j0] = row_of[j1]
            j0 = j1
    for j in range(1, m + 1):
        i = row_of[j]
        if i != 0 and w[i - 1, j - 1] > 0:
            if flip:
                out[j - 1] = i - 1
            else:
                out[i - 1] = j - 1
    return out


@njit()
def heading_accuracy(pred_yaw: float, gt_yaw: float) -> float:
    """1 - |d|/pi with d the heading difference wrapped to [0, pi] (metrics_utils.cc ComputeHeadingAccuracy)."""
    d = abs((pred_yaw + math.pi) % (2.0 * math.pi) - (gt_yaw + math.pi) % (2.0 * math.pi))
    if d > math.pi:
        d = 2.0 * math.pi - d
    return min(1.0, max(0.0, 1.0 - d / math.pi))


@njit()
def _find(parent: np.ndarray, k: int) -> int:
    while parent[k] != k:
        parent[k] = parent[parent[k]]
        k = parent[k]
    return k


@njit()
def shard_counts(pred_off: np.ndarray, pred_box: np.ndarray, pred_score: np.ndarray, pred_yaw: np.ndarray,
                 gt_off: np.ndarray, gt_box: np.ndarray, gt_level: np.ndarray, gt_yaw: np.ndarray,
                 iou_threshold: np.float32, cutoffs: np.ndarray):
    """TP, FP, FN at LEVEL_1 and LEVEL_2 and the heading-accuracy sum of TPs, per score cutoff, summed over frames.

    Frame f owns predictions pred_off[f]:pred_off[f+1] (sorted by score, highest first) and ground truths
    gt_off[f]:gt_off[f+1]; boxes in the devkit layout (to_devkit_boxes), yaw the LiDAR heading, scores and
    cutoffs float32. At each cutoff the predictions with score >= cutoff are matched to the ground truths of
    the frame by the assignment of largest total quantised IoU over pairs with IoU >= iou_threshold.

    The assignment splits over the connected components of the graph of such pairs, and the predictions a
    cutoff keeps are a prefix (by score) of each component, so each component is solved once per distinct
    prefix instead of once per cutoff.
    """
    n_cut = cutoffs.shape[0]
    tp = np.zeros(n_cut, np.int64)
    fp = np.zeros(n_cut, np.int64)
    fn1 = np.zeros(n_cut, np.int64)
    fn2 = np.zeros(n_cut, np.int64)
    sum_ha = np.zeros(n_cut)
    frame_tp = np.zeros(n_cut, np.int64)
    above = np.zeros(n_cut, np.int64)
    for f in range(pred_off.shape[0] - 1):
        p0, p1 = pred_off[f], pred_off[f + 1]
        g0, g1 = gt_off[f], gt_off[f + 1]
        n_p, n_g = p1 - p0, g1 - g0
        for c in range(n_cut):
            k = 0
            while k < n_p and pred_score[p0 + k] >= cutoffs[c]:
                k += 1
            above[c] = k
        n_g1 = 0
        for i in range(g0, g1):
            n_g1 += gt_level[i] <= 1
        if n_g == 0 or n_p == 0:
            for c in range(n_cut):
                fp[c] += above[c]
                fn1[c] += n_g1
                fn2[c] += n_g
            continue
        iou = pairwise_iou(pred_box[p0:p1], gt_box[g0:g1])
        weight = np.zeros((n_p, n_g), np.int64)
        parent = np.arange(n_p + n_g)
        for j in range(n_p):
            for i in range(n_g):
                # compared in float32, as the official matcher caches IoUs as float
                q = np.float32(iou[j, i])
                if q >= iou_threshold:
                    # std::round(float weight * kMaxIoU): a float32 product, halves away from zero
                    weight[j, i] = math.floor(float(np.float32(q * np.float32(WEIGHT_SCALE))) + 0.5)
                    a, b = _find(parent, j), _find(parent, n_p + i)
                    if a != b:
                        parent[max(a, b)] = min(a, b)
        root = np.empty(n_p + n_g, np.int64)
        for k in range(n_p + n_g):
            root[k] = _find(parent, k)
        # nodes grouped by component; a stable sort keeps predictions (nodes < n_p) first, in score order
        order = np.argsort(root, kind="mergesort")
        frame_tp[:] = 0
        start = 0
        while start < n_p + n_g:
            stop = start + 1
            while stop < n_p + n_g and root[order[stop]] == root[order[start]]:
                stop += 1
            split = start
            while split < stop and order[split] < n_p:
                split += 1
            comp_p = order[start:split]
            comp_g = order[split:stop] - n_p
            start = stop
            if comp_g.shape[0] == 0:
                continue
            level1 = 0
            for i in comp_g:
                level1 += gt_level[g0 + i] <= 1
            sub = np.empty((comp_p.shape[0], comp_g.shape[0]), np.int64)
            for a in range(comp_p.shape[0]):
                for b in range(comp_g.shape[0]):
                    sub[a, b] = weight[comp_p[a], comp_g[b]]
            last_k = -1
            n_match, ha, un1, un2 = 0, 0.0, level1, comp_g.shape[0]
            for c in range(n_cut):
                k = 0
                while k < comp_p.shape[0] and comp_p[k] < above[c]:
                    k += 1
                if k != last_k:
                    last_k = k
                    n_match, ha, un1, un2 = 0, 0.0, level1, comp_g.shape[0]
                    match = max_weight_assignment(sub[:k])
                    for a in range(k):
                        b = match[a]
                        if b >= 0:
                            n_match += 1
                            ha += heading_accuracy(pred_yaw[p0 + comp_p[a]], gt_yaw[g0 + comp_g[b]])
                            un2 -= 1
                            un1 -= gt_level[g0 + comp_g[b]] <= 1
                frame_tp[c] += n_match
                sum_ha[c] += ha
                fn1[c] += un1
                fn2[c] += un2
        for c in range(n_cut):
            tp[c] += frame_tp[c]
            fp[c] += above[c] - frame_tp[c]
    return tp, fp, fn1, fn2, sum_ha
