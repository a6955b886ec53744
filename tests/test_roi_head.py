"""ROI head: local grid geometry, trilinear pooling, f_geo alignment, sampling / targets, losses, NMS, overfit."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from btc_model.backbone import SparseBackbone
from btc_model.boxes import Boxes, paired_iou3d
from btc_model.config import RoiConfig
from btc_model.data.voxelize import VoxelGrid, voxelize
from btc_model.fusion import max_pool_occupancy
from btc_model.roi_head import (FGEO_PADDINGS, LocalGeometry, RoiHead, RoiOutput, RoiTargets, SparseGridAggregation,
                                confidence_target, decode_residuals, encode_residuals, match_rois, subsample_rois)
from btc_model import roi_pool
from btc_model.roi_pool import GRID_SHIFTS, MapFrame, grid_shifts, local_grid_points, trilinear_sample
from btc_model.rpn import smooth_l1, wrap_angle
from btc_model.sparse import SparseConv3d, SparseTensor
from btc_model.sync_count import SyncCounter, gpu_paths

GRID = VoxelGrid((0.0, -6.4, -3.0, 12.8, 6.4, 1.0), (0.05, 0.05, 0.1))  # 40 x 256 x 256 voxels
STAGES = (4, 8, 8, 8)
GT = torch.tensor([[5.0, 1.2, -1.0, 3.9, 1.6, 1.5, 0.3], [9.0, -2.5, -1.1, 4.2, 1.7, 1.6, -1.2]])
CENTRE = GRID_SHIFTS.index((0, 0, 0))


pytestmark = pytest.mark.usefixtures("torch_one_thread")


def box_points(boxes: torch.Tensor, per_box: int, generator: torch.Generator) -> torch.Tensor:
    """Uniform points inside each box (x, y, z, intensity 1)."""
    out = []
    for b in boxes:
        p = (torch.rand(per_box, 3, generator=generator) - 0.5) * b[3:6]
        c, s = torch.cos(b[6]), torch.sin(b[6])
        out.append(torch.stack([c * p[:, 0] - s * p[:, 1] + b[0], s * p[:, 0] + c * p[:, 1] + b[1],
                                p[:, 2] + b[2], torch.ones(per_box)], dim=1))
    return torch.cat(out)


def scene_voxels(points: torch.Tensor) -> SparseTensor:
    v = voxelize(points.numpy(), GRID)
    coords = np.concatenate([np.zeros((len(v.coords), 1), np.int32), v.coords], axis=1)
    return SparseTensor(torch.from_numpy(v.features), torch.from_numpy(coords), GRID.spatial_shape, 1)


def occupancy_map(points: torch.Tensor, generator: torch.Generator) -> SparseTensor:
    """A P(O_S)_perp-like (probability, 1) map at the voxels of `points`."""
    v = voxelize(points.numpy(), GRID)
    coords = np.concatenate([np.zeros((len(v.coords), 1), np.int32), v.coords], axis=1)
    prob = torch.rand(len(coords), generator=generator)
    return SparseTensor(torch.stack([prob, torch.ones_like(prob)], dim=1), torch.from_numpy(coords),
                        GRID.spatial_shape, 1)


def box_iou_for_shift(t: float) -> float:
    """Shift along l of a 4 m box that gives 3-D IoU t with the original: (4 - d) / (4 + d) = t."""
    return 4.0 * (1 - t) / (1 + t)


# ------------------------------------------------------------------------------------------ geometry


def test_local_grid_axis_aligned_hand_worked():
    roi = torch.tensor([[10.0, 5.0, -1.0, 4.0, 2.0, 1.5, 0.0]], dtype=torch.float64)
    pts = local_grid_points(roi, (12, 4, 2), 0.25, 1.05)
    assert pts.shape == (1, 27, 2, 4, 12, 3)
    centre = pts[0, CENTRE]
    # Grid of 1.05 x (4, 2, 1.5) = 4.2 x 2.1 x 1.575 m: cells 0.35 x 0.525 x 0.7875 m.
    torch.testing.assert_close(centre[0, 0, 0], torch.tensor([8.075, 4.2125, -1.39375], dtype=torch.float64))
    torch.testing.assert_close(centre[1, 3, 11], torch.tensor([11.925, 5.7875, -0.60625], dtype=torch.float64))
    torch.testing.assert_close(centre[0, 0, 1] - centre[0, 0, 0], torch.tensor([0.35, 0, 0], dtype=torch.float64))
    # Outer corners of the grid: extreme cell centres -/+ half a cell = the 4.2 x 2.1 x 1.575 box.
    half = torch.tensor([0.175, 0.2625, 0.39375], dtype=torch.float64)
    torch.testing.assert_close(centre[0, 0, 0] - half, torch.tensor([7.9, 3.95, -1.7875], dtype=torch.float64))
    torch.testing.assert_close(centre[1, 3, 11] + half, torch.tensor([12.1, 6.05, -0.2125], dtype=torch.float64))
    # Shift (+1, -1, +1): centre moves by (+0.25 l, -0.25 w, +0.25 h) = (+1, -0.5, +0.375).
    shifted = pts[0, GRID_SHIFTS.index((1, -1, 1))]
    torch.testing.assert_close(shifted.reshape(-1, 3).mean(dim=0),
                               torch.tensor([11.0, 4.5, -0.625], dtype=torch.float64))
    torch.testing.assert_close(shifted - centre, torch.tensor([1.0, -0.5, 0.375], dtype=torch.float64).expand_as(centre))


def test_local_grid_rotated_90_degrees():
    roi = torch.tensor([[10.0, 5.0, -1.0, 4.0, 2.0, 1.5, math.pi / 2]], dtype=torch.float64)
    pts = local_grid_points(roi, (12, 4, 2), 0.25, 1.05)[0]
    # Local x (heading, length) is world +y; local y (width) is world -x.
    torch.testing.assert_close(pts[CENTRE, 0, 0, 0], torch.tensor([10.7875, 3.075, -1.39375], dtype=torch.float64))
    torch.testing.assert_close(pts[CENTRE, 0, 0, 11], torch.tensor([10.7875, 6.925, -1.39375], dtype=torch.float64))
    torch.testing.assert_close(pts[CENTRE, 0, 3, 0], torch.tensor([9.2125, 3.075, -1.39375], dtype=torch.float64))
    for shift, centre in (((1, 0, 0), (10.0, 6.0, -1.0)), ((0, 1, 0), (9.5, 5.0, -1.0)),
                          ((-1, -1, -1), (10.5, 4.0, -1.375))):
        grid = pts[GRID_SHIFTS.index(shift)].reshape(-1, 3)
        torch.testing.assert_close(grid.mean(dim=0), torch.tensor(centre, dtype=torch.float64))


def test_grid_shifts_run_i_fastest_and_k_slowest():
    assert GRID_SHIFTS == tuple((i, j, k) for k, j, i in itertools.product((-1, 0, 1), repeat=3))
    assert torch.equal(grid_shifts(torch.float64, torch.device("cpu")), torch.tensor(GRID_SHIFTS, dtype=torch.float64))


def test_map_frame_after_psi_convs_hand_worked():
    frame = MapFrame.after_convs(VoxelGrid((0.0, -40.0, -3.0, 70.4, 40.0, 1.0), (0.05, 0.05, 0.1)), FGEO_PADDINGS)
    # x / y (padding 1 at every stage): stage-4 cell o is centred on voxel 8 o; z (paddings 1, 1, 0): cell 0
    # reads stage-3 cells 0..2 -> stage-3 cell 1 -> stage-2 cell 2 -> voxel 4, centre 4.5 voxels up.
    np.testing.assert_allclose(frame.origin, (0.025, -39.975, -2.55))
    np.testing.assert_allclose(frame.step, (0.4, 0.4, 0.8))


def test_trilinear_matches_dense_grid_sample():
    g = torch.Generator().manual_seed(3)
    shape, c = (4, 6, 5), 3
    dense_mask = torch.rand(2, *shape, generator=g) < 0.4
    idx = torch.nonzero(dense_mask).to(torch.int32)
    feats = torch.randn(len(idx), c, generator=g, dtype=torch.float64)
    source = SparseTensor(feats, idx, shape, 2)
    frame = MapFrame((1.0, -2.0, 0.5), (0.4, 0.3, 0.8))
    origin, step = torch.tensor(frame.origin, dtype=torch.float64), torch.tensor(frame.step, dtype=torch.float64)
    size_xyz = torch.tensor([5.0, 6.0, 4.0], dtype=torch.float64)
    u = torch.rand(400, 3, generator=g, dtype=torch.float64) * (size_xyz + 3) - 1.5  # incl. beyond the edges
    u = torch.cat([u, torch.tensor([[2.0, 3.0, 1.0], [-5.0, 0.0, 0.0], [40.0, 2.0, 2.0]], dtype=torch.float64)])
    points = origin + u * step
    batch = torch.randint(0, 2, (len(points),), generator=g)
    got = trilinear_sample(source, frame, points, batch)
    dense = source.dense()
    ref = torch.empty_like(got)
    for b in range(2):
        sel = batch == b
        norm = 2 * u[sel] / (size_xyz - 1) - 1
        ref[sel] = F.grid_sample(dense[b:b + 1], norm.view(1, 1, 1, -1, 3), mode="bilinear", padding_mode="zeros",
                                 align_corners=True).view(c, -1).T
    torch.testing.assert_close(got, ref)
    # A cell centre reads that cell exactly; far outside reads zeros.
    at = dense[batch[-3], :, 1, 3, 2]
    torch.testing.assert_close(got[-3], at)
    assert torch.all(got[-2:] == 0)
    # Gradient in the features equals that of the dense reference.
    torch.autograd.gradcheck(lambda f: trilinear_sample(SparseTensor(f, idx, shape, 2), frame, points[:40],
                                                        batch[:40]), (feats.clone().requires_grad_(),))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("threads", [1, 2])
def test_weighted_gather_kernels_give_the_torch_loops_bits(monkeypatch, dtype, threads):
    """The CPU kernels of trilinear pooling against the corner-by-corner torch loop (what other devices run):
    the same output and table gradient bit for bit, with absent corners (-1), repeated rows and all-absent
    points, on one thread and split by channel halves on two."""
    g = torch.Generator().manual_seed(8)
    table = torch.randn(50, 7, generator=g, dtype=dtype)
    rows = torch.randint(-1, 50, (300, 8), generator=g)
    rows[rows % 3 == 0] = -1
    rows[:5] = -1
    weights = torch.rand(300, 8, generator=g, dtype=dtype)
    grad = torch.randn(300, 7, generator=g, dtype=dtype)

    def run() -> tuple[torch.Tensor, torch.Tensor]:
        t = table.clone().requires_grad_()
        out = roi_pool._WeightedGather.apply(t, rows, weights)
        out.backward(grad)
        return out.detach(), t.grad

    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
    fast = run()
    monkeypatch.setattr(roi_pool, "uses_numba_kernels", lambda tensor: False)
    slow = run()
    assert torch.equal(fast[0], slow[0]) and torch.equal(fast[1], slow[1])
    assert torch.all(fast[0][:5] == 0) and fast[1].abs().sum() > 0


def test_trilinear_pooling_on_the_gpu_ops_never_waits():
    """The torch lookup and gather, forward and backward, take no data-dependent size and copy no constant."""
    source, frame, points, batch = _random_map(torch.Generator().manual_seed(11), torch.float32)
    features = source.features.clone().requires_grad_()
    source = SparseTensor(features, source.indices, source.spatial_shape, source.batch_size)
    with gpu_paths(), SyncCounter() as counter:
        trilinear_sample(source, frame, points, batch).sum().backward()
    assert counter.total == 0, dict(counter.sites)
    assert features.grad.abs().sum() > 0


def _random_map(g: torch.Generator, dtype: torch.dtype) -> tuple[SparseTensor, MapFrame, torch.Tensor, torch.Tensor]:
    """A 2-sample sparse map with some all-zero sites, and points in and around its grid (KITTI-like coordinates)."""
    shape = (5, 40, 36)
    idx = torch.nonzero(torch.rand(2, *shape, generator=g) < 0.3).to(torch.int32)
    feats = torch.relu(torch.randn(len(idx), 6, generator=g, dtype=dtype))
    feats[::7] = 0
    frame = MapFrame((0.025, -39.975, -2.55), (0.2, 0.2, 0.8))
    extent = torch.tensor([36 * 0.2, 40 * 0.2, 5 * 0.8], dtype=dtype)
    points = torch.rand(5000, 3, generator=g, dtype=dtype) * (extent + 1.0) + torch.tensor(frame.origin, dtype=dtype) - 0.5
    return SparseTensor(feats, idx, shape, 2), frame, points, torch.randint(0, 2, (5000,), generator=g)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_corner_lookup_kernel_gives_the_torch_lookups_bits(monkeypatch, dtype):
    """The CPU corner kernel (dense site table) against the binary search in torch: same rows, same weights."""
    source, frame, points, batch = _random_map(torch.Generator().manual_seed(9), dtype)
    for threads in (1, 2):
        monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
        fast = roi_pool._corners(source, frame, points, batch)
        with monkeypatch.context() as m:
            m.setattr(roi_pool, "uses_numba_kernels", lambda tensor: False)
            slow = roi_pool._corners(source, frame, points, batch)
        assert torch.equal(fast[0], slow[0]) and torch.equal(fast[1], slow[1])
        assert 0 < int((fast[0] >= 0).sum()) < fast[0].numel()


@pytest.mark.parametrize("threads", [1, 2])
def test_trilinear_nonzero_rows_are_the_nonzero_rows_of_trilinear(monkeypatch, threads):
    """trilinear_sample_nonzero = trilinear_sample's rows that are not all zero, and their indices, with the
    same bits and the same feature gradient (CPU kernel and torch ops)."""
    source, frame, points, batch = _random_map(torch.Generator().manual_seed(10), torch.float32)
    monkeypatch.setattr(torch, "get_num_threads", lambda: threads)
    feats = source.features.clone().requires_grad_()
    full = trilinear_sample(source.replace_feature(feats), frame, points, batch)
    keep = torch.nonzero((full != 0).any(dim=1), as_tuple=True)[0]
    grad = torch.randn(len(keep), full.shape[1], generator=torch.Generator().manual_seed(11))
    (want,) = torch.autograd.grad(full[keep], feats, grad)
    assert 0 < len(keep) < len(points)
    for kernel in (True, False):
        monkeypatch.setattr(roi_pool, "uses_numba_kernels", lambda tensor: kernel)
        rows, got_keep = roi_pool.trilinear_sample_nonzero(source.replace_feature(feats), frame, points, batch)
        (got,) = torch.autograd.grad(rows, feats, grad)
        assert torch.equal(got_keep, keep) and torch.equal(rows, full[keep].detach()) and torch.equal(got, want)


# --------------------------------------------------------------------------------------------- f_geo


@pytest.mark.parametrize("layout", ["paper", "released"])
def test_fgeo_sites_line_up_with_gathered_dense_values(layout):
    g = torch.Generator().manual_seed(1)
    torch.manual_seed(1)
    points = box_points(GT, 800, g)
    backbone = SparseBackbone(GRID, 4, STAGES, 16, ())
    stages = backbone(scene_voxels(points)).stages
    occ_points = box_points(torch.tensor([[7.0, 4.0, -1.0, 3.0, 1.5, 1.5, 0.0]]), 300, g)
    occupancy = occupancy_map(torch.cat([points[::7], occ_points]), g)
    geo = LocalGeometry(STAGES, 12, fuse_occupancy=True, layout=layout)
    combined = geo.combine(stages, occupancy)
    if layout == "paper":
        base = stages[2]
        parts = [geo.from_stage2(stages[1]), base, geo.from_stage4(stages[3])]
        pooled = max_pool_occupancy(occupancy, FGEO_PADDINGS[:2])
    else:
        base = stages[3]
        parts = [geo.from_stage2(stages[1]), geo.from_stage3(stages[2]), base]
        pooled = max_pool_occupancy(occupancy, FGEO_PADDINGS)
    # The strided / inverse branches reuse Psi's rulebooks: exactly the base stage's sites, in its order.
    for part in parts:
        assert torch.equal(part.indices, base.indices)
    want_sites = {tuple(r) for r in base.indices.tolist()} | {tuple(r) for r in pooled.indices.tolist()}
    assert {tuple(r) for r in combined.indices.tolist()} == want_sites
    assert len(want_sites) > base.num_sites  # the occupancy-only box adds sites
    idx = combined.indices.long()
    blocks = torch.split(combined.features, [8, 8, 8, 2], dim=1)
    for block, part in zip(blocks, parts + [pooled]):
        dense = part.dense()
        torch.testing.assert_close(block, dense[idx[:, 0], :, idx[:, 1], idx[:, 2], idx[:, 3]])
    out = geo(stages, occupancy)
    assert out.features.shape[1] == 12
    if layout == "released":
        assert out.features.shape[0] == combined.num_sites and torch.equal(out.indices, combined.indices)
    else:
        # The z-only window: same (b, y, x) columns, z from 11 stage-3 cells (40 voxels and the empty top cell)
        # to 5, as App. D's 400 x 352 x 5 on KITTI.
        assert combined.spatial_shape == (11, 64, 64) and out.spatial_shape == (5, 64, 64)
        columns = {(b, y, x) for b, _, y, x in combined.indices.tolist()}
        assert {(b, y, x) for b, _, y, x in out.indices.tolist()} == columns
        want = {(b, o, y, x) for b, z, y, x in combined.indices.tolist() for o in range(5) if 2 * o <= z <= 2 * o + 2}
        assert {tuple(r) for r in out.indices.tolist()} == want
    with pytest.raises(ValueError, match="occupancy"):
        geo.combine(stages, None)
    with pytest.raises(ValueError, match="layout"):
        LocalGeometry(STAGES, 12, layout="stride4")


def test_map_frame_of_the_paper_fgeo_hand_worked():
    grid = VoxelGrid((0.0, -40.0, -3.0, 70.4, 40.0, 1.0), (0.05, 0.05, 0.1))
    frame = LocalGeometry((16, 32, 64, 64), 8, layout="paper").map_frame(grid)
    # x / y: two padding-1 windows, cell o centred on voxel 4 o (+0.5). z: stage-3 cell c is centred on voxel
    # 4 c + 0.5 (as x / y); the z-only window (kernel 3, no padding) centres output o on stage-3 cell 2 o + 1,
    # so voxel 8 o + 4 + 0.5.
    np.testing.assert_allclose(frame.origin, (0.025, -39.975, -3.0 + 4.5 * 0.1))
    np.testing.assert_allclose(frame.step, (0.2, 0.2, 0.8))
    released = LocalGeometry((16, 32, 64, 64), 8, layout="released").map_frame(grid)
    assert released == MapFrame.after_convs(grid, FGEO_PADDINGS)


def test_sparse_aggregation_equals_masked_dense_convs():
    """Sparse aggregation = dense convs in which every layer's output is zeroed outside the sites a sparse conv
    creates (windows holding an active input); BatchNorm in eval mode with non-trivial running statistics.
    Grids with no active cell give zeros."""
    g = torch.Generator().manual_seed(5)
    c = 6
    agg = SparseGridAggregation(c, (2, 4, 12), (2, 2, 3)).double()
    with torch.no_grad():
        for m in agg.modules():
            if isinstance(m, torch.nn.BatchNorm1d):
                m.running_mean.copy_(torch.randn(c, generator=g, dtype=torch.float64) * 0.2)
                m.running_var.copy_(torch.rand(c, generator=g, dtype=torch.float64) + 0.5)
                m.weight.copy_(torch.rand(c, generator=g, dtype=torch.float64) + 0.5)
                m.bias.copy_(torch.randn(c, generator=g, dtype=torch.float64) * 0.3)
    agg.eval()
    cells = torch.randn(9, c, 2, 4, 12, generator=g, dtype=torch.float64)
    keep = torch.rand(9, 1, 2, 4, 12, generator=g) < 0.15
    keep[3] = False  # an all-empty grid
    keep[5] = False
    keep[5, 0, 1, 3, 11] = True  # a grid with one active corner cell
    cells = cells * keep
    got = agg(cells)

    convs = [m for m in agg.layers if isinstance(m, SparseConv3d)]
    norms = [m for m in agg.layers if isinstance(m, torch.nn.BatchNorm1d)]
    x, mask = cells, keep.double()
    for conv, bn in zip(convs, norms):
        mask = (F.max_pool3d(mask, conv.kernel_size, conv.stride, conv.padding) > 0).double()
        y = F.conv3d(x, conv.weight.permute(4, 3, 0, 1, 2), None, conv.stride, conv.padding)
        y = F.batch_norm(y, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)
        x = F.relu(y) * mask
    torch.testing.assert_close(got, x.flatten(1))
    assert torch.all(got[3] == 0) and got[5].abs().sum() > 0


# --------------------------------------------------------------------------------- targets, coding


def _shifted(ts: list[float], label: int = 1) -> Boxes:
    base = torch.tensor([0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0])
    boxes = base.repeat(len(ts), 1)
    boxes[:, 0] = torch.tensor([box_iou_for_shift(t) if t > 0 else 20.0 for t in ts])
    return Boxes(boxes, torch.linspace(0.9, 0.1, len(ts)), torch.full((len(ts),), label, dtype=torch.long))


def test_targets_on_hand_made_boxes():
    gt = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    props = _shifted([0.8, 0.5, 0.2])
    iou, assigned = match_rois(props.boxes, props.labels, gt, torch.tensor([1]))
    torch.testing.assert_close(iou, torch.tensor([0.8, 0.5, 0.2]))
    assert assigned.tolist() == [0, 0, 0]
    torch.testing.assert_close(confidence_target(iou, 0.25, 0.75), torch.tensor([1.0, 0.5, 0.0]))
    other_class = match_rois(props.boxes, torch.full((3,), 2), gt, torch.tensor([1]))[0]
    assert torch.all(other_class == 0)
    # 3 fg, 5 hard bg, 4 easy bg proposals, plus the GT added as a proposal (fg, IoU 1).
    props = _shifted([0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.15, 0.05, 0.0, 0.0, 0.0])
    settings = RoiConfig(rois_per_image=10, fg_ratio=0.5, hard_bg_ratio=0.8, channels=4, shared_fc=(8,),
                         branch_fc=(8,))
    head = RoiHead(GRID, STAGES, False, settings)
    sampled, targets = head.sample([props], [gt], [torch.tensor([1])], torch.Generator().manual_seed(0))
    ious = targets.ious
    assert len(sampled[0]) == 10 and ious.shape == (10,)
    assert int((ious >= 0.55).sum()) == 4  # min(round(0.5 * 10), 3 + 1)
    assert int(((ious >= 0.1) & (ious < 0.55)).sum()) == 4  # min(int(6 * 0.8), 5)
    assert int((ious < 0.1).sum()) == 2
    assert torch.equal(targets.reg_mask, ious >= 0.55)
    torch.testing.assert_close(targets.confidence, (2 * ious - 0.5).clamp(0, 1))
    torch.testing.assert_close(targets.ious, paired_iou3d(sampled[0].boxes, targets.gt_boxes))
    torch.testing.assert_close(decode_residuals(targets.residuals, sampled[0].boxes), targets.gt_boxes)
    # Without the GT added: 3 fg, then 7 bg = all 5 hard (fewer than int(7 * 0.8)) + 2 easy.
    head.settings = dataclasses.replace(head.settings, add_gt_boxes=False)
    _, targets = head.sample([props], [gt], [torch.tensor([1])], torch.Generator().manual_seed(0))
    assert [int((targets.ious >= 0.55).sum()), int(((targets.ious >= 0.1) & (targets.ious < 0.55)).sum()),
            int((targets.ious < 0.1).sum())] == [3, 5, 2]
    # Only foreground: drawn with replacement up to rois_per_image; a frame without GT: all background.
    only_fg = subsample_rois(torch.tensor([0.9, 0.6]), settings, torch.Generator().manual_seed(0))
    assert len(only_fg) == 10 and set(only_fg.tolist()) <= {0, 1}
    _, targets = head.sample([props], [torch.zeros(0, 7)], [torch.zeros(0, dtype=torch.long)])
    assert torch.all(targets.ious == 0) and not targets.reg_mask.any() and torch.all(targets.residuals == 0)


def _roi_head_waits(counter: SyncCounter) -> int:
    return sum(n for (_, site), n in counter.sites.items() if site.startswith("btc_model/roi_head.py:"))


def test_sampling_a_batch_copies_once_each_way():
    """A batch's IoUs go to the sampler on the host in one copy, the kept indices back in one; the rest of the
    batch's waits are the IoUs' own (boxes.py)."""
    gt = torch.tensor([[0.0, 0.0, 0.0, 4.0, 2.0, 1.5, 0.0]])
    props = [_shifted([0.8, 0.5, 0.2, 0.0]), _shifted([0.7, 0.3])]
    head = RoiHead(GRID, STAGES, False, RoiConfig(rois_per_image=6, channels=4, shared_fc=(8,), branch_fc=(8,)))
    labels = torch.tensor([1])
    with gpu_paths(), SyncCounter() as counter:
        sampled, _ = head.sample(props, [gt, gt], [labels, labels], torch.Generator().manual_seed(0))
    assert _roi_head_waits(counter) == 2, dict(counter.sites)
    assert [len(s) for s in sampled] == [6, 6]


def test_residual_round_trip_and_hand_value():
    g = torch.Generator().manual_seed(5)
    rois = torch.cat([torch.randn(50, 3, generator=g) * 10, torch.rand(50, 3, generator=g) * 3 + 0.5,
                      (torch.rand(50, 1, generator=g) * 2 - 1) * math.pi], dim=1).double()
    gt = rois + torch.cat([torch.randn(50, 3, generator=g), torch.randn(50, 3, generator=g) * 0.1,
                           (torch.rand(50, 1, generator=g) * 2 - 1) * math.pi], dim=1).double()
    back = decode_residuals(encode_residuals(gt, rois), rois)
    torch.testing.assert_close(back[:, :6], gt[:, :6])
    turn = wrap_angle(back[:, 6] - gt[:, 6]).abs()
    same_way = wrap_angle(gt[:, 6] - rois[:, 6]).abs() < math.pi / 2
    assert same_way.any() and (~same_way).any()
    assert torch.all(turn[same_way] < 1e-9) and torch.all((turn[~same_way] - math.pi).abs() < 1e-9)
    # RoI facing +y at the origin, GT 1 m further along +y, turned by pi + 0.1: x_r = 1 / d_p, heading 0.1.
    roi = torch.tensor([[0.0, 0.0, 0.0, 4.0, 3.0, 2.0, math.pi / 2]], dtype=torch.float64)
    target = torch.tensor([[0.0, 1.0, 0.5, 4.0, 3.0, 1.0, math.pi / 2 + math.pi + 0.1]], dtype=torch.float64)
    code = encode_residuals(target, roi)[0]
    torch.testing.assert_close(code, torch.tensor([0.2, 0.0, 0.25, 0.0, 0.0, math.log(0.5), 0.1], dtype=torch.float64))


def test_loss_against_hand_computation():
    head = RoiHead(GRID, STAGES, False, RoiConfig(channels=4, shared_fc=(8,), branch_fc=(8,)))
    rois = torch.tensor([[0.0, 0, 0, 4, 2, 1.5, 0]] * 3)
    output = RoiOutput(rois, torch.ones(3, dtype=torch.long), torch.ones(3), torch.zeros(3, dtype=torch.long),
                       torch.tensor([0.5, -1.0, 2.0]), torch.tensor([[0.05, 0, 0, 0, 0, 0, 0.5]] * 3), 1)
    targets = RoiTargets(torch.tensor([0.8, 0.5, 0.1]), rois.clone(), torch.tensor([1.0, 0.5, 0.0]),
                         torch.zeros(3, 7), torch.tensor([True, False, False]))
    terms = head.loss(output, targets)
    sig = lambda v: 1 / (1 + math.exp(-v))
    bce = -(math.log(sig(0.5)) + 0.5 * math.log(sig(-1.0)) + 0.5 * math.log(1 - sig(-1.0)) + math.log(1 - sig(2.0)))
    beta = 1 / 9
    reg = 0.5 * 0.05 ** 2 / beta + (0.5 - 0.5 * beta)  # only the first RoI regresses
    assert terms["roi_cls"].item() == pytest.approx(bce / 3, rel=1e-6)
    assert terms["roi_reg"].item() == pytest.approx(reg / 3, rel=1e-6)
    assert terms["roi"].item() == pytest.approx((bce + reg) / 3, rel=1e-6)
    assert smooth_l1(torch.tensor(0.05), beta).item() == pytest.approx(0.5 * 0.05 ** 2 / beta)


def test_post_processing_keeps_best_per_class():
    head = RoiHead(GRID, STAGES, False, RoiConfig(score_threshold=0.1, nms_iou_threshold=0.1, channels=4,
                                                  shared_fc=(8,), branch_fc=(8,)))
    rois = torch.tensor([[0.0, 0, 0, 4, 2, 1.5, 0], [0.3, 0.1, 0, 4, 2, 1.5, 0.05], [0.1, 0, 0, 4, 2, 1.5, 0],
                         [6.0, 0, 0, 4, 2, 1.5, 0], [0.0, 0, 0, 4, 2, 1.5, 0]])
    labels = torch.tensor([1, 1, 2, 1, 1])
    conf = torch.logit(torch.tensor([0.6, 0.9, 0.5, 0.3, 0.05]))
    residuals = torch.zeros(5, 7)
    residuals[3, 0] = 0.5 / math.sqrt(20.0)  # moves RoI 3 by +0.5 m along its heading
    output = RoiOutput(rois, labels, torch.ones(5), torch.tensor([0, 0, 0, 0, 1]), conf, residuals, 2)
    with gpu_paths(), SyncCounter() as counter:
        dets = head.detections(output)
    assert _roi_head_waits(counter) == 1, dict(counter.sites)  # the per-sample counts, read together
    assert len(dets) == 2 and len(dets[1]) == 0  # sample 1's only box is below the score threshold
    torch.testing.assert_close(dets[0].scores, torch.tensor([0.9, 0.5, 0.3]))
    assert dets[0].labels.tolist() == [1, 2, 1]
    torch.testing.assert_close(dets[0].boxes[0], rois[1])
    torch.testing.assert_close(dets[0].boxes[2], torch.tensor([6.5, 0, 0, 4, 2, 1.5, 0]))


# ------------------------------------------------------------------------------------ end to end


def test_gradients_reach_backbone_stages():
    """With the paper's defaults (paper f_geo, sparse aggregation, point branches on raw and occupancy points)
    the ROI loss reaches every backbone stage and every head part."""
    g = torch.Generator().manual_seed(2)
    torch.manual_seed(2)
    points = box_points(GT, 600, g)
    occupancy = occupancy_map(points[::3], g)
    backbone = SparseBackbone(GRID, 4, STAGES, 16, (1,))
    features = backbone(scene_voxels(points), occupancy)
    head = RoiHead(GRID, STAGES, True, RoiConfig(rois_per_image=16, channels=8, shared_fc=(16,), branch_fc=(8,)))
    props = [Boxes(GT + torch.randn(2, 7, generator=g) * 0.2, torch.ones(2), torch.ones(2, dtype=torch.long))]
    sampled, targets = head.sample(props, [GT], [torch.ones(2, dtype=torch.long)], g)
    assert isinstance(head.aggregate, SparseGridAggregation) and head.occupancy_points is not None
    output = head(features, occupancy, sampled, [points])
    assert output.confidence.shape == (16,) and output.residuals.shape == (16, 7)
    terms = head.loss(output, targets)
    assert terms["roi_reg"] > 0
    terms["roi"].backward()
    for name in ("layer1", "down", "blocks"):
        grads = [p.grad for p in getattr(backbone, name).parameters()]
        assert all(gr is not None and gr.abs().sum() > 0 for gr in grads), name
    for part in (head.geometry, head.aggregate, head.raw_points, head.occupancy_points):
        assert all(p.grad is not None for p in part.parameters())


def test_sparse_pooling_reads_only_nonzero_cells_with_the_same_bits():
    """RoiHead.pool_and_aggregate (sparse: trilinear_sample_nonzero -> from_active) equals aggregating the
    pooled (N * 27, C, gz, gy, gx) volume, in value and in the f_geo gradient, bit for bit."""
    g = torch.Generator().manual_seed(4)
    torch.manual_seed(4)
    points = box_points(GT, 600, g)
    occupancy = occupancy_map(points[::3], g)
    features = SparseBackbone(GRID, 4, STAGES, 16, (1,))(scene_voxels(points), occupancy)
    head = RoiHead(GRID, STAGES, True, RoiConfig(channels=8))
    fgeo = head.geometry(features.stages, occupancy)
    leaf = fgeo.features.detach().requires_grad_()
    fgeo = fgeo.replace_feature(leaf)
    rois = torch.cat([GT + torch.randn(2, 7, generator=g) * 0.3, GT + torch.tensor([8.0, 0, 0, 0, 0, 0, 0])])
    batch = torch.zeros(4, dtype=torch.long)
    grad = torch.randn(4 * 27, 8, generator=g)
    got = head.pool_and_aggregate(fgeo, rois, batch)
    (got_grad,) = torch.autograd.grad(got, leaf, grad)
    want = head.aggregate(head.pool(fgeo, rois, batch))
    (want_grad,) = torch.autograd.grad(want, leaf, grad)
    assert torch.equal(got, want) and torch.equal(got_grad, want_grad)
    assert got[:54].abs().sum() > 0 and torch.all(got[54:] == 0)  # the far RoIs' grids see no site


@pytest.mark.slow
@pytest.mark.parametrize("layout, point_branches, aggregation",
                         [("paper", False, "dense"), ("released", False, "dense"), ("paper", True, "dense"),
                          ("paper", False, "sparse")])
def test_overfit_refines_jittered_proposals(layout, point_branches, aggregation):
    """Fixed random stage features of a scene with 2 GT cars; the head trains on freshly jittered proposals
    (centre and heading noise) and then refines unseen jittered proposals towards the GT. With the point
    branches the raw points join in."""
    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    points = box_points(GT, 1500, g)
    with torch.no_grad():
        stages = SparseBackbone(GRID, 4, STAGES, 16, ())(scene_voxels(points))
    head = RoiHead(GRID, STAGES, False, RoiConfig(rois_per_image=16, score_threshold=0.0, channels=16,
                                                  shared_fc=(128,), branch_fc=(32,), dropout=0.0, fgeo_layout=layout,
                                                  point_branches=point_branches, aggregation=aggregation))
    assert (head.raw_points is not None) == point_branches and head.occupancy_points is None
    for m in head.modules():
        if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
            m.momentum = 0.3  # running statistics must settle within the few steps
    labels = torch.ones(2, dtype=torch.long)
    sigma = torch.tensor([0.5, 0.3, 0.1, 0.0, 0.0, 0.0, 0.15])

    def jitter(n: int) -> Boxes:
        boxes = GT.repeat(n, 1) + torch.randn(2 * n, 7, generator=g) * sigma
        return Boxes(boxes, torch.ones(2 * n), torch.ones(2 * n, dtype=torch.long))

    optimiser = torch.optim.Adam(head.parameters(), lr=3e-3)
    for _ in range(60):
        sampled, targets = head.sample([jitter(8)], [GT], [labels], g)
        loss = head.loss(head(stages, None, sampled, [points]), targets)["roi"]
        optimiser.zero_grad()
        loss.backward()
        optimiser.step()
    head.eval()
    test = jitter(20)
    with torch.no_grad():
        output = head(stages, None, [test], [points])
    matched = GT[torch.arange(40) % 2]
    before = paired_iou3d(test.boxes, matched).mean().item()
    after = paired_iou3d(decode_residuals(output.residuals, output.rois), matched).mean().item()
    assert after > before + 0.05, (before, after)
    if point_branches:
        with pytest.raises(ValueError, match="raw points"):
            head(stages, None, [test])
