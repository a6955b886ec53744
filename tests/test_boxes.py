"""Rotated BEV / 3-D IoU and NMS against an independent plain-Python reference (Sutherland-Hodgman + shoelace)."""

from __future__ import annotations

import math
import random

import pytest
import torch

import btc_model.boxes as boxes_module
from btc_model.boxes import (Boxes, bev_intersection, bev_iou, classwise_nms, iou3d, nearest_bev_iou,
                             overlapping_pairs, paired_bev_iou, paired_iou3d, rotated_nms)


pytestmark = pytest.mark.usefixtures("torch_one_thread")


# ------------------------------------------------------------------------------------ reference (float64)


def ref_corners(box):
    x, y, _, l, w, _, yaw = box
    c, s = math.cos(yaw), math.sin(yaw)
    return [(x + c * u - s * v, y + s * u + c * v) for u, v in ((l / 2, w / 2), (-l / 2, w / 2),
                                                                 (-l / 2, -w / 2), (l / 2, -w / 2))]


def ref_clip(subject, clipper):
    """Sutherland-Hodgman: clip polygon `subject` by the convex counter-clockwise polygon `clipper`."""
    out = list(subject)
    for k in range(len(clipper)):
        (ax, ay), (bx, by) = clipper[k], clipper[(k + 1) % len(clipper)]
        inp, out = out, []
        if not inp:
            break

        def side(p):
            return (bx - ax) * (p[1] - ay) - (by - ay) * (p[0] - ax)

        for m in range(len(inp)):
            p, q = inp[m], inp[(m + 1) % len(inp)]
            sp, sq = side(p), side(q)
            if sp >= 0:
                out.append(p)
            if (sp >= 0) != (sq >= 0):
                t = sp / (sp - sq)
                out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def ref_area(poly):
    if len(poly) < 3:
        return 0.0
    return 0.5 * sum(poly[i][0] * poly[(i + 1) % len(poly)][1] - poly[(i + 1) % len(poly)][0] * poly[i][1]
                     for i in range(len(poly)))


def ref_inter(a, b):
    return max(0.0, ref_area(ref_clip(ref_corners(a), ref_corners(b))))


def ref_bev_iou(a, b):
    inter = ref_inter(a, b)
    return inter / (a[3] * a[4] + b[3] * b[4] - inter)


def ref_iou3d(a, b):
    dz = max(0.0, min(a[2] + a[5] / 2, b[2] + b[5] / 2) - max(a[2] - a[5] / 2, b[2] - b[5] / 2))
    inter = ref_inter(a, b) * dz
    return inter / (a[3] * a[4] * a[5] + b[3] * b[4] * b[5] - inter)


def ref_nms(boxes, scores, thr, pre_max=None, post_max=None):
    order = sorted(range(len(boxes)), key=lambda i: -scores[i])  # stable: ties keep input order
    if pre_max is not None:
        order = order[:pre_max]
    kept = []
    for i in order:
        if all(ref_bev_iou(boxes[i], boxes[k]) <= thr for k in kept):
            kept.append(i)
        if post_max is not None and len(kept) == post_max:
            break
    return kept


# ------------------------------------------------------------------------------------------------ data


def random_boxes(n, seed, spread=8.0, offset=(0.0, 0.0)):
    rng = random.Random(seed)
    return [[offset[0] + rng.uniform(0, spread), offset[1] + rng.uniform(-spread / 2, spread / 2),
             rng.uniform(-1, 1), rng.uniform(0.3, 5.0), rng.uniform(0.3, 2.5), rng.uniform(0.5, 2.0),
             rng.uniform(-math.pi, math.pi)] for _ in range(n)]


