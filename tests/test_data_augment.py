"""Augmentations and voxelization against brute-force references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from btc_model.data.augment import (ObjectBank, SamplerConfig, bev_overlap, flip_x, occlusion_merge, rotate,
                                    sample_ground_truth, scale)
from btc_model.data.scene import Scene
from btc_model.data.voxelize import VoxelGrid, voxelize
from btc_prep.geometry import box_corners, points_in_boxes


def _segments_cross(p1, p2, q1, q2):
    def orient(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    return orient(p1, p2, q1) * orient(p1, p2, q2) <= 0 and orient(q1, q2, p1) * orient(q1, q2, p2) <= 0


def _point_in_quad(p, quad):
    signs = [np.sign((quad[(i + 1) % 4][0] - quad[i][0]) * (p[1] - quad[i][1])
                     - (quad[(i + 1) % 4][1] - quad[i][1]) * (p[0] - quad[i][0])) for i in range(4)]
    return all(s >= 0 for s in signs) or all(s <= 0 for s in signs)


def _overlap_brute(a, b):
    qa, qb = box_corners(a[None])[0, :4, :2], box_corners(b[None])[0, :4, :2]
    if any(_point_in_quad(p, qb) for p in qa) or any(_point_in_quad(p, qa) for p in qb):
        return True
    return any(_segments_cross(qa[i], qa[(i + 1) % 4], qb[j], qb[(j + 1) % 4]) for i in range(4) for j in range(4))


def test_bev_overlap_against_brute_force():
    rng = np.random.default_rng(0)
    boxes = np.column_stack([rng.uniform(-6, 6, (60, 2)), np.zeros(60), rng.uniform(0.3, 4, (60, 3)),
                             rng.uniform(-np.pi, np.pi, 60)])
    got = bev_overlap(boxes, boxes)
    want = np.array([[_overlap_brute(a, b) for b in boxes] for a in boxes])
    np.testing.assert_array_equal(got, want)
    assert want.sum() > 60 and (~want).sum() > 0


def test_occlusion_merge_hides_what_is_behind():
    wall = np.array([[10.0, 0.0, 0.0, 1.0]])
    car_behind = np.array([[20.0, 0.0, 0.0, 1.0], [20.0, 5.0, 0.0, 1.0]])
    keep_s, keep_p = occlusion_merge(wall, car_behind, 0.16, 0.42)
    assert keep_s.tolist() == [True] and keep_p.tolist() == [False, True]
    keep_s, keep_p = occlusion_merge(car_behind, wall, 0.16, 0.42)
    assert keep_s.tolist() == [False, True] and keep_p.tolist() == [True]


def _scene_with_ground(rng):
    xs, ys = np.meshgrid(np.linspace(2, 50, 200), np.linspace(-20, 20, 120))
    ground = np.column_stack([xs.ravel(), ys.ravel(), np.full(xs.size, -1.7), rng.uniform(size=xs.size)])
    box = np.array([[15.0, 0.0, -0.9, 3.9, 1.6, 1.56, 0.0]])
    car = np.column_stack([np.full(200, 15.0 - 1.95), rng.uniform(-0.8, 0.8, 200), rng.uniform(-1.6, -0.2, 200),
                           np.ones(200)])
    return Scene("s", np.concatenate([ground, car]).astype(np.float32), box, ["Car"],
                 [np.zeros((5, 3), np.float32)])


def _bank(rng, n=40):
    boxes = np.column_stack([rng.uniform(5, 45, n), rng.uniform(-15, 15, n), np.full(n, -0.9),
                             np.tile([3.9, 1.6, 1.56], (n, 1)), rng.uniform(-np.pi, np.pi, n)])
    pts = [np.column_stack([rng.uniform(-1.9, 1.9, (60, 1)), rng.uniform(-0.75, 0.75, (60, 1)),
                            rng.uniform(-0.7, 0.7, (60, 1)), rng.uniform(size=(60, 1))]).astype(np.float32)
           for _ in range(n)]
    shapes = [p[:, :3].copy() for p in pts]
    return ObjectBank(["Car"] * n, boxes, pts, shapes, np.full(n, 60), np.full(n, 60), np.zeros(n, np.int8))


def test_gt_sampling_no_collisions_and_occlusion_consistent():
    rng = np.random.default_rng(1)
    scene = _scene_with_ground(rng)
    bank = _bank(rng)
    config = SamplerConfig(counts=(("Car", 15),))
    out = sample_ground_truth(scene, bank, config, np.random.default_rng(7))
    again = sample_ground_truth(scene, bank, config, np.random.default_rng(7))
    np.testing.assert_array_equal(out.points, again.points)
    n_new = len(out.boxes) - 1
    assert 0 < n_new <= 15 and out.pasted.tolist() == [False] + [True] * n_new
    overlap = bev_overlap(out.boxes, out.boxes)
    assert (overlap == np.eye(len(out.boxes), dtype=bool)).all()
    # No original ground point survives inside a pasted box.
    inside = points_in_boxes(out.points, out.boxes[1:])
    ground_inside = (np.abs(out.points[:, 2] + 1.7) < 1e-6)[:, None] & inside
    assert not ground_inside.any()
    # Every pasted object keeps at least min_visible_points, and none is dropped silently from names/shapes.
    assert (inside.sum(axis=0) >= config.min_visible_points).all()
    assert len(out.names) == len(out.shapes) == len(out.boxes)


def _transform_check(scene, fn, point_fn):
    before = [point_fn(w) for w in scene.shapes_in_world()]
    after = fn(scene).shapes_in_world()
    for b, a in zip(before, after):
        np.testing.assert_allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("name", ["flip", "scale", "rotate"])
def test_shapes_move_with_their_objects(name):
    rng = np.random.default_rng(2)
    boxes = np.column_stack([rng.uniform(5, 30, (4, 3)), rng.uniform(1, 4, (4, 3)), rng.uniform(-3, 3, 4)])
    shapes = [rng.uniform(-0.5, 0.5, (20, 3)).astype(np.float32) * b[3:6].astype(np.float32) for b in boxes]
    scene = Scene("t", rng.normal(size=(10, 4)).astype(np.float32), boxes, ["Car"] * 4, shapes)
    if name == "flip":
        _transform_check(scene, flip_x, lambda w: w * [1, -1, 1])
        out = flip_x(scene)
        np.testing.assert_allclose(out.points[:, 1], -scene.points[:, 1])
    elif name == "scale":
        _transform_check(scene, lambda s: scale(s, 1.04), lambda w: w * 1.04)
    else:
        a = 0.6
        rot = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        _transform_check(scene, lambda s: rotate(s, a), lambda w: w @ rot.T)
        assert rotate(scene, a).rotation == pytest.approx(a)
    # The transformed points stay inside their transformed boxes.
    fn = {"flip": flip_x, "scale": lambda s: scale(s, 1.04), "rotate": lambda s: rotate(s, 0.6)}[name]
    out = fn(scene)
    for box, shape in zip(out.boxes, out.shapes_in_world()):
        assert points_in_boxes(shape, box[None]).all()


def test_voxelize_against_dict_reference():
    rng = np.random.default_rng(3)
    grid = VoxelGrid((0, -4, -1, 8, 4, 1), (0.5, 0.5, 0.25))
    pts = np.column_stack([rng.uniform(-1, 9, 3000), rng.uniform(-5, 5, 3000), rng.uniform(-1.5, 1.5, 3000),
                           rng.uniform(size=3000)]).astype(np.float32)
    vox = voxelize(pts, grid)
    ref: dict[tuple, list] = {}
    for p in pts.astype(np.float64):
        ix, iy, iz = int(np.floor(p[0] / 0.5)), int(np.floor((p[1] + 4) / 0.5)), int(np.floor((p[2] + 1) / 0.25))
        if 0 <= ix < 16 and 0 <= iy < 16 and 0 <= iz < 8:
            ref.setdefault((iz, iy, ix), []).append(p)
    # The sparse grid has one empty layer above the voxels' 8 (SECOND's sparse_shape): nothing lands in it.
    assert grid.shape_xyz == (16, 16, 8) and grid.spatial_shape == (9, 16, 16)
    assert vox.coords[:, 0].max() == 7
    assert len(vox.coords) == len(ref)
    for c, f, n in zip(vox.coords, vox.features, vox.num_points):
        members = np.array(ref[tuple(c)])
        assert n == len(members)
        np.testing.assert_allclose(f, members.mean(axis=0), rtol=1e-5, atol=1e-6)
    linear = (vox.coords[:, 0] * 16 + vox.coords[:, 1]) * 16 + vox.coords[:, 2]
    assert (np.diff(linear) > 0).all()


def test_dataset_on_real_sample(sample_gtdb, kitti_root):
    from btc_model.data.collate import collate
    from btc_model.data.dataset import BtcDataset, DataSources

    grid = VoxelGrid()
    sources = DataSources(kitti_root, sample_gtdb, "train")
    plain = BtcDataset(sources, ("Car", "Pedestrian", "Cyclist"), grid)
    sample = plain[4]  # 000142: 9 cars, 4 pedestrians, 1 cyclist
    assert sample.frame_id == "000142" and len(sample.boxes) == 14 and sample.rotation == 0.0
    assert 10_000 < len(sample.voxels.coords) < 30_000
    assert sample.occupancy is not None and sample.occupancy.label.sum() > 0
    train = BtcDataset(sources, ("Car", "Pedestrian", "Cyclist"), grid, training=True, seed=3)
    a, b = train[4], train[4]
    np.testing.assert_array_equal(a.points, b.points)  # same seed, epoch and index: same sample
    train.set_epoch(1)
    c = train[4]
    assert len(c.boxes) > len(sample.boxes) or not np.array_equal(c.points, a.points)
    # boxes in the detection frame contain the points that were pasted with them (no point lost outside)
    assert (points_in_boxes(c.points, c.boxes).sum(axis=0) >= 1).mean() > 0.8
    batch = collate([sample, c])
    assert batch.voxel_coords.shape[1] == 4 and set(batch.voxel_coords[:, 0].tolist()) == {0, 1}
    assert batch.spherical_coords[:, 0].max() == 1 and len(batch.gt_boxes) == 2
    targets = batch.occupancy_targets
    assert targets.region.shape == (2, *train.spherical_grid.shape) and torch.equal(targets.region, batch.regions)
    assert (targets.label[~targets.region] == 0).all() and targets.label.sum() > 0
    inference = BtcDataset(sources, ("Car",), grid, with_labels=False)[4]
    assert inference.occupancy is None
    np.testing.assert_array_equal(inference.regions.mask, sample.regions.mask)  # labels do not change regions
