"""One Waymo frame as the rest of btcdet sees it: points and labelled boxes in the vehicle frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# [LiDARBoxComponent].type values (v2/perception/box.py) and the names btcdet uses for them.
WAYMO_TYPE_NAMES = {1: "Vehicle", 2: "Pedestrian", 4: "Cyclist"}
WAYMO_CLASSES = ("Vehicle", "Pedestrian", "Cyclist")
# key.laser_name values (v2/perception/lidar.py): TOP = 1 ... REAR = 5.
LASER_NAMES = {1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}


@dataclass(frozen=True)
class WaymoFrame:
    """A frame of one segment.

    points: (N, 4) float32 x, y, z in the vehicle frame and intensity mapped by tanh into [0, 1) (the raw
        values are unbounded; the detector expects KITTI-like reflectance).
    sensor_origin: (3,) float64, the TOP lidar's position in the vehicle frame (its extrinsic's translation):
        the centre of the spherical grid.
    boxes: (M, 7) float64 vehicle-frame boxes (x, y, z centre, length, width, height, heading wrapped to
        [-pi, pi)), the btcdet LiDAR box convention of docs/conventions.md.
    stated_difficulty: (M,) int8 `difficulty_level.detection` as labelled (0 = not stated, 1, 2).
    """

    segment: str  # key.segment_context_name
    timestamp: int  # key.frame_timestamp_micros
    points: np.ndarray
    sensor_origin: np.ndarray
    world_from_vehicle: np.ndarray  # (4, 4) float64
    boxes: np.ndarray
    names: tuple[str, ...]  # WAYMO_CLASSES; other types are dropped by the reader
    object_ids: tuple[str, ...]  # key.laser_object_id
    num_lidar_points: np.ndarray  # (M,) int64 num_lidar_points_in_box as labelled
    stated_difficulty: np.ndarray

    @property
    def frame_id(self) -> str:
        return frame_id(self.segment, self.timestamp)


def frame_id(segment: str, timestamp: int) -> str:
    """The frame id used in every btcdet table and file name."""
    return f"{segment}_{timestamp}"
