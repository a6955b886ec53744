"""A training scene as the augmentations see it: points, boxes, and each object's assembled shape."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from btc_prep.geometry import from_canonical


@dataclass
class Scene:
    """One LiDAR frame in the LiDAR frame of its sensor.

    shapes[i] is object i's assembled shape S-bar in its canonical box frame (K_i x 3); its first
    shape_num_own[i] points are the object's own (and mirrored) points, the rest are borrowed. Shapes are
    stored canonically so they move with their boxes; a transform that changes the canonical frame itself
    (a flip mirrors it, a scaling scales it) updates them.
    """

    frame_id: str
    points: np.ndarray  # (N, 4) float32 x, y, z, intensity
    boxes: np.ndarray  # (M, 7) float64 LiDAR boxes
    names: list[str]
    shapes: list[np.ndarray] = field(default_factory=list)
    shape_num_own: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    pasted: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))  # placed by GT sampling
    rotation: float = 0.0  # global rotation applied about the sensor's z axis, radians

    def __post_init__(self):
        m = len(self.boxes)
        if not self.shapes:
            self.shapes = [np.zeros((0, 3), np.float32) for _ in range(m)]
        if len(self.shape_num_own) != m:
            self.shape_num_own = np.array([len(s) for s in self.shapes], np.int64)
        if len(self.pasted) != m:
            self.pasted = np.zeros(m, bool)
        if not (len(self.names) == len(self.shapes) == m):
            raise ValueError(f"scene {self.frame_id}: {m} boxes, {len(self.names)} names, {len(self.shapes)} shapes")

    def copy(self) -> Scene:
        return replace(self, points=self.points.copy(), boxes=self.boxes.copy(), names=list(self.names),
                       shapes=[s.copy() for s in self.shapes], shape_num_own=self.shape_num_own.copy(),
                       pasted=self.pasted.copy())

    def shapes_in_world(self) -> list[np.ndarray]:
        """Each object's shape placed at its box (LiDAR frame)."""
        return [from_canonical(shape, box) for box, shape in zip(self.boxes, self.shapes)]
