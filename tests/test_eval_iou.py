"""Box overlaps against an exact reference: rational-arithmetic polygon intersection (point set + hull)."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from btc_model.evaluation.iou import bev_overlap, box3d_overlap, camera_boxes, image_overlap


# ----------------------------------------------------------------------------------------------
# reference: corners from the devkit's formula, then exact geometry on Fractions
def _ref_corners(box) -> list[tuple[Fraction, Fraction]]:
    """(x, z) corners of a camera box, float64 like the devkit's toPolygon, then made exact."""
    x, _, z, _, w, l, ry = (float(v) for v in box)
    c, s = math.cos(ry), math.sin(ry)
    pts = []
    for u, v in ((l / 2, w / 2), (l / 2, -w / 2), (-l / 2, -w / 2), (-l / 2, w / 2)):
        pts.append((Fraction(c * u + s * v + x), Fraction(-s * u + c * v + z)))
    return pts


def _cross(o, a, b):
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _inside(p, poly) -> bool:
    """p inside or on the boundary of a convex polygon of either orientation."""
    signs = [_cross(poly[k], poly[(k + 1) % len(poly)], p) for k in range(len(poly))]
    return all(s >= 0 for s in signs) or all(s <= 0 for s in signs)


def _segment_hits(a0, a1, b0, b1):
    d = (a1[0] - a0[0]) * (b1[1] - b0[1]) - (a1[1] - a0[1]) * (b1[0] - b0[0])
    if d == 0:
        return []
    t = ((b0[0] - a0[0]) * (b1[1] - b0[1]) - (b0[1] - a0[1]) * (b1[0] - b0[0])) / d
    u = ((b0[0] - a0[0]) * (a1[1] - a0[1]) - (b0[1] - a0[1]) * (a1[0] - a0[0])) / d
    if 0 <= t <= 1 and 0 <= u <= 1:
        return [(a0[0] + t * (a1[0] - a0[0]), a0[1] + t * (a1[1] - a0[1]))]
    return []


def _hull_area(points) -> Fraction:
    pts = sorted(set(points))
    if len(pts) < 3:
        return Fraction(0)
    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and _cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and _cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    hull = lower[:-1] + upper[:-1]
    return abs(sum(hull[k][0] * hull[(k + 1) % len(hull)][1] - hull[(k + 1) % len(hull)][0] * hull[k][1]
                   for k in range(len(hull)))) / 2


def _ref_bev_inter(a, b) -> tuple[Fraction, Fraction, Fraction]:
    pa, pb = _ref_corners(a), _ref_corners(b)
    pts = [p for p in pa if _inside(p, pb)] + [p for p in pb if _inside(p, pa)]
    for k in range(4):
        for m in range(4):
            pts += _segment_hits(pa[k], pa[(k + 1) % 4], pb[m], pb[(m + 1) % 4])
    return _hull_area(pts), _hull_area(pa), _hull_area(pb)


def _ref_overlaps(a, b) -> tuple[float, float, float, float]:
    """BEV IoU, BEV IoA(a), 3D IoU, 3D IoA(a) from exact areas; heights exact from the floats."""
    inter, area_a, area_b = _ref_bev_inter(a, b)
    ya, ha, yb, hb = (Fraction(float(v)) for v in (a[1], a[3], b[1], b[3]))
    dy = max(min(ya, yb) - max(ya - ha, yb - hb), Fraction(0))
    vol_a, vol_b, inter3 = area_a * ha, area_b * hb, inter * dy
    return (float(inter / (area_a + area_b - inter)), float(inter / area_a),
            float(inter3 / (vol_a + vol_b - inter3)), float(inter3 / vol_a))


