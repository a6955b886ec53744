"""Training augmentations: GT sampling with occlusion-consistent pasting, flip, scaling, rotation.

Every function takes a Scene and a numpy Generator and returns a new Scene; nothing is modified in place.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from btc_prep.geometry import box_corners, from_canonical, points_in_boxes

from .scene import Scene


# ---------------------------------------------------------------------------------------------- overlap
def bev_overlap(boxes_a: np.ndarray, boxes_b: np.ndarray) -> np.ndarray:
    """(N, M) bool: the rotated BEV rectangles of two box sets intersect (separating-axis test, exact).

    Rectangles that only touch along an edge count as overlapping (a conservative collision test).
    """
    a = box_corners(boxes_a)[:, :4, :2]
    b = box_corners(boxes_b)[:, :4, :2]
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), bool)
    # Candidate separating axes: the two edge normals of each rectangle.
    def axes(c):
        e = np.stack([c[:, 1] - c[:, 0], c[:, 2] - c[:, 1]], axis=1)
        return np.stack([-e[..., 1], e[..., 0]], axis=-1)  # (K, 2, 2)

    ax = np.concatenate([np.broadcast_to(axes(a)[:, None], (len(a), len(b), 2, 2)),
                         np.broadcast_to(axes(b)[None], (len(a), len(b), 2, 2))], axis=2)  # (N, M, 4, 2)
    pa = np.einsum("nmkd,ncd->nmkc", ax, a)  # projections of a's corners on each axis
    pb = np.einsum("nmkd,mcd->nmkc", ax, b)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))
    return ~separated.any(-1)


# ---------------------------------------------------------------------------------------------- GT sampling
@dataclass(frozen=True)
class SamplerConfig:
    """GT sampling (paper Sec. 4): counts per class, database filters, pasting geometry.

    counts: objects drawn per class and scene; candidates that collide in BEV are dropped, so a scene
        gets at most that many.
    min_points: database objects with fewer points are never drawn (they teach nothing and may be noise).
    azimuth_cell, elevation_cell: the angular cell (degrees) of the occlusion test, about one to two HDL-64
        beam steps: a point is hidden when a point of the other set lies in the same cell nearer the sensor.
    min_visible_points: a pasted object left with fewer visible points than this is withdrawn.
    """

    counts: tuple[tuple[str, int], ...] = (("Car", 15), ("Pedestrian", 10), ("Cyclist", 10))
    min_points: int = 5
    azimuth_cell: float = 0.16
    elevation_cell: float = 0.42
    min_visible_points: int = 5


@dataclass
class ObjectBank:
    """Database objects available for pasting, columns aligned (one entry per object)."""

    names: list[str]
    boxes: np.ndarray  # (K, 7) boxes where the objects were observed
    points: list[np.ndarray]  # canonical (N_k, 4)
    shapes: list[np.ndarray]  # canonical S-bar (S_k, 3)
    shape_num_own: np.ndarray  # (K,)
    num_points: np.ndarray  # (K,)
    difficulty: np.ndarray  # (K,)


def occlusion_merge(scene_points: np.ndarray, pasted_points: np.ndarray, azimuth_cell: float,
                    elevation_cell: float) -> tuple[np.ndarray, np.ndarray]:
    """Keep what a single-return sensor at the origin would see of two point sets placed together.

    Both sets are binned into (azimuth, elevation) cells; in a cell, points of one set farther than the
    nearest point of the other set are hidden. Returns the keep masks of (scene_points, pasted_points).
    """
    def cells_and_range(p):
        r_xy = np.hypot(p[:, 0], p[:, 1])
        az = np.floor(np.degrees(np.arctan2(p[:, 1], p[:, 0])) / azimuth_cell).astype(np.int64)
        el = np.floor(np.degrees(np.arctan2(p[:, 2], r_xy)) / elevation_cell).astype(np.int64)
        return (az + 1_000_000) * 1_000_000 + (el + 500_000), np.hypot(r_xy, p[:, 2])

    key_s, rng_s = cells_and_range(scene_points)
    key_p, rng_p = cells_and_range(pasted_points)

    def nearest_in_cells(keys, ranges, query):
        order = np.lexsort((ranges, keys))
        k_sorted, first = np.unique(keys[order], return_index=True)
        nearest = ranges[order][first]
        pos = np.searchsorted(k_sorted, query)
        hit = (pos < len(k_sorted)) & (k_sorted[np.minimum(pos, len(k_sorted) - 1)] == query)
        out = np.full(len(query), np.inf)
        out[hit] = nearest[pos[hit]]
        return out

    if len(pasted_points) == 0 or len(scene_points) == 0:
        return np.ones(len(scene_points), bool), np.ones(len(pasted_points), bool)
    keep_scene = rng_s <= nearest_in_cells(key_p, rng_p, key_s)
    keep_pasted = rng_p <= nearest_in_cells(key_s, rng_s, key_p)
    return keep_scene, keep_pasted


def sample_ground_truth(scene: Scene, bank: ObjectBank, config: SamplerConfig, rng: np.random.Generator) -> Scene:
    """Paste database objects at the places they were observed, without BEV collisions.

    Scene points inside a pasted box are removed; then scene and pasted points hide each other where one
    lies behind the other from the sensor (occlusion_merge), so the result is again a physical single-return
    scan. Pasted objects keep their assembled shapes, which labels are later computed from.
    """
    eligible = (bank.num_points >= config.min_points) & (bank.difficulty >= 0)
    chosen: list[int] = []
    for name, count in config.counts:
        pool = np.flatnonzero(eligible & (np.array(bank.names) == name))
        if count > 0 and len(pool):
            chosen.extend(rng.choice(pool, size=min(count, len(pool)), replace=False).tolist())
    if not chosen:
        return scene.copy()

    accepted: list[int] = []
    occupied = scene.boxes
    for k in chosen:
        if not bev_overlap(bank.boxes[k:k + 1], occupied).any():
            accepted.append(k)
            occupied = np.concatenate([occupied, bank.boxes[k:k + 1]])
    if not accepted:
        return scene.copy()

    new_boxes = bank.boxes[accepted]
    inside_new = points_in_boxes(scene.points, new_boxes).any(axis=1)
    scene_pts = scene.points[~inside_new]
    pasted = [from_canonical(bank.points[k], bank.boxes[k]).astype(np.float32) for k in accepted]
    owner = np.concatenate([np.full(len(p), i) for i, p in enumerate(pasted)])
    pasted_pts = np.concatenate(pasted)
    keep_scene, keep_pasted = occlusion_merge(scene_pts, pasted_pts, config.azimuth_cell, config.elevation_cell)
    visible = np.bincount(owner[keep_pasted], minlength=len(accepted))
    withdrawn = visible < config.min_visible_points
    if withdrawn.any():
        # A withdrawn object no longer hides anything: redo the merge without it.
        kept = np.flatnonzero(~withdrawn)
        accepted = [accepted[i] for i in kept]
        new_boxes = new_boxes[kept]
        inside_new = points_in_boxes(scene.points, new_boxes).any(axis=1)
        scene_pts = scene.points[~inside_new]
        mask = np.isin(owner, kept)
        pasted_pts = pasted_pts[mask]
        keep_scene, keep_pasted = occlusion_merge(scene_pts, pasted_pts, config.azimuth_cell, config.elevation_cell)

    out = scene.copy()
    out.points = np.concatenate([scene_pts[keep_scene], pasted_pts[keep_pasted]]).astype(np.float32)
    out.boxes = np.concatenate([scene.boxes, new_boxes])
    out.names = scene.names + [bank.names[k] for k in accepted]
    out.shapes = out.shapes + [bank.shapes[k].copy() for k in accepted]
    out.shape_num_own = np.concatenate([scene.shape_num_own, bank.shape_num_own[accepted]])
    out.pasted = np.concatenate([scene.pasted, np.ones(len(accepted), bool)])
    return out


# ---------------------------------------------------------------------------------------------- global transforms
def flip_x(scene: Scene) -> Scene:
    """Mirror the scene across the x-z plane (y -> -y). The canonical frame flips with it."""
    out = scene.copy()
    out.points[:, 1] *= -1
    out.boxes[:, 1] *= -1
    out.boxes[:, 6] = -out.boxes[:, 6]
    for shape in out.shapes:
        shape[:, 1] *= -1
    return out


def scale(scene: Scene, factor: float) -> Scene:
    """Scale all coordinates about the sensor; box sizes and canonical shapes scale too."""
    out = scene.copy()
    out.points[:, :3] *= factor
    out.boxes[:, :6] *= factor
    out.shapes = [s * np.float32(factor) for s in out.shapes]
    return out


def rotate(scene: Scene, angle: float) -> Scene:
    """Rotate about the sensor's z axis. Canonical shapes are unchanged; the angle is accumulated."""
    out = scene.copy()
    c, s = np.cos(angle), np.sin(angle)
    x, y = out.points[:, 0].copy(), out.points[:, 1].copy()
    out.points[:, 0] = c * x - s * y
    out.points[:, 1] = s * x + c * y
    bx, by = out.boxes[:, 0].copy(), out.boxes[:, 1].copy()
    out.boxes[:, 0] = c * bx - s * by
    out.boxes[:, 1] = s * bx + c * by
    out.boxes[:, 6] = (out.boxes[:, 6] + angle + np.pi) % (2 * np.pi) - np.pi
    out.rotation = scene.rotation + angle
    return out


@dataclass(frozen=True)
class GlobalAugConfig:
    """Global augmentations of paper Sec. 4: flip about the x axis, scaling and rotation about the sensor."""

    flip_probability: float = 0.5
    scale_range: tuple[float, float] = (0.95, 1.05)
    rotation_range: tuple[float, float] = (-np.pi / 4, np.pi / 4)


def random_flip_and_scale(scene: Scene, config: GlobalAugConfig, rng: np.random.Generator) -> Scene:
    if rng.random() < config.flip_probability:
        scene = flip_x(scene)
    return scale(scene, float(rng.uniform(*config.scale_range)))


def random_rotation(scene: Scene, config: GlobalAugConfig, rng: np.random.Generator) -> Scene:
    return rotate(scene, float(rng.uniform(*config.rotation_range)))