SPECIAL_PAIRS = {
    "identical": ([1, 2, 0, 4, 2, 1, 0.7], [1, 2, 0, 4, 2, 1, 0.7]),
    "identical_flipped": ([1, 2, 0, 4, 2, 1, 0.7], [1, 2, 0, 4, 2, 1, 0.7 + math.pi]),
    "identical_swapped_dims": ([1, 2, 0, 4, 2, 1, 0.7], [1, 2, 0, 2, 4, 1, 0.7 + math.pi / 2]),
    "touching_edge": ([0, 0, 0, 2, 1, 1, 0], [2, 0, 0, 2, 1, 1, 0]),
    "touching_corner": ([0, 0, 0, 2, 1, 1, 0], [2, 1, 0, 2, 1, 1, 0]),
    "touching_rotated": ([5, 3, 0, 3.9, 1.6, 1, 0.3], [5 + 3.9 * math.cos(0.3), 3 + 3.9 * math.sin(0.3), 0, 3.9, 1.6,
                                                      1, 0.3]),
    "collinear_half": ([0, 0, 0, 2, 1, 1, 0], [1, 0, 0, 2, 1, 1, 0]),
    "contained_shared_edges": ([0, 0, 0, 2, 1, 1, 0], [0.5, 0, 0, 1, 1, 1, 0]),
    "contained_rotated": ([0, 0, 0, 4, 4, 1, 0], [0.3, -0.2, 0, 1, 1, 1, 0.3]),
    "tiny": ([0, 0, 0, 1e-3, 1e-3, 1, 0], [0, 0, 0, 1e-3, 1e-3, 1, 0.1]),
    "tiny_in_big": ([0, 0, 0, 4, 2, 1, 0.2], [0.1, 0.1, 0, 2e-3, 1e-3, 1, 1.0]),
    "octagon": ([0, 0, 0, 2, 2, 1, 0], [0, 0, 0, 2, 2, 1, math.pi / 4]),
    "cross": ([0, 0, 0, 4, 1, 1, 0], [0, 0, 0, 4, 1, 1, math.pi / 2]),
    "disjoint": ([0, 0, 0, 2, 1, 1, 0], [5, 5, 0, 2, 1, 1, 0.4]),
}


def special_sets():
    a = [p[0] for p in SPECIAL_PAIRS.values()]
    b = [p[1] for p in SPECIAL_PAIRS.values()]
    return a, b


# ----------------------------------------------------------------------------------------------- tests


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 2e-5)])
def test_bev_iou_matches_reference_on_random_boxes(dtype, tol):
    boxes = random_boxes(120, seed=1)
    got = bev_iou(torch.tensor(boxes, dtype=dtype), torch.tensor(boxes, dtype=dtype)).double()
    want = torch.tensor([[ref_bev_iou(a, b) for b in boxes] for a in boxes], dtype=torch.float64)
    assert (want > 0).sum() > 1000  # many genuinely overlapping pairs
    assert torch.allclose(got, want, atol=tol, rtol=0)
    assert torch.equal(got.diagonal(), torch.ones(len(boxes), dtype=torch.float64))


@pytest.mark.parametrize("name", list(SPECIAL_PAIRS))
@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-9), (torch.float32, 2e-5)])
def test_bev_iou_special_cases(name, dtype, tol):
    a, b = SPECIAL_PAIRS[name]
    want = ref_bev_iou(a, b)
    ta, tb = torch.tensor([a], dtype=dtype), torch.tensor([b], dtype=dtype)
    for got in (bev_iou(ta, tb).item(), bev_iou(tb, ta).item(), paired_bev_iou(ta, tb).item()):
        assert got == pytest.approx(want, abs=tol)
    if name.startswith("identical"):
        assert want == pytest.approx(1.0, abs=1e-12)
        assert bev_iou(ta, tb).item() == pytest.approx(1.0, abs=4e-7 if dtype == torch.float32 else 1e-12)
    if name.startswith("touching") or name == "disjoint":
        assert want == pytest.approx(0.0, abs=1e-12) and bev_iou(ta, tb).item() < tol


