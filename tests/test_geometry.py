"""Box geometry against closed forms and brute force."""

from __future__ import annotations

import numpy as np
import pytest

from btc_prep import geometry as g
from btc_prep import kitti


def test_box_corners_hand_worked():
    # A 4 x 2 x 1 box at (10, 5, -1) turned 90 degrees: its length now runs along y.
    corners = g.box_corners(np.array([[10.0, 5.0, -1.0, 4.0, 2.0, 1.0, np.pi / 2]]))[0]
    expected = np.array([[9, 7, -1.5], [9, 3, -1.5], [11, 3, -1.5], [11, 7, -1.5],
                         [9, 7, -0.5], [9, 3, -0.5], [11, 3, -0.5], [11, 7, -0.5]])
    np.testing.assert_allclose(corners, expected, atol=1e-12)


def _half_space_inside(points, box):
    """Independent test: inside iff on the inner side of all six face planes built from the corners."""
    c = g.box_corners(box[None])[0]
    centre = c.mean(axis=0)
    faces = [(0, 1, 2), (4, 5, 6), (0, 3, 7), (1, 2, 6), (0, 1, 5), (2, 3, 7)]
    inside = np.ones(len(points), bool)
    for a, b, d in faces:
        normal = np.cross(c[b] - c[a], c[d] - c[a])
        normal *= np.sign(np.dot(normal, c[a] - centre))  # outward
        inside &= (points - c[a]) @ normal <= 1e-9 * np.linalg.norm(normal)
    return inside


def test_points_in_boxes_against_half_spaces():
    rng = np.random.default_rng(1)
    boxes = np.column_stack([rng.uniform(-5, 5, (20, 3)), rng.uniform(0.5, 4, (20, 3)), rng.uniform(-np.pi, np.pi, 20)])
    points = rng.uniform(-8, 8, (4000, 3))
    mask = g.points_in_boxes(points, boxes)
    for j, box in enumerate(boxes):
        np.testing.assert_array_equal(mask[:, j], _half_space_inside(points, box))
    assert mask.any()


def test_points_in_boxes_real_frame_counts(kitti_root):
    layout = kitti.KittiLayout(kitti_root)
    points = kitti.read_velodyne(layout.velodyne("000142"))
    labels = kitti.read_label(layout.label("000142"))
    calib = kitti.read_calib(layout.calib("000142"))
    boxes = g.camera_to_lidar_boxes(labels.location, labels.dimensions, labels.rotation_y, calib)
    counts = g.points_in_boxes(points, boxes).sum(axis=0)
    brute = [int(_half_space_inside(points[:, :3].astype(np.float64), b).sum()) for b in boxes]
    assert counts.tolist() == brute
    assert min(counts) > 0


def test_camera_lidar_round_trip(kitti_root):
    layout = kitti.KittiLayout(kitti_root)
    for fid in ("000001", "000142", "000217"):
        labels = kitti.read_label(layout.label(fid))
        labels = labels.select(np.array([n != "DontCare" for n in labels.names]))
        calib = kitti.read_calib(layout.calib(fid))
        boxes = g.camera_to_lidar_boxes(labels.location, labels.dimensions, labels.rotation_y, calib)
        loc, dims, ry = g.lidar_to_camera_boxes(boxes, calib)
        np.testing.assert_allclose(loc, labels.location, atol=1e-6)
        np.testing.assert_allclose(dims, labels.dimensions, atol=1e-12)
        np.testing.assert_allclose(g.wrap_angle(ry - labels.rotation_y), 0, atol=1e-9)
        # The LiDAR centre is the camera bottom centre raised by h/2 (camera y points down).
        centre_rect = calib.lidar_to_rect(boxes[:, :3])
        np.testing.assert_allclose(centre_rect[:, 1], labels.location[:, 1] - labels.dimensions[:, 0] / 2, atol=1e-6)


def test_alpha_matches_labels(kitti_root):
    layout = kitti.KittiLayout(kitti_root)
    labels = kitti.read_label(layout.label("000142"))
    calib = kitti.read_calib(layout.calib("000142"))
    boxes = g.camera_to_lidar_boxes(labels.location, labels.dimensions, labels.rotation_y, calib)
    # Annotated alphas differ from the geometric definition by up to ~0.03 rad on objects within 6 m.
    np.testing.assert_allclose(g.wrap_angle(g.alpha_from_box(boxes, calib) - labels.alpha), 0, atol=0.035)
    far = labels.location[:, 2] > 10
    np.testing.assert_allclose(g.wrap_angle(g.alpha_from_box(boxes, calib) - labels.alpha)[far], 0, atol=0.012)


def test_projected_box_encloses_label_bbox_center(kitti_root):
    layout = kitti.KittiLayout(kitti_root)
    labels = kitti.read_label(layout.label("000008"))
    labels = labels.select(np.array([n != "DontCare" for n in labels.names]))
    calib = kitti.read_calib(layout.calib("000008"))
    boxes = g.camera_to_lidar_boxes(labels.location, labels.dimensions, labels.rotation_y, calib)
    proj = g.project_boxes_to_image(boxes, calib, layout.image_size("000008"))
    # KITTI 2D boxes are annotated, the projection is geometric: they agree to a few pixels for whole objects.
    untruncated = labels.truncated < 0.01
    np.testing.assert_allclose(proj[untruncated], labels.bbox[untruncated], atol=6.0)


def test_canonical_round_trip_and_heading():
    rng = np.random.default_rng(2)
    box = np.array([3.0, -2.0, 0.5, 4.0, 1.8, 1.5, 0.7])
    pts = np.column_stack([rng.normal(size=(100, 3)), rng.uniform(size=100)])
    local = g.to_canonical(pts, box)
    np.testing.assert_allclose(g.from_canonical(local, box), pts, atol=1e-12)
    np.testing.assert_array_equal(local[:, 3], pts[:, 3])
    front = g.box_corners(box[None])[0][[0, 3]].mean(axis=0)  # centre of the bottom front edge
    np.testing.assert_allclose(g.to_canonical(front[None], box)[0], [2.0, 0.0, -0.75], atol=1e-12)


@pytest.mark.parametrize("tolerance", [0.0, 0.05, 0.2])
def test_mirror_symmetric_and_deduplicated(tolerance):
    rng = np.random.default_rng(3)
    pts = np.column_stack([rng.uniform(-2, 2, 300), rng.uniform(0.1, 0.9, 300), rng.uniform(-0.7, 0.7, 300),
                           rng.uniform(size=300)]).astype(np.float32)
    pts[:5, 1] = -pts[5:10, 1]  # a few points whose mirror already exists
    pts[:5, [0, 2]] = pts[5:10][:, [0, 2]]
    mirrored = g.mirror_canonical(pts, tolerance)
    reflected = mirrored.copy()
    reflected[:, 1] *= -1
    # each mirrored point reflects back onto an original point
    d = np.linalg.norm(reflected[:, None, :3] - pts[None, :, :3], axis=2).min(axis=1)
    assert d.max() == 0
    # and is farther than the tolerance from every original point (brute force)
    d_orig = np.linalg.norm(mirrored[:, None, :3] - pts[None, :, :3], axis=2).min(axis=1)
    assert (d_orig > tolerance).all()
    brute_keep = np.linalg.norm(np.stack([pts[:, 0], -pts[:, 1], pts[:, 2]], 1)[:, None] - pts[None, :, :3],
                                axis=2).min(axis=1) > tolerance
    assert len(mirrored) == brute_keep.sum()
