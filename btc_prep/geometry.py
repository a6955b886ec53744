"""Box geometry in the LiDAR frame: corners, camera <-> LiDAR boxes, canonical frames, points in boxes.

A LiDAR box is (x, y, z, l, w, h, yaw): centre, length along the heading, width, height, and the heading
angle around +z measured from +x (counter-clockwise seen from above). See docs/conventions.md.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from .jit import njit
from .kitti import Calib


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Map angles to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2 * np.pi) - np.pi


def rotation_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Unit corners in box units; bottom face first (counter-clockwise from front-left seen from above), then top.
_UNIT_CORNERS = np.array([
    [0.5, 0.5, -0.5], [-0.5, 0.5, -0.5], [-0.5, -0.5, -0.5], [0.5, -0.5, -0.5],
    [0.5, 0.5, 0.5], [-0.5, 0.5, 0.5], [-0.5, -0.5, 0.5], [0.5, -0.5, 0.5],
])


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) LiDAR boxes -> (N, 8, 3) corners: 0-3 bottom face, 4-7 top face; 0,3,4,7 are the front (+l/2)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    local = _UNIT_CORNERS[None] * boxes[:, None, 3:6]
    c, s = np.cos(boxes[:, 6])[:, None], np.sin(boxes[:, 6])[:, None]
    x = local[..., 0] * c - local[..., 1] * s
    y = local[..., 0] * s + local[..., 1] * c
    return np.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, :3]


def camera_to_lidar_boxes(location: np.ndarray, dimensions_hwl: np.ndarray, rotation_y: np.ndarray,
                          calib: Calib) -> np.ndarray:
    """KITTI camera boxes (bottom-centre location, h w l, rotation_y) -> LiDAR (N, 7) boxes.

    The centre is the camera box's geometric centre (bottom centre moved up by h/2 along camera -y),
    mapped exactly with the calib. yaw = -(rotation_y + pi/2), which ignores the sub-degree tilt between
    the camera and LiDAR vertical axes (the same convention as OpenPCDet).
    """
    location = np.asarray(location, dtype=np.float64).reshape(-1, 3)
    dims = np.asarray(dimensions_hwl, dtype=np.float64).reshape(-1, 3)
    h, w, l = dims[:, 0], dims[:, 1], dims[:, 2]
    centre_rect = location - np.stack([np.zeros_like(h), h / 2, np.zeros_like(h)], axis=1)
    centre = calib.rect_to_lidar(centre_rect)
    yaw = wrap_angle(-np.asarray(rotation_y, dtype=np.float64).reshape(-1) - np.pi / 2)
    return np.concatenate([centre, np.stack([l, w, h, yaw], axis=1)], axis=1)


def lidar_to_camera_boxes(boxes: np.ndarray, calib: Calib) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of camera_to_lidar_boxes: returns (location (N,3), dimensions h w l (N,3), rotation_y (N,))."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    centre_rect = calib.lidar_to_rect(boxes[:, :3])
    h = boxes[:, 5]
    location = centre_rect + np.stack([np.zeros_like(h), h / 2, np.zeros_like(h)], axis=1)
    dims = np.stack([boxes[:, 5], boxes[:, 4], boxes[:, 3]], axis=1)
    rotation_y = wrap_angle(-boxes[:, 6] - np.pi / 2)
    return location, dims, rotation_y


def alpha_from_box(boxes: np.ndarray, calib: Calib) -> np.ndarray:
    """KITTI observation angle alpha = rotation_y - atan2(x, z) of the box centre in the camera frame."""
    location, _, rotation_y = lidar_to_camera_boxes(boxes, calib)
    return wrap_angle(rotation_y - np.arctan2(location[:, 0], location[:, 2]))


def project_boxes_to_image(boxes: np.ndarray, calib: Calib, image_size: tuple[int, int] | None = None
                           ) -> np.ndarray:
    """2D boxes (left, top, right, bottom) around the projected 3D corners, clipped to the image if given.

    Corners behind the camera are dropped; a box with no corner in front gets all zeros.
    """
    corners = box_corners(boxes)
    out = np.zeros((len(corners), 4))
    for i, c in enumerate(corners):
        uv, depth = calib.lidar_to_image(c)
        front = depth > 0.1
        if not front.any():
            continue
        uv = uv[front]
        out[i] = [uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()]
    if image_size is not None:
        w, h = image_size
        out[:, [0, 2]] = out[:, [0, 2]].clip(0, w - 1)
        out[:, [1, 3]] = out[:, [1, 3]].clip(0, h - 1)
    return out


def to_canonical(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Points (N, >=3) into the box frame: centred on the box, rotated by -yaw (x along the heading).

    Extra columns (intensity) are passed through.
    """
    points = np.asarray(points)
    out = np.array(points, dtype=np.float64, copy=True)
    d = points[:, :3] - np.asarray(box[:3], dtype=np.float64)
    c, s = np.cos(box[6]), np.sin(box[6])
    out[:, 0] = d[:, 0] * c + d[:, 1] * s
    out[:, 1] = -d[:, 0] * s + d[:, 1] * c
    out[:, 2] = d[:, 2]
    return out