def test_bev_iou_far_from_origin_float32():
    # float32 loses absolute precision at 70 m; the pairwise frame keeps the IoU accurate.
    boxes = random_boxes(60, seed=2, spread=6.0, offset=(66.0, 35.0))
    got = bev_iou(torch.tensor(boxes, dtype=torch.float32), torch.tensor(boxes, dtype=torch.float32)).double()
    want = torch.tensor([[ref_bev_iou(a, b) for b in boxes] for a in boxes], dtype=torch.float64)
    assert torch.allclose(got, want, atol=1e-4, rtol=0)


def test_intersection_rectangular_sets_and_areas():
    a, b = random_boxes(17, seed=3), random_boxes(9, seed=4)
    got = bev_intersection(torch.tensor(a, dtype=torch.float64), torch.tensor(b, dtype=torch.float64))
    want = torch.tensor([[ref_inter(p, q) for q in b] for p in a], dtype=torch.float64)
    assert got.shape == (17, 9)
    assert torch.allclose(got, want, atol=1e-9, rtol=0)


def test_iou3d_matches_reference():
    boxes = random_boxes(50, seed=5)
    sa, sb = special_sets()
    t = torch.tensor(boxes, dtype=torch.float64)
    got = iou3d(t, t)
    want = torch.tensor([[ref_iou3d(a, b) for b in boxes] for a in boxes], dtype=torch.float64)
    assert torch.allclose(got, want, atol=1e-9, rtol=0)
    got_p = paired_iou3d(torch.tensor(sa, dtype=torch.float64), torch.tensor(sb, dtype=torch.float64))
    want_p = torch.tensor([ref_iou3d(a, b) for a, b in zip(sa, sb)], dtype=torch.float64)
    assert torch.allclose(got_p, want_p, atol=1e-9, rtol=0)
    # Same footprint, vertical overlap of 1 m out of 2 m heights: 1 / 3.
    two = torch.tensor([[0, 0, 0, 2, 1, 2, 0.3], [0, 0, 1, 2, 1, 2, 0.3]], dtype=torch.float64)
    assert iou3d(two[:1], two[1:]).item() == pytest.approx(1 / 3, abs=1e-12)


def test_overlapping_pairs_keeps_every_overlap():
    boxes = random_boxes(80, seed=6)
    t = torch.tensor(boxes, dtype=torch.float64)
    i, j = overlapping_pairs(t, t)
    found = set(zip(i.tolist(), j.tolist()))
    for a in range(80):
        for b in range(80):
            if ref_inter(boxes[a], boxes[b]) > 0:
                assert (a, b) in found
    iu, ju = overlapping_pairs(t, t, upper_only=True)
    assert bool((ju > iu).all()) and set(zip(iu.tolist(), ju.tolist())) == {(a, b) for a, b in found if b > a}


def test_nearest_bev_iou_hand_values():
    anchor = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.0]])
    # yaw 0.3 (< 45 deg): kept as 4 x 2 -> identical to the anchor's rectangle.
    near = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 0.3]])
    # yaw 1.2 (> 45 deg): treated as 2 x 4 -> overlap 2 x 2 = 4, union 8 + 8 - 4 = 12.
    across = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.0, 1.2]])
    # yaw 3.0 (near pi): kept, shifted by 1 m in x -> overlap 3 x 2 = 6, union 10.
    flipped = torch.tensor([[1.0, 0.0, 0.0, 4.0, 2.0, 1.0, 3.0]])
    got = nearest_bev_iou(anchor, torch.cat([near, across, flipped]))
    assert got.tolist()[0] == pytest.approx([1.0, 4 / 12, 6 / 10], abs=1e-6)


@pytest.fixture(params=["on demand", "all pairs"])
def nms_iou(request, monkeypatch):
    """NMS both ways: exact IoUs block by block for the boxes still alive (the CPU's), or every candidate pair's
    at once (a GPU's)."""
    monkeypatch.setattr(boxes_module, "_iou_on_demand", lambda device: request.param == "on demand")


@pytest.mark.usefixtures("nms_iou")
@pytest.mark.parametrize("thr,pre_max,post_max", [(0.1, None, None), (0.5, None, None), (0.3, 40, None),
                                                   (0.2, None, 7), (0.7, 50, 20)])
