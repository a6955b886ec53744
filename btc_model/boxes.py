"""Rotated box overlaps (BEV and 3-D) and NMS in torch, on any device, for LiDAR boxes (x, y, z, l, w, h, yaw).

The BEV intersection area of two rotated rectangles comes from Green's theorem over the boundary of their
(convex) intersection: the edges of each box clipped to the other box (see _paired_intersection_chunk), with
no vertex sorting and a fixed amount of work per pair. Each pair is computed in the frame of its first box (centred,
axis-aligned), so float32 keeps its precision far from the sensor. Only pairs whose axis-aligned bounding
rectangles overlap are evaluated; all others are exactly 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

# Pairs evaluated at once by the clipping routine.
_PAIR_CHUNK = 1 << 16
# Candidate pairs of the bounding-rectangle sweep tested at once (bounds its temporaries).
_MASK_ELEMENTS = 1 << 22


@dataclass
class Boxes:
    """Detections or proposals of one sample: boxes (N, 7), scores (N,), labels (N,) int64, 1-based like the
    data pipeline's GT labels (label c + 1 is config.data.classes[c])."""

    boxes: Tensor
    scores: Tensor
    labels: Tensor

    def __len__(self) -> int:
        return int(self.boxes.shape[0])

    def select(self, index: Tensor) -> Boxes:
        return Boxes(self.boxes[index], self.scores[index], self.labels[index])

    def to(self, device: torch.device | str) -> Boxes:
        return Boxes(self.boxes.to(device), self.scores.to(device), self.labels.to(device))


def rotate_xy(x: Tensor, y: Tensor, angle: Tensor) -> tuple[Tensor, Tensor]:
    """(x, y) turned counter-clockwise about the origin by `angle` (radians, broadcast against x and y): a box's
    local offsets into the sensor frame, or a scan turned by its augmentation angle. Torch twin of
    btc_prep.geometry's numpy rotation."""
    c, s = torch.cos(angle), torch.sin(angle)
    return c * x - s * y, s * x + c * y


def unrotate_xy(x: Tensor, y: Tensor, angle: Tensor) -> tuple[Tensor, Tensor]:
    """The inverse of rotate_xy, (x, y) turned by -angle: sensor-frame offsets into a box's frame. Uses
    sin(angle) itself rather than sin(-angle), so it is exactly the transposed rotation."""
    c, s = torch.cos(angle), torch.sin(angle)
    return c * x + s * y, -s * x + c * y


def bev_corners(boxes: Tensor) -> Tensor:
    """(N, 7) -> (N, 4, 2) BEV corners, counter-clockwise from front-left (+l/2, +w/2)."""
    x, y, yaw = boxes[:, 0], boxes[:, 1], boxes[:, 6]
    # Built from the half sizes, not from a tensor of +-0.5: that would be a host -> device copy per call.
    hl, hw = boxes[:, 3] * 0.5, boxes[:, 4] * 0.5
    u = torch.stack([hl, -hl, -hl, hl], dim=1)
    v = torch.stack([hw, hw, -hw, -hw], dim=1)
    c, s = torch.cos(yaw)[:, None], torch.sin(yaw)[:, None]
    return torch.stack([x[:, None] + c * u - s * v, y[:, None] + s * u + c * v], dim=-1)


def _half_extents(boxes: Tensor) -> tuple[Tensor, Tensor]:
    c, s = torch.cos(boxes[:, 6]).abs(), torch.sin(boxes[:, 6]).abs()
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    return c * hl + s * hw, s * hl + c * hw


