"""Slow, direct reference implementations that tests compare the fast code with (benchmarks time them too):
dense distance matrices and Python sets for the shape heuristic H, whole-grid array operations for the
occupancy labels. They are kept out of the packages because nothing but a check runs them.

They are written from the definitions (paper Sec. 3.1, Eq. 5-8; docs/occupancy.md and docs/shapes.md) in plain
numpy and share no code with btc_prep or btc_model: only data containers (configs, SphericalGrid's fields,
SourcePool's objects, OccupancyLabels) and the flag constants are imported."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from btc_prep.heuristic import ShapeConfig, SourcePool, Target
from btc_prep.labels import BORROWED, IN_BOX, OBSERVED, OWN, LabelConfig, OccupancyLabels
from btc_prep.spherical import OCCLUDED, OCCUPIED, SIGNAL_MISS, RegionConfig, SphericalGrid

REGION = OCCLUDED | SIGNAL_MISS


# ----------------------------------------------------------------------------------------------
# the shape heuristic H(A, B) (btc_prep/heuristic.py)
@dataclass(frozen=True)
class PairTerms:
    chamfer: float
    iou: float
    extra: int
    total: float


def centred_box_iou(a_dims: np.ndarray, b_dims: np.ndarray) -> float:
    """IoU of two boxes with the same centre and yaw, from their corners."""
    lo_a, hi_a = -np.asarray(a_dims, dtype=np.float64) / 2, np.asarray(a_dims, dtype=np.float64) / 2
    lo_b, hi_b = -np.asarray(b_dims, dtype=np.float64) / 2, np.asarray(b_dims, dtype=np.float64) / 2
    inter = float(np.prod(np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0, None)))
    return inter / (float(np.prod(a_dims)) + float(np.prod(b_dims)) - inter)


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
    hi_a = np.asarray(a_dims) / 2
    iou = centred_box_iou(a_dims, b_dims)
    vox_a = {tuple(v) for v in np.floor(a / config.voxel_size).astype(int)}
    vox_b = {tuple(v) for v in np.floor(b / config.voxel_size).astype(int)}
    if config.fit == "clip":
        vox_b = {v for v in vox_b if all(abs((i + 0.5) * config.voxel_size) <= h for i, h in zip(v, hi_a))}
    extra = len(vox_b - vox_a)
    total = chamfer - config.alpha * iou + (config.beta / extra if extra else np.inf)
    return PairTerms(chamfer, iou, extra, total)


def source_cloud(pool: SourcePool, i: int, config: ShapeConfig) -> np.ndarray:
    """What H compares of source i (docs/shapes.md, Clouds): its own plus mirrored points, without those lower
    than ground_clearance above the box's bottom face."""
    objects = pool.objects
    cloud = np.concatenate([np.asarray(objects.own(i), dtype=np.float64)[:, :3].reshape(-1, 3),
                            np.asarray(objects.mirrored(i), dtype=np.float64)[:, :3].reshape(-1, 3)])
    if config.ground_clearance > 0:
        cloud = cloud[cloud[:, 2] >= -float(objects.dims[i][2]) / 2 + config.ground_clearance]
    return cloud


def brute_force_candidates(target: Target, pool: SourcePool, config: ShapeConfig, exclude: int = -1) -> list[int]:
    """The sources H is evaluated on (docs/shapes.md, Which sources are valid): not `exclude`, at least
    min_points own LiDAR points, a non-empty cloud; with topk, the topk of them with the largest size IoU
    (equal IoUs: the lower pool index first), in pool order."""
    valid = [i for i in range(len(pool.objects)) if i != exclude
             and int(pool.objects.num_points[i]) >= config.min_points and len(source_cloud(pool, i, config))]
    if config.topk is not None and len(valid) > config.topk:
        by_iou = sorted(valid, key=lambda i: (-centred_box_iou(target.dims, pool.objects.dims[i]), i))
        valid = sorted(by_iou[:config.topk])
    return valid


def brute_force_select(target: Target, pool: SourcePool, config: ShapeConfig, exclude: int = -1
                       ) -> list[tuple[int, PairTerms]]:
    """Top-k (source, terms) by (H, index) over the candidates, every H evaluated directly."""
    scored = []
    for c in brute_force_candidates(target, pool, config, exclude):
        terms = brute_force_terms(target.cloud, target.dims, source_cloud(pool, c, config), pool.objects.dims[c],
                                  config)
        if np.isfinite(terms.total):
            scored.append((terms.total, c, terms))
    scored.sort(key=lambda e: (e[0], e[1]))
    return [(c, t) for _, c, t in scored[:config.num_sources]]


