"""Slow, direct reference implementations that tests compare the fast code with (benchmarks time them too):
dense distance matrices and Python sets for the shape heuristic H, whole-grid array operations for the
occupancy labels. They are kept out of the packages because nothing but a check runs them."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from btc_prep.heuristic import ShapeConfig, SourcePool, Target, candidates
from btc_prep.labels import BORROWED, IN_BOX, OBSERVED, OWN, REGION, LabelConfig, OccupancyLabels, label_and_weight, \
    pack_shapes
from btc_prep.spherical import OCCLUDED, OCCUPIED, SIGNAL_MISS, SphericalGrid, centre_tables, height_filter, \
    surface_band


# ----------------------------------------------------------------------------------------------
# the shape heuristic H(A, B) (btc_prep/heuristic.py)
@dataclass(frozen=True)
class PairTerms:
    chamfer: float
    iou: float
    extra: int
    total: float


def brute_force_terms(a_cloud: np.ndarray, a_dims: np.ndarray, b_cloud: np.ndarray, b_dims: np.ndarray,
                      config: ShapeConfig) -> PairTerms:
    """H(A, B) by direct evaluation: dense distance matrix, corner-based box overlap, voxel sets."""
    a = np.asarray(a_cloud, dtype=np.float64)[:, :3]
    b = np.asarray(b_cloud, dtype=np.float64)[:, :3]
    chamfer = 0.0
    for lo in range(0, len(a), 512):
        d2 = ((a[lo:lo + 512, None, :] - b[None, :, :]) ** 2).sum(axis=-1)
        chamfer += float(np.sqrt(d2.min(axis=1)).sum()) if len(b) else np.inf
    if config.chamfer_reduce == "mean" and len(a):
        chamfer /= len(a)
    lo_a, hi_a = -np.asarray(a_dims) / 2, np.asarray(a_dims) / 2
    lo_b, hi_b = -np.asarray(b_dims) / 2, np.asarray(b_dims) / 2
    inter = float(np.prod(np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0, None)))
    iou = inter / (float(np.prod(a_dims)) + float(np.prod(b_dims)) - inter)
    vox_a = {tuple(v) for v in np.floor(a / config.voxel_size).astype(int)}
    vox_b = {tuple(v) for v in np.floor(b / config.voxel_size).astype(int)}
    if config.fit == "clip":
        vox_b = {v for v in vox_b if all(abs((i + 0.5) * config.voxel_size) <= h for i, h in zip(v, hi_a))}
    extra = len(vox_b - vox_a)
    total = chamfer - config.alpha * iou + (config.beta / extra if extra else np.inf)
    return PairTerms(chamfer, iou, extra, total)


def brute_force_select(target: Target, pool: SourcePool, config: ShapeConfig, exclude: int = -1
                       ) -> list[tuple[int, PairTerms]]:
    """Top-k (source, terms) by (H, index) over the same candidates as select_sources, evaluated directly."""
    scored = []
    for c in candidates(target, pool, config, exclude):
        terms = brute_force_terms(target.cloud, target.dims, pool.source_cloud(int(c)), pool.dims[c], config)
        if np.isfinite(terms.total):
            scored.append((terms.total, int(c), terms))
    scored.sort(key=lambda e: (e[0], e[1]))
    return [(c, t) for _, c, t in scored[:config.num_sources]]


# ----------------------------------------------------------------------------------------------
# occupancy labels (btc_prep/labels.py compute_labels)
def compute_labels_numpy(points: np.ndarray, boxes: np.ndarray, shapes: Sequence[np.ndarray],
                         num_own: Sequence[int] | np.ndarray, grid: SphericalGrid = SphericalGrid(),
                         config: LabelConfig = LabelConfig()) -> OccupancyLabels:
    """The same labels as compute_labels by whole-grid array operations (slow; no numba)."""
    points = np.asarray(points)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    shape_pts, offsets, own = pack_shapes(shapes, num_own)
    r0, dr, p0, dp, t0, dt, n_r, n_phi, n_theta, wraps = grid.params

    def to_index(xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        rho2 = x * x + y * y
        ir = np.floor((np.sqrt(rho2 + z * z) - r0) / dr).astype(np.int64)
        it = np.floor((np.arctan2(z, np.sqrt(rho2)) - t0) / dt).astype(np.int64)
        ip = np.floor((np.arctan2(y, x) - p0) / dp).astype(np.int64)
        if wraps:
            ip %= n_phi
        ok = (ir >= 0) & (ir < n_r) & (it >= 0) & (it < n_theta) & (ip >= 0) & (ip < n_phi)
        return np.stack([ir, ip, it], axis=1), ok

    xyz = np.asarray(points[:, :3], dtype=np.float64)
    idx, ok = to_index(xyz)
    occupied = np.zeros(grid.shape, dtype=bool)
    occupied[idx[ok, 0], idx[ok, 1], idx[ok, 2]] = True
    has_hit = occupied.any(axis=0)
    occluded = np.cumsum(occupied, axis=0) > 0
    k = config.region.sm_neighbourhood
    padded = np.pad(has_hit.astype(np.int32), ((k, k), (0, 0)), mode="wrap" if wraps else "constant")
    padded = np.pad(padded, ((0, 0), (k, k)), mode="constant")
    count = sum(padded[k + a:k + a + n_phi, k + b:k + b + n_theta] for a in range(-k, k + 1) for b in range(-k, k + 1))
    sm_rays = ~has_hit & (count >= config.region.sm_min_neighbours)
    flags = (occluded * OCCLUDED | (~occluded & sm_rays[None]) * SIGNAL_MISS | occupied * OCCUPIED).astype(np.uint8)
    if config.region.ground_cut or config.region.surface_band:
        keep = np.ones(grid.shape, dtype=bool)
        if config.region.ground_cut:
            keep &= height_filter(occupied, grid, config.region)
        if config.region.surface_band:
            keep &= surface_band(occupied, grid, config.region.band)
        flags[~keep] &= ~REGION

    # observed object surfaces
    for j, box in enumerate(boxes):
        local = xyz - box[:3]
        c, s = math.cos(box[6]), math.sin(box[6])
        inside = ok & (np.abs(local[:, 0] * c + local[:, 1] * s) <= box[3] / 2) \
            & (np.abs(-local[:, 0] * s + local[:, 1] * c) <= box[4] / 2) & (np.abs(local[:, 2]) <= box[5] / 2)
        flags[idx[inside, 0], idx[inside, 1], idx[inside, 2]] |= OBSERVED
        pts = shape_pts[offsets[j]:offsets[j + 1]]
        world = np.stack([pts[:, 0] * c - pts[:, 1] * s + box[0], pts[:, 0] * s + pts[:, 1] * c + box[1],
                          pts[:, 2] + box[2]], axis=1)
        sidx, sok = to_index(world)
        is_own = np.arange(len(pts)) < own[j]
        for sel, bit in ((sok & is_own, OWN), (sok & ~is_own, BORROWED)):
            flags[sidx[sel, 0], sidx[sel, 1], sidx[sel, 2]] |= bit
    # voxel centres in boxes, over the whole grid
    r, cos_p, sin_p, cos_t, sin_t = centre_tables(grid)
    rc = r[:, None, None] * cos_t[None, None, :]
    cx = rc * cos_p[None, :, None]
    cy = rc * sin_p[None, :, None]
    cz = np.broadcast_to(r[:, None, None] * sin_t[None, None, :], grid.shape)
    for box in boxes:
        x, y, z = cx - box[0], cy - box[1], cz - box[2]
        c, s = math.cos(box[6]), math.sin(box[6])
        inside = (np.abs(z) <= box[5] / 2) & (np.abs(x * c + y * s) <= box[3] / 2) \
            & (np.abs(-x * s + y * c) <= box[4] / 2)
        flags[inside] |= IN_BOX
    listed = ((flags & OCCUPIED) != 0) | (((flags & REGION) != 0) & ((flags & (IN_BOX | OWN | BORROWED | OBSERVED)) != 0))
    coords = np.argwhere(listed).astype(np.int16)
    vflags = flags[listed]
    label, weight = label_and_weight(vflags, config)
    return OccupancyLabels(grid=grid, config=config, coords=coords, flags=vflags, label=label, weight=weight)
