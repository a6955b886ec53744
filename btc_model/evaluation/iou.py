"""Box overlaps of the KITTI devkit in float64: image 2D boxes, rotated bird's-eye-view boxes, 3D boxes.

Camera-frame boxes as the devkit reads them: bottom-centre (x, y, z), dimensions (h, w, l) and rotation_y.
BEV is the rectangle of length l and width w around (x, z), turned by rotation_y the way the devkit's
toPolygon turns it; 3D overlap = BEV intersection area x overlap of the vertical extents [y - h, y].

criterion -1: intersection over union; 0: intersection over the area (volume) of the first box, which the
devkit uses for detections against DontCare regions.

Areas and volumes are computed with the same arithmetic as the intersection (shoelace over the same
corners, y - (y - h) for the height), so identical boxes give exactly 1.0.
"""

from __future__ import annotations

import math

import numpy as np

from btc_prep.jit import njit

# Intersection of two convex quadrilaterals has at most 8 vertices; clipping passes need one more slot each.
_MAX_VERTS = 16


@njit()
def _image_overlap_one(a: np.ndarray, b: np.ndarray, criterion: int) -> float:
    """a, b: (left, top, right, bottom). The devkit's imageBoxOverlap."""
    w = min(a[2], b[2]) - max(a[0], b[0])
    h = min(a[3], b[3]) - max(a[1], b[1])
    if w <= 0.0 or h <= 0.0:
        return 0.0
    inter = w * h
    area_a = (a[2] - a[0]) * (a[3] - a[1])
    if criterion == 0:
        return inter / area_a
    area_b = (b[2] - b[0]) * (b[3] - b[1])
    return inter / (area_a + area_b - inter)


@njit()
def _bev_corners(x: float, z: float, l: float, w: float, ry: float, out: np.ndarray) -> None:
    """Counter-clockwise corners in the (x, z) plane; rotation [[c, s], [-s, c]] as the devkit's toPolygon."""
    c = math.cos(ry)
    s = math.sin(ry)
    hl = l / 2.0
    hw = w / 2.0
    us = (hl, -hl, -hl, hl)
    vs = (hw, hw, -hw, -hw)
    for k in range(4):
        out[k, 0] = c * us[k] + s * vs[k] + x
        out[k, 1] = -s * us[k] + c * vs[k] + z


@njit()
def _shoelace(poly: np.ndarray, n: int) -> float:
    acc = 0.0
    for k in range(n):
        k2 = k + 1 if k + 1 < n else 0
        acc += poly[k, 0] * poly[k2, 1] - poly[k2, 0] * poly[k, 1]
    return 0.5 * acc


@njit()
def _convex_intersection_area(p: np.ndarray, q: np.ndarray, buf_a: np.ndarray, buf_b: np.ndarray) -> float:
    """Area of p ∩ q for counter-clockwise quadrilaterals p, q (4, 2): Sutherland-Hodgman clipping.

    A vertex exactly on a clip edge counts as inside, so a polygon clipped by itself is returned unchanged
    (same vertices, same order), and its area is bit-identical to the shoelace area of the polygon.
    """
    n = 4
    for k in range(4):
        buf_a[k, 0] = p[k, 0]
        buf_a[k, 1] = p[k, 1]
    src = buf_a
    dst = buf_b
    for e in range(4):
        ax = q[e, 0]
        ay = q[e, 1]
        e2 = e + 1 if e < 3 else 0
        ex = q[e2, 0] - ax
        ey = q[e2, 1] - ay
        m = 0
        for k in range(n):
            sk = k - 1 if k > 0 else n - 1
            sx = src[sk, 0]
            sy = src[sk, 1]
            px = src[k, 0]
            py = src[k, 1]
            ds = ex * (sy - ay) - ey * (sx - ax)
            dp = ex * (py - ay) - ey * (px - ax)
            if dp >= 0.0:
                if ds < 0.0:
                    t = ds / (ds - dp)
                    dst[m, 0] = sx + t * (px - sx)
                    dst[m, 1] = sy + t * (py - sy)
                    m += 1
                dst[m, 0] = px
                dst[m, 1] = py
                m += 1
            elif ds >= 0.0:
                t = ds / (ds - dp)
                dst[m, 0] = sx + t * (px - sx)
                dst[m, 1] = sy + t * (py - sy)
                m += 1
        n = m
        if n < 3:
            return 0.0
        tmp = src
        src = dst
        dst = tmp
    return max(_shoelace(src, n), 0.0)