# ----------------------------------------------------------------------------------------------
# occupancy labels (btc_prep/labels.py compute_labels)
@dataclass(frozen=True)
class Bins:
    """A SphericalGrid's bins from its fields (docs/occupancy.md, Grid): bins per axis = extent / voxel rounded
    half up, splitting the half-open range exactly; angles in radians."""

    r0: float
    dr: float
    p0: float
    dp: float
    t0: float
    dt: float
    n_r: int
    n_phi: int
    n_theta: int
    wraps: bool  # a full circle of azimuth: phi bins 0 and n_phi - 1 are neighbours

    @staticmethod
    def of(grid: SphericalGrid) -> Bins:
        (r_lo, r_hi), (p_lo, p_hi), (t_lo, t_hi) = grid.r_range, grid.phi_range, grid.theta_range
        n = [max(1, math.floor(extent / size + 0.5))
             for extent, size in zip((r_hi - r_lo, p_hi - p_lo, t_hi - t_lo), grid.voxel_size)]
        p0, t0 = math.radians(p_lo), math.radians(t_lo)
        return Bins(r_lo, (r_hi - r_lo) / n[0], p0, (math.radians(p_hi) - p0) / n[1], t0,
                    (math.radians(t_hi) - t0) / n[2], n[0], n[1], n[2], p_hi - p_lo >= 360.0 - 1e-9)

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.n_r, self.n_phi, self.n_theta

    def index(self, xyz: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Eq. 5 and floor binning: (N, 3) (i_r, i_phi, i_theta) and whether the point is inside the grid."""
        x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
        rho2 = x * x + y * y
        ir = np.floor((np.sqrt(rho2 + z * z) - self.r0) / self.dr).astype(np.int64)
        it = np.floor((np.arctan2(z, np.sqrt(rho2)) - self.t0) / self.dt).astype(np.int64)
        ip = np.floor((np.arctan2(y, x) - self.p0) / self.dp).astype(np.int64)
        if self.wraps:
            ip %= self.n_phi
        ok = (ir >= 0) & (ir < self.n_r) & (it >= 0) & (it < self.n_theta) & (ip >= 0) & (ip < self.n_phi)
        return np.stack([ir, ip, it], axis=1), ok

    def centres(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Dense voxel-centre x, y, z (x = r cos(theta) cos(phi), y = r cos(theta) sin(phi), z = r sin(theta))
        and rho = r cos(theta)."""
        r = (self.r0 + (np.arange(self.n_r) + 0.5) * self.dr)[:, None, None]
        phi = (self.p0 + (np.arange(self.n_phi) + 0.5) * self.dp)[None, :, None]
        theta = (self.t0 + (np.arange(self.n_theta) + 0.5) * self.dt)[None, None, :]
        x = r * np.cos(theta) * np.cos(phi)
        y = r * np.cos(theta) * np.sin(phi)
        z = np.broadcast_to(r * np.sin(theta), self.shape)
        return x, y, z, np.broadcast_to(r * np.cos(theta), self.shape)


def ground_cut_numpy(occupied: np.ndarray, bins: Bins, region: RegionConfig) -> np.ndarray:
    """Dense keep-mask of RegionConfig.ground_cut: centre z at or above the lowest occupied centre z of its
    horizontal ring (rings dr wide in rho from r0; everything closer than r0 one ring), clamped to at least
    ground_floor (ground_floor where the ring has no return), and below ceiling. A centre's z and rho depend on
    (i_r, i_theta) only, so the rings are found on that plane."""
    _, _, z, rho = (a[:, 0, :] for a in bins.centres())
    ring = np.maximum(np.floor((rho - bins.r0) / bins.dr).astype(np.int64), -1)
    hit = occupied.any(axis=1)  # (i_r, i_theta) cells with an occupied voxel at some phi
    floor = np.full(z.shape, region.ground_floor)
    for k in np.unique(ring):
        in_ring = ring == k
        if (in_ring & hit).any():
            floor[in_ring] = max(float(z[in_ring & hit].min()), region.ground_floor)
    keep = (z >= floor) & (z < region.ceiling)
    return np.broadcast_to(keep[:, None, :], occupied.shape)


def surface_band_numpy(occupied: np.ndarray, bins: Bins, band: tuple[int, int, int]) -> np.ndarray:
    """Dense keep-mask of RegionConfig.surface_band: an occupied voxel 0..band[0] r-bins in front, within
    +-band[1] phi bins (cyclic on a full circle) and +-band[2] theta bins. One window offset at a time."""
    keep = np.zeros(bins.shape, dtype=bool)
    occ = np.argwhere(occupied)
    for a in range(band[0] + 1):
        for b in range(-band[1], band[1] + 1):
            for c in range(-band[2], band[2] + 1):
                r, p, t = occ[:, 0] + a, occ[:, 1] + b, occ[:, 2] + c
                if bins.wraps:
                    p = p % bins.n_phi
                ok = (r < bins.n_r) & (p >= 0) & (p < bins.n_phi) & (t >= 0) & (t < bins.n_theta)
                keep[r[ok], p[ok], t[ok]] = True
    return keep


def label_and_weight_numpy(flags: np.ndarray, config: LabelConfig) -> tuple[np.ndarray, np.ndarray]:
    """O and w_v of voxels from their flag bits (docs/occupancy.md, Label and Weights)."""
    def has(bit) -> np.ndarray:
        return (flags & bit) != 0

    in_region = has(OCCLUDED) | has(SIGNAL_MISS)
    label = in_region & (has(OWN) | has(BORROWED))
    if config.delta_mode == "shape_miss":  # the unobserved part of an object's extent
        delta = (has(IN_BOX) | has(OWN) | has(BORROWED)) & ~has(OBSERVED)
    elif config.delta_mode == "borrowed":  # positives holding borrowed points only
        delta = has(BORROWED) & ~has(OWN) & ~has(OBSERVED)
    elif config.delta_mode == "code":  # negatives whose voxel centre is in a box
        delta = ~label & has(IN_BOX)
    else:
        raise ValueError(config.delta_mode)
    weight = np.zeros(flags.shape, dtype=np.float32)
    weight[in_region] = 1.0
    weight[in_region & delta] = np.float32(config.delta)
    return label.astype(np.uint8), weight


@dataclass(frozen=True)
class DenseLabels:
    """Every voxel's flag bits, O and w_v (w_v = 0 outside the region), as dense (n_r, n_phi, n_theta)."""

    flags: np.ndarray
    label: np.ndarray
    weight: np.ndarray

    @property
    def region(self) -> np.ndarray:
        return (self.flags & REGION) != 0

    @property
    def listed(self) -> np.ndarray:
        """Occupied voxels, and region voxels with any of IN_BOX, OWN, BORROWED, OBSERVED."""
        return ((self.flags & OCCUPIED) != 0) | (self.region & ((self.flags & (IN_BOX | OWN | BORROWED | OBSERVED))
                                                               != 0))

    def sparse(self, grid: SphericalGrid, config: LabelConfig) -> OccupancyLabels:
        """The listed voxels, in linear-key order, as OccupancyLabels."""
        listed = self.listed
        return OccupancyLabels(grid=grid, config=config, coords=np.argwhere(listed).astype(np.int16),
                               flags=self.flags[listed], label=self.label[listed], weight=self.weight[listed])


def dense_labels_numpy(points: np.ndarray, boxes: np.ndarray, shapes: Sequence[np.ndarray],
                       num_own: Sequence[int] | np.ndarray, grid: SphericalGrid = SphericalGrid(),
                       config: LabelConfig = LabelConfig()) -> DenseLabels:
    """The labels of compute_labels over the whole grid, by array operations on dense arrays (slow; no numba)."""
    bins = Bins.of(grid)
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    idx, ok = bins.index(xyz)
    occupied = np.zeros(bins.shape, dtype=bool)
    occupied[idx[ok, 0], idx[ok, 1], idx[ok, 2]] = True
    # R_OC: at or behind the first return of the ray; R_SM: empty rays with enough neighbours with a return
    has_hit = occupied.any(axis=0)
    occluded = np.cumsum(occupied, axis=0) > 0
    k = config.region.sm_neighbourhood
    padded = np.pad(has_hit.astype(np.int32), ((k, k), (0, 0)), mode="wrap" if bins.wraps else "constant")
    padded = np.pad(padded, ((0, 0), (k, k)), mode="constant")
    count = sum(padded[k + a:k + a + bins.n_phi, k + b:k + b + bins.n_theta]
                for a in range(-k, k + 1) for b in range(-k, k + 1))
    sm_rays = ~has_hit & (count >= config.region.sm_min_neighbours)
    flags = (occluded * OCCLUDED | (~occluded & sm_rays[None]) * SIGNAL_MISS | occupied * OCCUPIED).astype(np.uint8)
    if config.region.ground_cut or config.region.surface_band:
        keep = np.ones(bins.shape, dtype=bool)
        if config.region.ground_cut:
            keep &= ground_cut_numpy(occupied, bins, config.region)
        if config.region.surface_band:
            keep &= surface_band_numpy(occupied, bins, config.region.band)
        flags[~keep] &= ~REGION

    # observed object surfaces, and S-bar placed at its box (rotated by the yaw, moved to the centre)
    if len(shapes) != len(boxes) or len(num_own) != len(boxes):
        raise ValueError("one shape and one num_own per box")
    for box, shape, n_own in zip(boxes, shapes, num_own):
        local = xyz - box[:3]
        c, s = math.cos(box[6]), math.sin(box[6])
        inside = ok & (np.abs(local[:, 0] * c + local[:, 1] * s) <= box[3] / 2) \
            & (np.abs(-local[:, 0] * s + local[:, 1] * c) <= box[4] / 2) & (np.abs(local[:, 2]) <= box[5] / 2)
        flags[idx[inside, 0], idx[inside, 1], idx[inside, 2]] |= OBSERVED
        pts = np.asarray(shape, dtype=np.float64)
        pts = pts.reshape(0, 3) if pts.size == 0 else pts[:, :3]
        world = np.stack([pts[:, 0] * c - pts[:, 1] * s + box[0], pts[:, 0] * s + pts[:, 1] * c + box[1],
                          pts[:, 2] + box[2]], axis=1)
        sidx, sok = bins.index(world)
        is_own = np.arange(len(pts)) < int(n_own)
        for sel, bit in ((sok & is_own, OWN), (sok & ~is_own, BORROWED)):
            flags[sidx[sel, 0], sidx[sel, 1], sidx[sel, 2]] |= bit
    # voxel centres inside a box (faces inclusive), over the whole grid
    cx, cy, cz, _ = bins.centres()
    r = bins.r0 + (np.arange(bins.n_r) + 0.5) * bins.dr
    for box in boxes:
        # a centre inside the box is at most half its diagonal from the box centre, so its r is within that
        # of the box centre's (a cut to r bins that keeps every candidate, with 1 cm to spare)
        reach = math.sqrt(box[3] ** 2 + box[4] ** 2 + box[5] ** 2) / 2 + 0.01
        near = np.flatnonzero(np.abs(r - math.sqrt(box[0] ** 2 + box[1] ** 2 + box[2] ** 2)) <= reach)
        if not len(near):
            continue
        rows = slice(near[0], near[-1] + 1)
        x, y, z = cx[rows] - box[0], cy[rows] - box[1], cz[rows] - box[2]
        c, s = math.cos(box[6]), math.sin(box[6])
        inside = (np.abs(z) <= box[5] / 2) & (np.abs(x * c + y * s) <= box[3] / 2) \
            & (np.abs(-x * s + y * c) <= box[4] / 2)
        flags[rows][inside] |= IN_BOX
    label, weight = label_and_weight_numpy(flags, config)
    return DenseLabels(flags=flags, label=label, weight=weight)


def compute_labels_numpy(points: np.ndarray, boxes: np.ndarray, shapes: Sequence[np.ndarray],
                         num_own: Sequence[int] | np.ndarray, grid: SphericalGrid = SphericalGrid(),
                         config: LabelConfig = LabelConfig()) -> OccupancyLabels:
    """The listed voxels of dense_labels_numpy, in linear-key order, as OccupancyLabels."""
    return dense_labels_numpy(points, boxes, shapes, num_own, grid, config).sparse(grid, config)


# The rows of the paper's Tables 4 and 5 as config values: (occupancy.source, coords, integration, fusion_layers,
# fuse_fgeo) of each variant.
PAPER_VARIANTS = {
    "BtcDet": ("learned", "spherical", "soft", (1, 2), True),
    "BtcDet_1": ("none", "spherical", "soft", (), False),
    "BtcDet_2": ("region_map", "spherical", "soft", (1, 2), True),
    "BtcDet_3": ("learned", "cartesian", "soft", (1, 2), True),
    "BtcDet_4": ("learned", "spherical", "hard", (1, 2), True),
    "BtcDet_5": ("learned", "spherical", "soft", (), True),
    "BtcDet_6": ("learned", "spherical", "soft", (1, 2), False),
    "BtcDet_7": ("learned", "spherical", "soft", (1,), True),
    "BtcDet_8": ("learned", "spherical", "soft", (1, 2, 3), True),
}