def _random_boxes(rng: np.random.Generator, n: int) -> np.ndarray:
    loc = np.stack([rng.uniform(-3, 3, n), rng.uniform(0.5, 2.5, n), rng.uniform(5, 11, n)], axis=1)
    dims = np.stack([rng.uniform(0.8, 2.5, n), rng.uniform(0.4, 2.5, n), rng.uniform(0.4, 5.0, n)], axis=1)
    return camera_boxes(loc, dims, rng.uniform(-np.pi, np.pi, n))


# ----------------------------------------------------------------------------------------------
def test_rotated_overlaps_match_exact_reference_on_random_boxes():
    rng = np.random.default_rng(3)
    a, b = _random_boxes(rng, 30), _random_boxes(rng, 20)
    # also boxes that certainly overlap: small perturbations of a
    near = a[:20].copy()
    near[:, [0, 2]] += rng.normal(0, 0.3, (20, 2))
    near[:, 6] += rng.normal(0, 0.3, 20)
    b = np.concatenate([b, near])
    bev, bev_a = bev_overlap(a, b), bev_overlap(a, b, criterion=0)
    d3, d3_a = box3d_overlap(a, b), box3d_overlap(a, b, criterion=0)
    n_pos = 0
    for i in range(len(a)):
        for j in range(len(b)):
            ref = _ref_overlaps(a[i], b[j])
            got = (bev[i, j], bev_a[i, j], d3[i, j], d3_a[i, j])
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-12, err_msg=f"pair {i}, {j}")
            n_pos += ref[0] > 0
    assert n_pos > 30  # the test exercised real intersections, not only disjoint pairs


def test_identical_boxes_give_exactly_one():
    rng = np.random.default_rng(4)
    boxes = _random_boxes(rng, 200)
    assert np.all(np.diag(bev_overlap(boxes, boxes)) == 1.0)
    assert np.all(np.diag(box3d_overlap(boxes, boxes)) == 1.0)
    assert np.all(np.diag(bev_overlap(boxes, boxes, criterion=0)) == 1.0)
    bbox = np.stack([rng.uniform(0, 1000, 200), rng.uniform(0, 300, 200)], axis=1)
    bbox = np.concatenate([bbox, bbox + rng.uniform(1, 200, (200, 2))], axis=1)
    assert np.all(np.diag(image_overlap(bbox, bbox)) == 1.0)


def test_touching_and_disjoint_boxes_give_zero():
    # camera boxes (x, y, z, h, w, l, ry): two 4 x 2 rectangles sharing the edge x = 2, one sharing a corner
    a = np.array([[0.0, 1.0, 10.0, 1.5, 2.0, 4.0, 0.0]])
    side = np.array([[4.0, 1.0, 10.0, 1.5, 2.0, 4.0, 0.0]])
    corner = np.array([[4.0, 1.0, 12.0, 1.5, 2.0, 4.0, 0.0]])
    rotated_side = np.array([[4.0, 1.0, 10.0, 1.5, 4.0, 2.0, np.pi / 2]])  # same rectangle, turned 90 degrees
    far = np.array([[40.0, 1.0, 10.0, 1.5, 2.0, 4.0, 0.3]])
    for other in (side, corner, rotated_side, far):
        assert bev_overlap(a, other)[0, 0] == pytest.approx(0.0, abs=1e-15)
        assert box3d_overlap(a, other)[0, 0] == pytest.approx(0.0, abs=1e-15)
    # stacked vertically, touching: same footprint, camera y ranges [-0.5, 1] and [1, 2.5]
    above = np.array([[0.0, 2.5, 10.0, 1.5, 2.0, 4.0, 0.0]])
    assert bev_overlap(a, above)[0, 0] == 1.0
    assert box3d_overlap(a, above)[0, 0] == 0.0
    # image boxes sharing an edge
    assert image_overlap(np.array([[0.0, 0, 10, 10]]), np.array([[10.0, 0, 20, 10]]))[0, 0] == 0.0