def overlapping_pairs(boxes_a: Tensor, boxes_b: Tensor, upper_only: bool = False) -> tuple[Tensor, Tensor]:
    """Index pairs (i, j) whose axis-aligned BEV bounding rectangles overlap with positive area.

    upper_only (for a set against itself, boxes_a is boxes_b) returns each unordered pair once, as i < j. A small margin keeps float round-off from
    dropping pairs that touch; such pairs just evaluate to a zero intersection. A sweep along x: with
    boxes_b sorted by centre x, the only candidates for box i form one contiguous run (centres within
    i's x half-extent plus the largest x half-extent in boxes_b), found by binary search.
    """
    n, m = boxes_a.shape[0], boxes_b.shape[0]
    dev = boxes_a.device
    empty = torch.zeros(0, dtype=torch.long, device=dev)
    if n == 0 or m == 0:
        return empty, empty
    ea_x, ea_y = _half_extents(boxes_a)
    eb_x, eb_y = _half_extents(boxes_b)
    margin = 1e-5 if boxes_a.dtype == torch.float32 else 1e-9
    xb, order = torch.sort(boxes_b[:, 0].contiguous())
    reach = ea_x + eb_x.max() + margin
    lo = torch.searchsorted(xb, (boxes_a[:, 0] - reach).contiguous())
    hi = torch.searchsorted(xb, (boxes_a[:, 0] + reach).contiguous(), right=True)
    if upper_only:
        # A set against itself: visit each unordered pair once, from the earlier box in x order.
        rank = torch.empty_like(order)
        rank[order] = torch.arange(m, device=dev)
        lo = torch.maximum(lo, rank + 1)
    lens = (hi - lo).clamp(min=0)
    ends = torch.cumsum(lens, 0)
    # Contiguous 1-D columns (boxes_b's in x order) make the gathers below cheap.
    xa, ya = boxes_a[:, 0].contiguous(), boxes_a[:, 1].contiguous()
    exa, eya = ea_x + margin / 2, ea_y + margin / 2
    yb, exb, eyb = boxes_b[order, 1], eb_x[order] + margin / 2, eb_y[order] + margin / 2
    # The run ends on the host in one copy: chunk bounds and the sizes of the expansions below follow from them
    # without a round trip each.
    ends_host = ends.cpu().numpy()
    out_i, out_j = [], []
    r0 = 0
    while r0 < n:
        before = int(ends_host[r0 - 1]) if r0 > 0 else 0
        r1 = min(n, max(int(np.searchsorted(ends_host, before + _MASK_ELEMENTS, side="right")), r0 + 1))
        rows = torch.arange(r0, r1, device=dev)
        seg = lens[r0:r1]
        total = int(ends_host[r1 - 1]) - before
        if total > 0:
            i = torch.repeat_interleave(rows, seg, output_size=total)
            first = ends[r0:r1] - seg - before  # where each row's run starts in the flat list
            q = (torch.repeat_interleave(lo[r0:r1] - first, seg, output_size=total)
                 + torch.arange(total, device=dev))  # positions in x order
            keep = ((xa[i] - xb[q]).abs() < exa[i] + exb[q]) & ((ya[i] - yb[q]).abs() < eya[i] + eyb[q])
            keep = torch.nonzero(keep).squeeze(1)  # one nonzero for both gathers (a bool mask is one each)
            i, j = i[keep], order[q[keep]]
            if upper_only:
                i, j = torch.minimum(i, j), torch.maximum(i, j)
            out_i.append(i)
            out_j.append(j)
        r0 = r1
    if not out_i:
        return empty, empty
    return torch.cat(out_i), torch.cat(out_j)


def _clipped_fraction(p: Tensor, r: Tensor, hx: Tensor, hy: Tensor, tol: Tensor, tol_dir: float,
                      keep_on_boundary: bool) -> Tensor:
    """Length fraction (t1 - t0) of each edge p + t r, t in [0, 1], inside the box [-hx, hx] x [-hy, hy].

    p, r: (K, 4, 2) in the box's frame; hx, hy, tol: (K, 1). An edge lying on the box's boundary line
    (parallel, within tol) counts as inside only when keep_on_boundary and it runs the same way as the
    box's own counter-clockwise edge there: such a stretch then bounds the intersection exactly once.
    """
    t0 = torch.zeros_like(p[..., 0])
    t1 = torch.ones_like(t0)
    ok = torch.ones_like(t0, dtype=torch.bool)
    norm = r.abs().amax(dim=-1)
    for k, h in ((0, hx), (1, hy)):
        pk, rk = p[..., k], r[..., k]
        par = rk.abs() <= tol_dir * norm
        safe = torch.where(par, torch.ones_like(rk), rk)
        ta, tb = (-h - pk) / safe, (h - pk) / safe
        t0 = torch.where(par, t0, torch.maximum(t0, torch.minimum(ta, tb)))
        t1 = torch.where(par, t1, torch.minimum(t1, torch.maximum(ta, tb)))
        dist = pk.abs() - h
        passes = dist < -tol
        if keep_on_boundary:
            # Counter-clockwise box: on x = +h its edge runs +y, on y = +h it runs -x (and mirrored).
            along = r[..., 1 - k] * torch.sign(pk)
            same_way = along > 0 if k == 0 else along < 0
            passes |= (dist.abs() <= tol) & same_way
        ok &= ~par | passes
    return torch.where(ok, (t1 - t0).clamp(min=0), torch.zeros_like(t0))