@njit()
def _footprint(w: float, l: float) -> tuple[float, float]:
    """(w, l) of the rectangle the devkit's toPolygon makes of a box. With both negative (the -1 of DontCare
    rows and 2D-only detections) its corners are those of the |w| x |l| rectangle in the same turning order,
    so boost sees that rectangle; a zero side, or one negative side (a mirrored polygon), has no area."""
    if w < 0.0 and l < 0.0:
        return -w, -l
    if w <= 0.0 or l <= 0.0:
        return 0.0, 0.0
    return w, l


@njit()
def _rotated_pair(a: np.ndarray, b: np.ndarray, ca: np.ndarray, cb: np.ndarray,
                  buf_a: np.ndarray, buf_b: np.ndarray) -> tuple[float, float, float, float, float, float]:
    """a, b: (x, y, z, h, w, l, ry). Returns BEV (inter, area_a, area_b) and 3D (inter, vol_a, vol_b).

    The footprints are the devkit's (_footprint); a box without one gives 0 everywhere. A negative height
    (the sentinels again) gives an empty vertical extent, hence no 3D intersection, as in the devkit.
    """
    wa, la = _footprint(a[4], a[5])
    wb, lb = _footprint(b[4], b[5])
    if wa == 0.0 or wb == 0.0:
        return 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    _bev_corners(a[0], a[2], la, wa, a[6], ca)
    _bev_corners(b[0], b[2], lb, wb, b[6], cb)
    area_a = _shoelace(ca, 4)
    area_b = _shoelace(cb, 4)
    ha = max(a[1] - (a[1] - a[3]), 0.0)
    hb = max(b[1] - (b[1] - b[3]), 0.0)
    # Disjoint bounding circles: no intersection, skip the clipping.
    dx = a[0] - b[0]
    dz = a[2] - b[2]
    ra = 0.5 * math.sqrt(wa * wa + la * la)
    rb = 0.5 * math.sqrt(wb * wb + lb * lb)
    if dx * dx + dz * dz > (ra + rb) * (ra + rb) * (1.0 + 1e-9):
        return 0.0, area_a, area_b, 0.0, area_a * ha, area_b * hb
    inter = _convex_intersection_area(ca, cb, buf_a, buf_b)
    dy = min(a[1], b[1]) - max(a[1] - a[3], b[1] - b[3])
    inter3 = inter * dy if dy > 0.0 else 0.0
    return inter, area_a, area_b, inter3, area_a * ha, area_b * hb


@njit()
def _ratio(inter: float, area_a: float, area_b: float, criterion: int) -> float:
    if inter <= 0.0:
        return 0.0
    if criterion == 0:
        return inter / area_a
    return inter / (area_a + area_b - inter)


@njit()
def _pairwise_image(a: np.ndarray, b: np.ndarray, criterion: int) -> np.ndarray:
    out = np.zeros((a.shape[0], b.shape[0]))
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            out[i, j] = _image_overlap_one(a[i], b[j], criterion)
    return out


@njit()
def _pairwise_rotated(a: np.ndarray, b: np.ndarray, criterion: int, three_d: bool) -> np.ndarray:
    out = np.zeros((a.shape[0], b.shape[0]))
    ca = np.empty((4, 2))
    cb = np.empty((4, 2))
    buf_a = np.empty((_MAX_VERTS, 2))
    buf_b = np.empty((_MAX_VERTS, 2))
    for i in range(a.shape[0]):
        for j in range(b.shape[0]):
            r = _rotated_pair(a[i], b[j], ca, cb, buf_a, buf_b)
            if three_d:
                out[i, j] = _ratio(r[3], r[4], r[5], criterion)
            else:
                out[i, j] = _ratio(r[0], r[1], r[2], criterion)
    return out