def test_nms_matches_reference(thr, pre_max, post_max):
    boxes = random_boxes(70, seed=7, spread=6.0)
    rng = random.Random(8)
    scores = [round(rng.random(), 1) for _ in boxes]  # coarse scores: many ties
    keep = rotated_nms(torch.tensor(boxes, dtype=torch.float64), torch.tensor(scores, dtype=torch.float64),
                       thr, pre_max, post_max)
    assert keep.dtype == torch.long
    assert keep.tolist() == ref_nms(boxes, scores, thr, pre_max, post_max)
    kept_scores = torch.tensor(scores)[keep]
    assert bool((kept_scores[:-1] >= kept_scores[1:]).all())


@pytest.mark.usefixtures("nms_iou")
def test_nms_float32_and_duplicates():
    boxes = random_boxes(30, seed=9)
    boxes = boxes + [list(b) for b in boxes[:10]]  # exact duplicates: IoU 1, always suppressed
    scores = [float(i % 13) / 13 + 0.001 * i for i in range(len(boxes))]
    keep = rotated_nms(torch.tensor(boxes), torch.tensor(scores), 0.4)
    assert keep.tolist() == ref_nms(boxes, scores, 0.4)
    assert rotated_nms(torch.zeros(0, 7), torch.zeros(0), 0.5).numel() == 0


@pytest.mark.usefixtures("nms_iou")
def test_classwise_nms_matches_per_class_reference():
    boxes = random_boxes(60, seed=10, spread=5.0)
    rng = random.Random(11)
    scores = [rng.random() for _ in boxes]
    labels = [rng.randint(1, 3) for _ in boxes]
    keep = classwise_nms(torch.tensor(boxes, dtype=torch.float64), torch.tensor(scores, dtype=torch.float64),
                         torch.tensor(labels), 0.3, pre_max=15, post_max=6)
    want = []
    for c in (1, 2, 3):
        idx = [i for i in range(len(boxes)) if labels[i] == c]
        want += [idx[k] for k in ref_nms([boxes[i] for i in idx], [scores[i] for i in idx], 0.3, 15, 6)]
    want.sort(key=lambda i: -scores[i])
    assert keep.tolist() == want


def test_boxes_container():
    b = Boxes(torch.arange(14.0).view(2, 7), torch.tensor([0.9, 0.1]), torch.tensor([1, 2]))
    sel = b.select(torch.tensor([1]))
    assert len(b) == 2 and len(sel) == 1 and sel.labels.tolist() == [2] and sel.boxes[0, 0].item() == 7.0


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match=r"\(N, 7\)"):
        bev_iou(torch.zeros(3, 5), torch.zeros(2, 7))
    with pytest.raises(ValueError):
        rotated_nms(torch.zeros(3, 7), torch.zeros(2), 0.5)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_reference():
    boxes = random_boxes(150, seed=12) + [p for pair in SPECIAL_PAIRS.values() for p in pair]
    cpu64 = torch.tensor(boxes, dtype=torch.float64)
    want = torch.tensor([[ref_bev_iou(a, b) for b in boxes] for a in boxes], dtype=torch.float64)
    for dtype, tol in ((torch.float64, 1e-9), (torch.float32, 2e-5)):
        gpu = cpu64.to("cuda", dtype)
        got = bev_iou(gpu, gpu)
        assert got.device.type == "cuda"
        assert torch.allclose(got.double().cpu(), want, atol=tol, rtol=0)
        assert torch.allclose(iou3d(gpu, gpu).double().cpu(), iou3d(cpu64, cpu64), atol=tol, rtol=0)
    rng = random.Random(13)
    scores = [rng.random() for _ in boxes]
    keep = rotated_nms(cpu64.cuda(), torch.tensor(scores, dtype=torch.float64).cuda(), 0.3, 100, 40)
    assert keep.device.type == "cuda"
    assert keep.cpu().tolist() == ref_nms(boxes, scores, 0.3, 100, 40)
