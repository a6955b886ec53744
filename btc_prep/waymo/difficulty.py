"""The detection difficulty level of a Waymo ground-truth box, as the official metric tool assigns it.

Rule (waymo-open-dataset metrics/tools/compute_detection_metrics_main.cc, `Compute`): a box whose stated
`detection_difficulty_level` is LEVEL_1 or LEVEL_2 keeps it whatever its point count; a box with no stated
level (UNKNOWN) is LEVEL_2 when `num_lidar_points_in_box <= 5`, else LEVEL_1. Boxes with no lidar point at
all are dropped before evaluation (`evaluated`). Sources cited in docs/waymo.md.
"""

from __future__ import annotations

import numpy as np

LEVEL_1 = 1
LEVEL_2 = 2
# A box without a stated level and at most this many lidar points is LEVEL_2.
LEVEL_2_MAX_POINTS = 5


def detection_level(stated_difficulty: np.ndarray, num_lidar_points: np.ndarray) -> np.ndarray:
    """(M,) int8 effective level, 1 = LEVEL_1 or 2 = LEVEL_2, of boxes with the given stated level
    (0 = not stated, 1, 2) and labelled `num_lidar_points_in_box`."""
    stated = np.asarray(stated_difficulty)
    points = np.asarray(num_lidar_points)
    if stated.shape != points.shape:
        raise ValueError(f"stated_difficulty {stated.shape} and num_lidar_points {points.shape} differ")
    if not np.isin(stated, (0, LEVEL_1, LEVEL_2)).all():
        raise ValueError(f"stated difficulty outside 0, 1, 2: {np.unique(stated)}")
    by_points = np.where(points <= LEVEL_2_MAX_POINTS, LEVEL_2, LEVEL_1)
    return np.where(stated == 0, by_points, stated).astype(np.int8)


def evaluated(num_lidar_points: np.ndarray) -> np.ndarray:
    """(M,) bool: which ground-truth boxes the metric considers (the official tool skips boxes with
    `num_lidar_points_in_box <= 0`; they count neither as a miss nor as a match target)."""
    return np.asarray(num_lidar_points) > 0