def _cross(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _paired_intersection_chunk(a: Tensor, b: Tensor) -> Tensor:
    """BEV intersection area of a[k] and b[k]; a, b: (K, 7).

    Green's theorem: the area of a convex region is half the sum of cross(P0, P1) over its boundary
    segments. The boundary of A n B is the part of each edge of A inside B plus the part of each edge of B
    inside A; for a convex box each such part is one sub-segment [t0, t1] of the edge (Liang-Barsky
    clipping), and its term is (t1 - t0) * cross(p, r). Everything is summed in A's frame.
    """
    eps = torch.finfo(a.dtype).eps * 64
    bx, by = unrotate_xy(b[:, 0] - a[:, 0], b[:, 1] - a[:, 1], a[:, 6])  # b's centre in a's frame
    dyaw = b[:, 6] - a[:, 6]
    zero = torch.zeros_like(bx)
    frame_a = torch.stack([zero, zero, zero, a[:, 3], a[:, 4], zero, zero], dim=1)
    pa = bev_corners(frame_a)  # (K, 4, 2), A axis-aligned at the origin
    pb = bev_corners(torch.stack([bx, by, zero, b[:, 3], b[:, 4], zero, dyaw], dim=1))
    ra = pa.roll(-1, dims=1) - pa
    rb = pb.roll(-1, dims=1) - pb
    # A's edges in B's frame.
    pa_b = torch.stack(unrotate_xy(pa[..., 0] - bx[:, None], pa[..., 1] - by[:, None], dyaw[:, None]), dim=-1)
    ra_b = torch.stack(unrotate_xy(ra[..., 0], ra[..., 1], dyaw[:, None]), dim=-1)
    scale = torch.maximum(torch.maximum(a[:, 3], a[:, 4]),
                          torch.maximum(torch.maximum(b[:, 3], b[:, 4]), bx.abs() + by.abs()))
    tol = (eps * scale)[:, None]
    frac_a = _clipped_fraction(pa_b, ra_b, (b[:, 3] / 2)[:, None], (b[:, 4] / 2)[:, None], tol, eps, True)
    frac_b = _clipped_fraction(pb, rb, (a[:, 3] / 2)[:, None], (a[:, 4] / 2)[:, None], tol, eps, False)
    area = 0.5 * ((frac_a * _cross(pa, ra)).sum(dim=1) + (frac_b * _cross(pb, rb)).sum(dim=1))
    return area.clamp(min=0)


def paired_bev_intersection(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """BEV intersection area of boxes_a[k] and boxes_b[k]; (K, 7), (K, 7) -> (K,)."""
    if boxes_a.shape != boxes_b.shape or boxes_a.dim() != 2 or boxes_a.shape[1] < 7:
        raise ValueError(f"expected two (K, 7) tensors, got {tuple(boxes_a.shape)} and {tuple(boxes_b.shape)}")
    out = boxes_a.new_zeros(boxes_a.shape[0])
    for start in range(0, boxes_a.shape[0], _PAIR_CHUNK):
        sl = slice(start, start + _PAIR_CHUNK)
        out[sl] = _paired_intersection_chunk(boxes_a[sl], boxes_b[sl])
    return out


def _check_sets(boxes_a: Tensor, boxes_b: Tensor) -> None:
    for name, t in (("boxes_a", boxes_a), ("boxes_b", boxes_b)):
        if t.dim() != 2 or t.shape[1] != 7:
            raise ValueError(f"{name} must be (N, 7) (x, y, z, l, w, h, yaw), got {tuple(t.shape)}")
    if boxes_a.dtype != boxes_b.dtype or boxes_a.device != boxes_b.device:
        raise ValueError("boxes_a and boxes_b need the same dtype and device")


def bev_intersection(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """Rotated BEV intersection areas, (N, 7) x (M, 7) -> (N, M)."""
    _check_sets(boxes_a, boxes_b)
    out = boxes_a.new_zeros(boxes_a.shape[0], boxes_b.shape[0])
    i, j = overlapping_pairs(boxes_a, boxes_b)
    out[i, j] = paired_bev_intersection(boxes_a[i], boxes_b[j])
    return out


def _iou_from(inter: Tensor, area_a: Tensor, area_b: Tensor) -> Tensor:
    union = area_a + area_b - inter
    return (inter / union.clamp(min=torch.finfo(inter.dtype).tiny)).clamp(0.0, 1.0)


def bev_iou(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """Exact rotated BEV IoU, (N, 7) x (M, 7) -> (N, M)."""
    inter = bev_intersection(boxes_a, boxes_b)
    area_a = boxes_a[:, 3] * boxes_a[:, 4]
    area_b = boxes_b[:, 3] * boxes_b[:, 4]
    return _iou_from(inter, area_a[:, None], area_b[None, :])


def _z_overlap(za: Tensor, ha: Tensor, zb: Tensor, hb: Tensor) -> Tensor:
    top = torch.minimum(za + ha / 2, zb + hb / 2)
    bottom = torch.maximum(za - ha / 2, zb - hb / 2)
    return (top - bottom).clamp(min=0)


def iou3d(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """3-D IoU = BEV intersection x vertical overlap over the union volume, (N, 7) x (M, 7) -> (N, M)."""
    inter = bev_intersection(boxes_a, boxes_b)
    inter = inter * _z_overlap(boxes_a[:, None, 2], boxes_a[:, None, 5], boxes_b[None, :, 2], boxes_b[None, :, 5])
    vol_a = boxes_a[:, 3] * boxes_a[:, 4] * boxes_a[:, 5]
    vol_b = boxes_b[:, 3] * boxes_b[:, 4] * boxes_b[:, 5]
    return _iou_from(inter, vol_a[:, None], vol_b[None, :])


def paired_bev_iou(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """Rotated BEV IoU of boxes_a[k] and boxes_b[k]; (K, 7), (K, 7) -> (K,)."""
    inter = paired_bev_intersection(boxes_a, boxes_b)
    return _iou_from(inter, boxes_a[:, 3] * boxes_a[:, 4], boxes_b[:, 3] * boxes_b[:, 4])


def paired_iou3d(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """3-D IoU of boxes_a[k] and boxes_b[k]; (K, 7), (K, 7) -> (K,)."""
    inter = paired_bev_intersection(boxes_a, boxes_b)
    inter = inter * _z_overlap(boxes_a[:, 2], boxes_a[:, 5], boxes_b[:, 2], boxes_b[:, 5])
    vol_a = boxes_a[:, 3] * boxes_a[:, 4] * boxes_a[:, 5]
    vol_b = boxes_b[:, 3] * boxes_b[:, 4] * boxes_b[:, 5]
    return _iou_from(inter, vol_a, vol_b)


def nearest_bev_rects(boxes: Tensor) -> Tensor:
    """(N, 7) -> (N, 4) axis-aligned (x1, y1, x2, y2): each box snapped to the nearer of yaw 0 and 90 deg."""
    yaw = torch.remainder(boxes[:, 6] + math.pi / 2, math.pi) - math.pi / 2  # in [-pi/2, pi/2)
    swap = yaw.abs() > math.pi / 4
    l = torch.where(swap, boxes[:, 4], boxes[:, 3])
    w = torch.where(swap, boxes[:, 3], boxes[:, 4])
    x, y = boxes[:, 0], boxes[:, 1]
    return torch.stack([x - l / 2, y - w / 2, x + l / 2, y + w / 2], dim=1)


def nearest_bev_iou(boxes_a: Tensor, boxes_b: Tensor) -> Tensor:
    """OpenPCDet's cheap matching IoU: axis-aligned IoU of nearest_bev_rects, (N, 7) x (M, 7) -> (N, M)."""
    _check_sets(boxes_a, boxes_b)
    ra, rb = nearest_bev_rects(boxes_a), nearest_bev_rects(boxes_b)
    iw = (torch.minimum(ra[:, None, 2], rb[None, :, 2]) - torch.maximum(ra[:, None, 0], rb[None, :, 0])).clamp(min=0)
    ih = (torch.minimum(ra[:, None, 3], rb[None, :, 3]) - torch.maximum(ra[:, None, 1], rb[None, :, 1])).clamp(min=0)
    area_a = (ra[:, 2] - ra[:, 0]) * (ra[:, 3] - ra[:, 1])
    area_b = (rb[:, 2] - rb[:, 0]) * (rb[:, 3] - rb[:, 1])
    return _iou_from(iw * ih, area_a[:, None], area_b[None, :])


def _iou_on_demand(device: torch.device) -> bool:
    """Whether NMS computes exact IoUs block by block, only for boxes still alive (on CPU: most rows of a dense
    proposal cluster are suppressed before their turn and cost nothing), instead of every candidate pair's at
    once (on a GPU, whose arithmetic is cheaper than a round trip to the host per block)."""
    return device.type == "cpu"


def rotated_nms(boxes: Tensor, scores: Tensor, iou_threshold: float, pre_max: int | None = None,
                post_max: int | None = None) -> Tensor:
    """Greedy NMS on exact rotated BEV IoU. Returns int64 indices into `boxes`, by decreasing score.

    Only the `pre_max` best-scoring boxes take part (ties keep input order); a box is dropped when its IoU
    with an already kept box is > iou_threshold; at most `post_max` indices are returned.
    """
    if boxes.dim() != 2 or boxes.shape[1] != 7 or scores.shape != boxes.shape[:1]:
        raise ValueError(f"expected boxes (N, 7) and scores (N,), got {tuple(boxes.shape)}, {tuple(scores.shape)}")
    order = torch.sort(scores, descending=True, stable=True).indices
    if pre_max is not None:
        order = order[:pre_max]
    k = order.shape[0]
    if k == 0:
        return order
    cand = boxes[order]
    i, j = overlapping_pairs(cand, cand, upper_only=True)
    # CSR of the candidate pairs (rows in score order) on the host, where the sequential greedy pass runs.
    perm = torch.argsort(i, stable=True)
    i, j = i[perm], j[perm]
    area = cand[:, 3] * cand[:, 4]
    on_demand = _iou_on_demand(cand.device)
    if on_demand:
        i_np, j_np = i.numpy(), j.numpy()
    else:
        over = _iou_from(paired_bev_intersection(cand[i], cand[j]), area[i], area[j]) > iou_threshold
        i_np, j_np, over_np = torch.stack([i, j, over.long()]).cpu().numpy()  # one copy to the host
        over_np = over_np.astype(bool)
    starts = np.searchsorted(i_np, np.arange(k + 1))
    limit = k if post_max is None else post_max
    alive = np.ones(k, dtype=bool)
    kept: list[int] = []
    pos, block_size = 0, 32 if on_demand else k
    # Blocks of still-alive boxes against still-alive later boxes, so that on demand the rows of boxes
    # suppressed before their turn (most of them, in dense proposal clusters) cost nothing.
    while pos < k and len(kept) < limit:
        block = np.flatnonzero(alive[pos:])[:block_size] + pos
        if block.size == 0:
            break
        pos = int(block[-1]) + 1
        block_size = min(block_size * 2, 4096) if on_demand else k
        lens = starts[block + 1] - starts[block]
        offs = np.repeat(starts[block] - np.cumsum(lens) + lens, lens) + np.arange(int(lens.sum()))
        offs = offs[alive[j_np[offs]]]
        rows, cols = i_np[offs], j_np[offs]
        if on_demand:
            ti, tj = torch.from_numpy(rows), torch.from_numpy(cols)
            hit = (_iou_from(paired_bev_intersection(cand[ti], cand[tj]), area[ti], area[tj]) > iou_threshold).numpy()
        else:
            hit = over_np[offs]
        rows, cols = rows[hit], cols[hit]
        row_starts = np.searchsorted(rows, block)
        row_ends = np.searchsorted(rows, block, side="right")
        for b, lo, hi in zip(block.tolist(), row_starts.tolist(), row_ends.tolist()):
            if not alive[b]:
                continue
            kept.append(b)
            if len(kept) >= limit:
                break
            alive[cols[lo:hi]] = False
    return order[torch.as_tensor(kept, dtype=torch.long, device=order.device)]


def classwise_nms(boxes: Tensor, scores: Tensor, labels: Tensor, iou_threshold: float,
                  pre_max: int | None = None, post_max: int | None = None) -> Tensor:
    """rotated_nms within each label separately (pre/post counts per class); indices by decreasing score."""
    # A stable sort by label lists each class's boxes in index order; the classes' bounds come from one copy
    # of the labels to the host, not from a unique and a nonzero per class.
    by_label = torch.sort(labels, stable=True).indices
    bounds = np.flatnonzero(np.diff(np.sort(labels.cpu().numpy()), prepend=np.nan, append=np.nan))
    kept = [by_label[lo:hi] for lo, hi in zip(bounds[:-1].tolist(), bounds[1:].tolist())]
    kept = [idx[rotated_nms(boxes[idx], scores[idx], iou_threshold, pre_max, post_max)] for idx in kept]
    if not kept:
        return torch.zeros(0, dtype=torch.long, device=boxes.device)
    out = torch.cat(kept)
    return out[torch.sort(scores[out], descending=True, stable=True).indices]