def test_hand_worked_values():
    a = np.array([[0.0, 1.0, 10.0, 2.0, 2.0, 4.0, 0.0]])  # footprint x in [-2, 2], z in [9, 11]
    # shifted by 1 in x: intersection 3 x 2 = 6, union 16 - 6 = 10
    b = np.array([[1.0, 1.0, 10.0, 2.0, 2.0, 4.0, 0.0]])
    assert bev_overlap(a, b)[0, 0] == pytest.approx(0.6, abs=1e-15)
    # and 1 lower in camera y (y range [0, 2] vs [-1, 1]): vertical overlap 1 -> 6 / (16 + 16 - 6)
    c = np.array([[1.0, 2.0, 10.0, 2.0, 2.0, 4.0, 0.0]])
    assert box3d_overlap(a, c)[0, 0] == pytest.approx(6 / 26, abs=1e-15)
    # a square turned by 45 degrees inside a larger square: IoU = area ratio, IoA of the small one = 1
    big = np.array([[0.0, 1.0, 10.0, 1.0, 4.0, 4.0, 0.0]])
    small = np.array([[0.0, 1.0, 10.0, 1.0, 2.0, 2.0, np.pi / 4]])
    assert bev_overlap(big, small)[0, 0] == pytest.approx(4 / 16, abs=1e-14)
    assert bev_overlap(small, big, criterion=0)[0, 0] == pytest.approx(1.0, abs=1e-14)
    # a square and the same square turned by 45 degrees: intersection is a regular octagon
    sq = np.array([[0.0, 1.0, 10.0, 1.0, 2.0, 2.0, 0.0]])
    octagon = 8 * (math.sqrt(2) - 1)  # area of the octagon inscribed in the 2 x 2 square
    assert bev_overlap(sq, small)[0, 0] == pytest.approx(octagon / (8 - octagon), abs=1e-14)
    # rotation_y sign: a 4 x 1 box turned by +30 degrees vs -30 degrees are different footprints
    p = np.array([[0.0, 1.0, 10.0, 1.0, 1.0, 4.0, np.pi / 6]])
    q = np.array([[0.0, 1.0, 10.0, 1.0, 1.0, 4.0, -np.pi / 6]])
    assert bev_overlap(p, q)[0, 0] < 0.5
    # image boxes: [0, 10] x [0, 10] vs [5, 15] x [0, 10]: 50 / 150, and 50 / 100 relative to the first
    ia, ib = np.array([[0.0, 0, 10, 10]]), np.array([[5.0, 0, 15, 10]])
    assert image_overlap(ia, ib)[0, 0] == pytest.approx(1 / 3, abs=1e-15)
    assert image_overlap(ia, ib, criterion=0)[0, 0] == 0.5


def test_dontcare_sentinel_boxes_as_the_devkit_sees_them():
    # DontCare rows: dimensions -1 -1 -1, location -1000 -1000 -1000, rotation_y -10. The devkit's toPolygon
    # makes the 1 x 1 square at (-1000, -1000) of them, far from any real box; the negative height leaves no
    # vertical extent, so no 3D overlap even between two of them (tests/test_devkit_sentinels.py).
    dc = camera_boxes([[-1000.0, -1000.0, -1000.0]], [[-1.0, -1.0, -1.0]], [-10.0])
    real = np.array([[0.0, 1.0, 10.0, 1.5, 1.6, 3.9, 0.1]])
    for crit in (-1, 0):
        assert bev_overlap(real, dc, crit)[0, 0] == 0.0
        assert box3d_overlap(real, dc, crit)[0, 0] == 0.0
        assert bev_overlap(dc, dc, crit)[0, 0] == 1.0
        assert box3d_overlap(dc, dc, crit)[0, 0] == 0.0


def test_shape_errors():
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        bev_overlap(np.zeros((2, 5)), np.zeros((2, 7)))
    with pytest.raises(ValueError, match=r"\(N, 4\)"):
        image_overlap(np.zeros((2, 7)), np.zeros((2, 4)))
