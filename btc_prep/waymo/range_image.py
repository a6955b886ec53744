"""Waymo range images <-> points, in numpy (docs/waymo.md, "Range image to points").

The rules follow waymo-open-dataset `src/waymo_open_dataset/utils/range_image_utils.py`
(compute_inclination, compute_range_image_polar, compute_range_image_cartesian,
build_range_image_from_point_cloud), `v2/perception/utils/lidar_utils.py` (inclination order, the range > 0
mask) and `utils/transform_utils.py` (roll, pitch, yaw rotations). Everything is computed in float64.
"""

from __future__ import annotations

import numpy as np


def beam_inclinations(height: int, values: np.ndarray | None, inclination_min: float,
                      inclination_max: float) -> np.ndarray:
    """(height,) inclination of each range-image row, row 0 first (the highest beam).

    The calibration lists the beams from the lowest up; without values (the short-range lidars) the beams are
    the centres of `height` equal cells between min and max. Either way the order is reversed for the rows.
    """
    if values is not None and len(values):
        ascending = np.asarray(values, dtype=np.float64)
    else:
        ascending = inclination_min + (np.arange(height) + 0.5) / height * (inclination_max - inclination_min)
    return ascending[::-1].copy()


def _azimuth_correction(extrinsic: np.ndarray) -> float:
    """The sensor's yaw in the vehicle frame: columns are evenly spaced in vehicle-frame azimuth."""
    return float(np.arctan2(extrinsic[1, 0], extrinsic[0, 0]))


def column_azimuths(width: int, extrinsic: np.ndarray) -> np.ndarray:
    """(width,) sensor-frame azimuth of each column: column 0 looks along vehicle azimuth pi - pi / width,
    and azimuth decreases (clockwise seen from above) by 2 pi / width per column."""
    ratios = (width - np.arange(width) - 0.5) / width
    return (2.0 * ratios - 1.0) * np.pi - _azimuth_correction(extrinsic)