@njit()
def frame_overlaps(det_off: np.ndarray, gt_off: np.ndarray, pair_off: np.ndarray,
                   det_bbox: np.ndarray, gt_bbox: np.ndarray, det_box: np.ndarray, gt_box: np.ndarray,
                   gt_is_dontcare: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Overlaps of every detection with every ground-truth object of the same frame, for the 3 metrics.

    Returns iou (3, P) with criterion -1 and ioa (3, P) with criterion 0 (filled for DontCare columns only);
    pair k = pair_off[f] + j * n_gt_f + i for detection j and ground truth i of frame f.
    Rows: 0 image bbox, 1 BEV, 2 3D.
    """
    n_pairs = pair_off[-1]
    iou = np.zeros((3, n_pairs))
    ioa = np.zeros((3, n_pairs))
    ca = np.empty((4, 2))
    cb = np.empty((4, 2))
    buf_a = np.empty((_MAX_VERTS, 2))
    buf_b = np.empty((_MAX_VERTS, 2))
    for f in range(det_off.shape[0] - 1):
        ng = gt_off[f + 1] - gt_off[f]
        base = pair_off[f]
        for j in range(det_off[f], det_off[f + 1]):
            for i in range(gt_off[f], gt_off[f + 1]):
                k = base + (j - det_off[f]) * ng + (i - gt_off[f])
                dc = gt_is_dontcare[i]
                iou[0, k] = _image_overlap_one(det_bbox[j], gt_bbox[i], -1)
                if dc:
                    ioa[0, k] = _image_overlap_one(det_bbox[j], gt_bbox[i], 0)
                r = _rotated_pair(det_box[j], gt_box[i], ca, cb, buf_a, buf_b)
                iou[1, k] = _ratio(r[0], r[1], r[2], -1)
                iou[2, k] = _ratio(r[3], r[4], r[5], -1)
                if dc:
                    ioa[1, k] = _ratio(r[0], r[1], r[2], 0)
                    ioa[2, k] = _ratio(r[3], r[4], r[5], 0)
    return iou, ioa


def _as_boxes(boxes: np.ndarray, width: int) -> np.ndarray:
    arr = np.ascontiguousarray(boxes, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != width:
        raise ValueError(f"expected an (N, {width}) array, got shape {arr.shape}")
    return arr


def image_overlap(a: np.ndarray, b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """(N, 4) x (M, 4) image boxes (left, top, right, bottom) -> (N, M) overlaps."""
    return _pairwise_image(_as_boxes(a, 4), _as_boxes(b, 4), int(criterion))


def bev_overlap(a: np.ndarray, b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """(N, 7) x (M, 7) camera boxes (x, y, z, h, w, l, ry) -> (N, M) rotated bird's-eye-view overlaps."""
    return _pairwise_rotated(_as_boxes(a, 7), _as_boxes(b, 7), int(criterion), False)


def box3d_overlap(a: np.ndarray, b: np.ndarray, criterion: int = -1) -> np.ndarray:
    """(N, 7) x (M, 7) camera boxes (x, y, z, h, w, l, ry) -> (N, M) 3D overlaps."""
    return _pairwise_rotated(_as_boxes(a, 7), _as_boxes(b, 7), int(criterion), True)


def camera_boxes(location: np.ndarray, dimensions_hwl: np.ndarray, rotation_y: np.ndarray) -> np.ndarray:
    """Label columns -> (N, 7) boxes (x, y, z, h, w, l, ry) as used by bev_overlap / box3d_overlap."""
    loc = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    dims = np.asarray(dimensions_hwl, dtype=np.float64).reshape(-1, 3)
    ry = np.asarray(rotation_y, dtype=np.float64).reshape(-1, 1)
    return np.ascontiguousarray(np.concatenate([loc, dims, ry], axis=1))