def from_canonical(points: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Inverse of to_canonical."""
    points = np.asarray(points)
    out = np.array(points, dtype=np.float64, copy=True)
    c, s = np.cos(box[6]), np.sin(box[6])
    out[:, 0] = points[:, 0] * c - points[:, 1] * s + box[0]
    out[:, 1] = points[:, 0] * s + points[:, 1] * c + box[1]
    out[:, 2] = points[:, 2] + box[2]
    return out


# Serial on purpose: numba's threads spin when the cores are shared with other work, which makes a threaded call
# many times slower than a serial one there; callers parallelise over frames with processes instead
# (docs/architecture.md).
@njit()
def _points_in_boxes(points: np.ndarray, boxes: np.ndarray, out: np.ndarray) -> None:
    n_boxes = boxes.shape[0]
    cos_yaw = np.cos(boxes[:, 6])
    sin_yaw = np.sin(boxes[:, 6])
    radius_sq = (boxes[:, 3] ** 2 + boxes[:, 4] ** 2) / 4.0
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        for j in range(n_boxes):
            dx = px - boxes[j, 0]
            dy = py - boxes[j, 1]
            if dx * dx + dy * dy > radius_sq[j]:
                continue
            dz = pz - boxes[j, 2]
            if abs(dz) > boxes[j, 5] / 2.0:
                continue
            lx = dx * cos_yaw[j] + dy * sin_yaw[j]
            ly = -dx * sin_yaw[j] + dy * cos_yaw[j]
            if abs(lx) <= boxes[j, 3] / 2.0 and abs(ly) <= boxes[j, 4] / 2.0:
                out[i, j] = True


def points_in_boxes(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """(P, N) bool: point p lies in box n (faces inclusive: |local| <= size / 2 on each axis)."""
    points = np.ascontiguousarray(np.asarray(points)[:, :3], dtype=np.float64)
    boxes = np.ascontiguousarray(np.asarray(boxes, dtype=np.float64).reshape(-1, 7))
    out = np.zeros((len(points), len(boxes)), dtype=np.bool_)
    if len(points) and len(boxes):
        _points_in_boxes(points, boxes, out)
    return out


def mirror_canonical(points: np.ndarray, tolerance: float = 0.05) -> np.ndarray:
    """Reflect canonical-frame points across the box's longitudinal vertical mid-plane (y -> -y).

    Returns only the reflected points that lie farther than `tolerance` (metres) from every original
    point, so a side seen from both views is not doubled. Intensity is kept.
    """
    points = np.asarray(points)
    if len(points) == 0:
        return points.copy()
    mirrored = points.copy()
    mirrored[:, 1] = -mirrored[:, 1]
    # The search bound only prunes the tree walk (it is exclusive); the exact test is the comparison below.
    tree = cKDTree(points[:, :3], balanced_tree=False, compact_nodes=False)  # cheaper to build, as fast here
    dist, _ = tree.query(mirrored[:, :3], k=1, distance_upper_bound=tolerance + 1e-3)
    return mirrored[~(dist <= tolerance)]