def rotation_rpy(roll: np.ndarray, pitch: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """(..., 3, 3) R = Rz(yaw) Ry(pitch) Rx(roll) (transform_utils.get_rotation_matrix)."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    rot = np.empty(np.shape(roll) + (3, 3))
    rot[..., 0, 0] = cy * cp
    rot[..., 0, 1] = cy * sp * sr - sy * cr
    rot[..., 0, 2] = cy * sp * cr + sy * sr
    rot[..., 1, 0] = sy * cp
    rot[..., 1, 1] = sy * sp * sr + cy * cr
    rot[..., 1, 2] = sy * sp * cr - cy * sr
    rot[..., 2, 0] = -sp
    rot[..., 2, 1] = cp * sr
    rot[..., 2, 2] = cp * cr
    return rot


def rpy_from_rotation(rot: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(roll, pitch, yaw) with rotation_rpy(roll, pitch, yaw) == rot, for |pitch| < pi / 2."""
    rot = np.asarray(rot, dtype=np.float64)
    roll = np.arctan2(rot[..., 2, 1], rot[..., 2, 2])
    pitch = np.arcsin(np.clip(-rot[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(rot[..., 1, 0], rot[..., 0, 0])
    return roll, pitch, yaw


def _apply(transform: np.ndarray, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
    """(N, 3) points transform @ [x, y, z, 1]."""
    out = np.empty((len(x), 3))
    for i in range(3):
        out[:, i] = transform[i, 0] * x + transform[i, 1] * y + transform[i, 2] * z + transform[i, 3]
    return out


def range_image_to_points(ranges: np.ndarray, extrinsic: np.ndarray, inclinations: np.ndarray,
                          pixel_pose: np.ndarray | None = None, frame_pose: np.ndarray | None = None,
                          keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Points of one range image in the vehicle frame: ((N, 3) float64, (H, W) bool mask of their pixels).

    ranges: (H, W) channel 0 of the range image; a pixel is a point where its range is > 0 (and `keep`, when
    given, is True), in row-major pixel order. extrinsic: (4, 4) sensor -> vehicle. inclinations: (H,) from
    beam_inclinations. pixel_pose: (H, W, 6) roll, pitch, yaw, x, y, z of the vehicle -> world transform at
    each pixel's time; with it a point goes sensor -> vehicle at pixel time -> world -> vehicle at the
    frame's time through frame_pose (4, 4), the world_from_vehicle of the frame.
    """
    ranges = np.asarray(ranges)
    height, width = ranges.shape
    if len(inclinations) != height:
        raise ValueError(f"{len(inclinations)} inclinations for a range image of {height} rows")
    mask = ranges > 0
    if keep is not None:
        mask &= keep
    rows, cols = np.nonzero(mask)
    r = ranges[rows, cols].astype(np.float64)
    incl = np.asarray(inclinations, dtype=np.float64)
    az = column_azimuths(width, extrinsic)
    # Trigonometry per row and per column, then gathered per point.
    cos_incl = np.cos(incl)[rows] * r
    x = np.cos(az)[cols] * cos_incl
    y = np.sin(az)[cols] * cos_incl
    z = np.sin(incl)[rows] * r
    points = _apply(np.asarray(extrinsic, dtype=np.float64), x, y, z)
    if pixel_pose is not None:
        if frame_pose is None:
            raise ValueError("frame_pose is needed with pixel_pose")
        pose = np.asarray(pixel_pose)[rows, cols].astype(np.float64)
        rot = rotation_rpy(pose[:, 0], pose[:, 1], pose[:, 2])
        world = (rot * points[:, None, :]).sum(axis=2) + pose[:, 3:6]
        vehicle_from_world = np.linalg.inv(np.asarray(frame_pose, dtype=np.float64))
        points = _apply(vehicle_from_world, world[:, 0], world[:, 1], world[:, 2])
    return points, mask


def points_to_range_image(points: np.ndarray, extrinsic: np.ndarray, inclinations: np.ndarray, width: int,
                          features: np.ndarray | None = None
                          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The inverse: vehicle-frame points (at their pixels' time) -> ((H, W, 1 + F) image, rows, cols).

    A point's row is the nearest inclination, its column the nearest column azimuth (the seam wraps), its
    range the distance to the sensor (build_range_image_from_point_cloud). Where several points fall on one
    pixel the nearest is kept; pixels without a point are 0. Channel 0 is the range, then the F feature
    columns of the kept points.
    """
    points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    extrinsic = np.asarray(extrinsic, dtype=np.float64)
    incl = np.asarray(inclinations, dtype=np.float64)
    feats = np.zeros((len(points), 0)) if features is None else np.asarray(features, np.float64)
    sensor = (points - extrinsic[:3, 3]) @ extrinsic[:3, :3]  # R^T (p - t), row-wise
    r = np.sqrt((sensor * sensor).sum(axis=1))
    point_incl = np.arctan2(sensor[:, 2], np.hypot(sensor[:, 0], sensor[:, 1]))
    # Nearest inclination: bracket each point in the sorted inclinations, then take the closer neighbour.
    order = np.argsort(incl, kind="stable")
    sorted_incl = incl[order]
    upper = np.clip(np.searchsorted(sorted_incl, point_incl), 1, len(incl) - 1)
    lower = upper - 1
    rows = order[np.where(sorted_incl[upper] - point_incl < point_incl - sorted_incl[lower], upper, lower)]
    az = np.arctan2(sensor[:, 1], sensor[:, 0]) + _azimuth_correction(extrinsic)
    az = (az + np.pi) % (2.0 * np.pi) - np.pi
    cols = np.round(width - 0.5 - (az + np.pi) / (2.0 * np.pi) * width).astype(np.int64) % width
    image = np.zeros((len(incl), width, 1 + feats.shape[1]))
    pixel = rows * width + cols
    nearest = np.full(len(incl) * width, np.inf)
    np.minimum.at(nearest, pixel, r)
    kept = np.flatnonzero(r == nearest[pixel])  # of equally near points on one pixel, any one
    image[rows[kept], cols[kept], 0] = r[kept]
    image[rows[kept], cols[kept], 1:] = feats[kept]
    return image, rows, cols
