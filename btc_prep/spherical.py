"""Spherical voxel grid (paper Eq. 5), voxelization, and the regions R_OC (occluded) and R_SM (signal miss).

Voxel coordinates are integer triples (i_r, i_phi, i_theta); dense arrays over the grid have shape
(n_r, n_phi, n_theta) and sparse voxel lists are sorted by the linear key (i_r * n_phi + i_phi) * n_theta + i_theta.
Ranges are half-open [min, max) on every axis; points outside the grid are ignored. See docs/occupancy.md.
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from .jit import njit

# Region / voxel flag bits shared by the whole occupancy pipeline (labels.py adds bits 8..64).
OCCLUDED = np.uint8(1)      # in R_OC: at or behind the first return of its (phi, theta) ray
SIGNAL_MISS = np.uint8(2)   # in R_SM: on an empty ray that borders rays with returns in the range view
OCCUPIED = np.uint8(4)      # holds at least one LiDAR point


@dataclass(frozen=True)
class SphericalGrid:
    """An evenly spaced (r, phi, theta) grid; angles in degrees. Defaults: the paper's KITTI grid (Sec. 4).

    The number of bins per axis is extent / voxel_size rounded half up; the bins then split the range exactly, so the
    effective bin (`bin_size`) can differ from the paper's rounded voxel size by < 1 %: for KITTI
    0.52 deg -> 81.38 / 157 = 0.5183 deg and 0.42 deg -> 20.6 / 49 = 0.4204 deg, which are the sizes of the
    released code's support grid (214 x 157 x 49).
    """

    voxel_size: tuple[float, float, float] = (0.32, 0.52, 0.42)  # (metres, degrees, degrees)
    r_range: tuple[float, float] = (2.24, 70.72)                 # metres
    phi_range: tuple[float, float] = (-40.69, 40.69)             # azimuth, degrees, atan2(y, x)
    theta_range: tuple[float, float] = (-16.60, 4.00)            # elevation, degrees
    name: str = "kitti"

    @staticmethod
    def kitti() -> SphericalGrid:
        return SphericalGrid()

    @staticmethod
    def waymo() -> SphericalGrid:
        return SphericalGrid(voxel_size=(0.32, 0.81, 0.31), r_range=(2.94, 74.00), phi_range=(-180.0, 180.0),
                             theta_range=(-33.80, 6.00), name="waymo")

    @staticmethod
    def kitti_coarse() -> SphericalGrid:
        """The KITTI extent at twice the bin size on every axis (1/8 of the voxels): for CPU smoke runs."""
        return SphericalGrid(voxel_size=(0.64, 1.04, 0.84), name="kitti_coarse")

    @staticmethod
    def waymo_coarse() -> SphericalGrid:
        """The Waymo extent at twice the bin size on every axis (1/8 of the voxels): for CPU smoke runs."""
        return replace(SphericalGrid.waymo(), voxel_size=(0.64, 1.62, 0.62), name="waymo_coarse")

    @staticmethod
    def named(name: str) -> SphericalGrid:
        presets = {"kitti": SphericalGrid.kitti, "waymo": SphericalGrid.waymo,
                   "kitti_coarse": SphericalGrid.kitti_coarse, "waymo_coarse": SphericalGrid.waymo_coarse}
        if name not in presets:
            raise ValueError(f"unknown grid {name!r}; expected one of {sorted(presets)}")
        return presets[name]()

    @property
    def shape(self) -> tuple[int, int, int]:
        extents = (self.r_range[1] - self.r_range[0], self.phi_range[1] - self.phi_range[0],
                   self.theta_range[1] - self.theta_range[0])
        # round half up: the paper's 81.38 deg / 0.52 deg = 156.5 -> 157 bins, as in the released code
        n_r, n_phi, n_theta = (max(1, math.floor(e / s + 0.5)) for e, s in zip(extents, self.voxel_size))
        return n_r, n_phi, n_theta

    @property
    def num_voxels(self) -> int:
        n_r, n_phi, n_theta = self.shape
        return n_r * n_phi * n_theta

    @property
    def phi_wraps(self) -> bool:
        """True for a full circle of azimuth: phi bin 0 and bin n_phi - 1 are neighbours."""
        return self.phi_range[1] - self.phi_range[0] >= 360.0 - 1e-9

    @property
    def params(self) -> tuple[float, float, float, float, float, float, int, int, int, bool]:
        """(r0, dr, phi0, dphi, theta0, dtheta, n_r, n_phi, n_theta, phi_wraps), angles in radians: the
        flat form the numba kernels take."""
        n_r, n_phi, n_theta = self.shape
        p0, p1 = math.radians(self.phi_range[0]), math.radians(self.phi_range[1])
        t0, t1 = math.radians(self.theta_range[0]), math.radians(self.theta_range[1])
        return (float(self.r_range[0]), (self.r_range[1] - self.r_range[0]) / n_r, p0, (p1 - p0) / n_phi,
                t0, (t1 - t0) / n_theta, n_r, n_phi, n_theta, self.phi_wraps)

    @property
    def bin_size(self) -> tuple[float, float, float]:
        """Effective (metres, degrees, degrees) bin size."""
        _, dr, _, dp, _, dt, *_ = self.params
        return dr, math.degrees(dp), math.degrees(dt)

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(d: dict) -> SphericalGrid:
        return SphericalGrid(voxel_size=tuple(d["voxel_size"]), r_range=tuple(d["r_range"]),
                             phi_range=tuple(d["phi_range"]), theta_range=tuple(d["theta_range"]),
                             name=d.get("name", "custom"))


# ----------------------------------------------------------------------------------------------
# coordinate transforms
def cartesian_to_spherical(xyz: np.ndarray) -> np.ndarray:
    """(N, >=3) x, y, z -> (N, 3) r, phi = atan2(y, x), theta = atan2(z, sqrt(x^2 + y^2)); radians (Eq. 5)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    x, y, z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    rho = np.sqrt(x * x + y * y)
    return np.stack([np.sqrt(x * x + y * y + z * z), np.arctan2(y, x), np.arctan2(z, rho)], axis=1)


def spherical_to_cartesian(rpt: np.ndarray) -> np.ndarray:
    """(N, 3) r, phi, theta (radians) -> (N, 3) x = r cos(theta) cos(phi), y = r cos(theta) sin(phi),
    z = r sin(theta)."""
    rpt = np.asarray(rpt, dtype=np.float64)
    r, phi, theta = rpt[:, 0], rpt[:, 1], rpt[:, 2]
    return np.stack([r * np.cos(theta) * np.cos(phi), r * np.cos(theta) * np.sin(phi), r * np.sin(theta)], axis=1)


@njit(inline="always")
def voxel_of(x: float, y: float, z: float, params) -> tuple[int, int, int]:
    """Voxel index of one Cartesian point, or (-1, -1, -1) when it is outside the grid."""
    r0, dr, p0, dp, t0, dt, n_r, n_phi, n_theta, wraps = params
    rho2 = x * x + y * y
    r = math.sqrt(rho2 + z * z)
    ir = math.floor((r - r0) / dr)
    if ir < 0 or ir >= n_r:
        return -1, -1, -1
    it = math.floor((math.atan2(z, math.sqrt(rho2)) - t0) / dt)
    if it < 0 or it >= n_theta:
        return -1, -1, -1
    ip = math.floor((math.atan2(y, x) - p0) / dp)
    if wraps:
        ip %= n_phi
    elif ip < 0 or ip >= n_phi:
        return -1, -1, -1
    return ir, ip, it


@njit()
def _voxel_indices(xyz: np.ndarray, params, out: np.ndarray) -> None:
    p0, dp, n_phi, wraps = params[2], params[3], params[7], params[9]
    # A narrow azimuth range (the KITTI camera FOV) rejects most of a full scan; a half-plane test with a
    # small angular margin is much cheaper than atan2 and never rejects a point the exact test would keep.
    narrow = (not wraps) and n_phi * dp < math.pi - 0.02
    lo, hi = p0 - 0.01, p0 + n_phi * dp + 0.01
    cl, sl, ch, sh = math.cos(lo), math.sin(lo), math.cos(hi), math.sin(hi)
    for i in range(xyz.shape[0]):
        x, y, z = float(xyz[i, 0]), float(xyz[i, 1]), float(xyz[i, 2])
        if narrow and (cl * y - sl * x < 0.0 or ch * y - sh * x > 0.0):
            out[i, 0] = -1
            out[i, 1] = -1
            out[i, 2] = -1
            continue
        ir, ip, it = voxel_of(x, y, z, params)
        out[i, 0] = ir
        out[i, 1] = ip
        out[i, 2] = it


def voxel_indices(points: np.ndarray, grid: SphericalGrid) -> np.ndarray:
    """(N, >=3) Cartesian points -> (N, 3) int32 (i_r, i_phi, i_theta); rows of -1 for points outside the grid.

    Computed in float64 whatever the input dtype."""
    points = np.asarray(points)
    if points.dtype not in (np.float32, np.float64):
        points = points.astype(np.float64)
    out = np.empty((len(points), 3), dtype=np.int32)
    _voxel_indices(points, grid.params, out)
    return out


def linear_key(coords: np.ndarray, grid: SphericalGrid) -> np.ndarray:
    """(K, 3) voxel coordinates -> int64 keys (i_r * n_phi + i_phi) * n_theta + i_theta (the sort order)."""
    _, n_phi, n_theta = grid.shape
    c = np.asarray(coords, dtype=np.int64)
    return (c[:, 0] * n_phi + c[:, 1]) * n_theta + c[:, 2]


def voxel_centres(coords: np.ndarray, grid: SphericalGrid) -> np.ndarray:
    """(K, 3) voxel coordinates -> (K, 3) centres (r, phi, theta), radians."""
    r0, dr, p0, dp, t0, dt, *_ = grid.params
    c = np.asarray(coords, dtype=np.float64)
    return np.stack([r0 + (c[:, 0] + 0.5) * dr, p0 + (c[:, 1] + 0.5) * dp, t0 + (c[:, 2] + 0.5) * dt], axis=1)


def voxel_centres_cartesian(coords: np.ndarray, grid: SphericalGrid) -> np.ndarray:
    """(K, 3) voxel coordinates -> (K, 3) Cartesian centres x, y, z (LiDAR frame)."""
    return spherical_to_cartesian(voxel_centres(coords, grid))


# ----------------------------------------------------------------------------------------------
# voxelization
@dataclass(frozen=True)
class SphericalVoxels:
    """Non-empty voxels of one scan, sorted by linear key."""

    coords: np.ndarray       # (V, 3) int16 (i_r, i_phi, i_theta)
    features: np.ndarray     # (V, 4) float32 mean x, y, z, intensity of the points inside
    num_points: np.ndarray   # (V,) int32
    point_voxel: np.ndarray  # (N,) int32 row in coords of each input point; -1 outside the grid


def voxelize(points: np.ndarray, grid: SphericalGrid) -> SphericalVoxels:
    """Spherical voxelization with mean (x, y, z, intensity) features; points outside the grid are ignored."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 4:
        raise ValueError(f"points must be (N, 4) x, y, z, intensity; got {points.shape}")
    idx = voxel_indices(points, grid)
    valid = np.flatnonzero(idx[:, 0] >= 0)
    keys = linear_key(idx[valid], grid)
    order = np.argsort(keys, kind="stable")
    sorted_keys = keys[order]
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]]) if len(keys) else np.zeros(0, int)
    counts = np.diff(np.r_[starts, len(keys)])
    feats = points[valid[order], :4].astype(np.float64)
    sums = np.add.reduceat(feats, starts, axis=0) if len(keys) else np.zeros((0, 4))
    point_voxel = np.full(len(points), -1, dtype=np.int32)
    point_voxel[valid[order]] = np.repeat(np.arange(len(starts), dtype=np.int32), counts)
    coords = idx[valid[order][starts]].astype(np.int16)
    return SphericalVoxels(coords=coords, features=(sums / counts[:, None]).astype(np.float32),
                           num_points=counts.astype(np.int32), point_voxel=point_voxel)


# ----------------------------------------------------------------------------------------------
# regions
@dataclass(frozen=True)
class RegionConfig:
    """How R_OC and R_SM are formed.

    sm_neighbourhood: half-width k of the (2k+1) x (2k+1) range-view window around an empty ray.
    sm_min_neighbours: an empty ray is signal miss when at least this many rays of its window have a return
        (the released code: window 3 x 3, per-ray hit counts summed, sum > 1).
    ground_cut / ground_floor / ceiling: the released code's height filter
        (../shared/reference/original_implementation_notes.md §2.2 step 5), off by default:
        keep region voxels whose centre z is >= the lowest occupied voxel centre z of the same horizontal ring
        (rings of width dr in sqrt(x^2 + y^2); at least ground_floor; ground_floor for rings with no return)
        and < ceiling.
    surface_band / band: the released code's band behind observed surfaces (§2.2 step 6), off by default: keep region
        voxels that have an occupied voxel at 0..band[0] bins in front of them along r, within +-band[1] phi
        bins and +-band[2] theta bins.
    """

    sm_neighbourhood: int = 1
    sm_min_neighbours: int = 2
    ground_cut: bool = False
    ground_floor: float = -3.0
    ceiling: float = 1.0
    surface_band: bool = False
    band: tuple[int, int, int] = (4, 4, 2)

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(d: dict) -> RegionConfig:
        d = dict(d)
        d["band"] = tuple(d["band"])
        return RegionConfig(**d)


@dataclass(frozen=True)
class Regions:
    """R_OC and R_SM of one scan."""

    grid: SphericalGrid
    flags: np.ndarray        # (n_r, n_phi, n_theta) uint8: OCCLUDED | SIGNAL_MISS | OCCUPIED bits
    first_hit: np.ndarray    # (n_phi, n_theta) int16: r bin of the first return of each ray; n_r when none
    signal_miss: np.ndarray  # (n_phi, n_theta) bool: the R_SM rays
    config: RegionConfig = field(default_factory=RegionConfig)

    @property
    def mask(self) -> np.ndarray:
        """Dense bool of R_OC u R_SM (after the optional filters)."""
        return (self.flags & (OCCLUDED | SIGNAL_MISS)) != 0

    @property
    def num_occluded(self) -> int:
        return int(np.count_nonzero(self.flags & OCCLUDED))

    @property
    def num_signal_miss(self) -> int:
        return int(np.count_nonzero(self.flags & SIGNAL_MISS))


@njit()
def _fill_regions(idx: np.ndarray, n_r: int, n_phi: int, n_theta: int, wraps: bool, k: int, min_nb: int,
                  flags: np.ndarray, first_hit: np.ndarray, sm: np.ndarray) -> None:
    """idx: (N, 3) voxel indices (rows with -1 skipped). Fills the dense flags, first hits and R_SM rays."""
    for p in range(n_phi):
        for t in range(n_theta):
            first_hit[p, t] = n_r
    for i in range(idx.shape[0]):
        ir, ip, it = idx[i, 0], idx[i, 1], idx[i, 2]
        if ir < 0:
            continue
        flags[ir, ip, it] |= 4
        first_hit[ip, it] = min(first_hit[ip, it], ir)
    for p in range(n_phi):
        for t in range(n_theta):
            sm[p, t] = False
            if first_hit[p, t] < n_r:
                continue
            count = 0
            for dp in range(-k, k + 1):
                q = p + dp
                if wraps:
                    q %= n_phi
                elif q < 0 or q >= n_phi:
                    continue
                for dt in range(-k, k + 1):
                    u = t + dt
                    if u < 0 or u >= n_theta:
                        continue
                    if first_hit[q, u] < n_r:
                        count += 1
            sm[p, t] = count >= min_nb
    # r outermost so that the writes are contiguous
    for r in range(n_r):
        for p in range(n_phi):
            for t in range(n_theta):
                if r >= first_hit[p, t]:
                    flags[r, p, t] |= 1
                elif sm[p, t]:
                    flags[r, p, t] |= 2


def regions_from_indices(idx: np.ndarray, grid: SphericalGrid, config: RegionConfig = RegionConfig()) -> Regions:
    """Regions from (N, 3) voxel indices of the returns (rows of -1 = outside the grid are skipped)."""
    *_, n_r, n_phi, n_theta, wraps = grid.params
    flags = np.zeros((n_r, n_phi, n_theta), dtype=np.uint8)
    first_hit = np.empty((n_phi, n_theta), dtype=np.int16)
    sm = np.empty((n_phi, n_theta), dtype=np.bool_)
    _fill_regions(np.ascontiguousarray(idx, dtype=np.int32).reshape(-1, 3), n_r, n_phi, n_theta, wraps,
                  int(config.sm_neighbourhood), int(config.sm_min_neighbours), flags, first_hit, sm)
    if config.ground_cut or config.surface_band:
        keep = np.ones(flags.shape, dtype=bool)
        occupied = (flags & OCCUPIED) != 0
        if config.ground_cut:
            keep &= height_filter(occupied, grid, config)
        if config.surface_band:
            keep &= surface_band(occupied, grid, config.band)
        flags[~keep] &= ~(OCCLUDED | SIGNAL_MISS)
    return Regions(grid=grid, flags=flags, first_hit=first_hit, signal_miss=sm, config=config)


def compute_regions(points: np.ndarray, grid: SphericalGrid, config: RegionConfig = RegionConfig()) -> Regions:
    """R_OC and R_SM of a scan (N, >=3), LiDAR frame (sensor at the origin)."""
    return regions_from_indices(voxel_indices(points, grid), grid, config)


def _centre_fields(grid: SphericalGrid) -> tuple[np.ndarray, np.ndarray]:
    """Dense (n_r, 1, n_theta) voxel-centre height z and horizontal distance rho (independent of phi)."""
    r0, dr, _, _, t0, dt, n_r, _, n_theta, _ = grid.params
    r = r0 + (np.arange(n_r) + 0.5) * dr
    theta = t0 + (np.arange(n_theta) + 0.5) * dt
    z = r[:, None, None] * np.sin(theta)[None, None, :]
    rho = r[:, None, None] * np.cos(theta)[None, None, :]
    return z, rho


def height_filter(occupied: np.ndarray, grid: SphericalGrid, config: RegionConfig) -> np.ndarray:
    """Dense bool keep-mask of RegionConfig.ground_cut, from the dense occupied voxels."""
    r0, dr, *_ = grid.params
    n_r = grid.shape[0]
    z, rho = _centre_fields(grid)
    ring = np.clip(np.floor((rho - r0) / dr), -1, n_r - 1).astype(np.int64) + 1  # ring 0: closer than r0
    ring = np.broadcast_to(ring, occupied.shape)
    zz = np.broadcast_to(z, occupied.shape)
    floor = np.full(n_r + 1, np.inf)
    np.minimum.at(floor, ring[occupied], zz[occupied])
    floor = np.where(np.isfinite(floor), np.maximum(floor, config.ground_floor), config.ground_floor)
    return (zz >= floor[ring]) & (zz < config.ceiling)


def _shift(a: np.ndarray, axis: int, offset: int, wrap: bool) -> np.ndarray:
    """out[i] = a[i - offset] along axis (zero fill, or cyclic when wrap)."""
    if wrap:
        return np.roll(a, offset, axis=axis)
    out = np.zeros_like(a)
    n = a.shape[axis]
    if abs(offset) >= n:
        return out
    src = [slice(None)] * a.ndim
    dst = [slice(None)] * a.ndim
    if offset >= 0:
        src[axis], dst[axis] = slice(0, n - offset), slice(offset, n)
    else:
        src[axis], dst[axis] = slice(-offset, n), slice(0, n + offset)
    out[tuple(dst)] = a[tuple(src)]
    return out


def surface_band(occupied: np.ndarray, grid: SphericalGrid, band: tuple[int, int, int]) -> np.ndarray:
    """Dense bool keep-mask of RegionConfig.surface_band (band: r, phi, theta bins), from the occupied voxels."""
    near = occupied.copy()
    for k in range(1, band[0] + 1):
        near |= _shift(occupied, 0, k, False)  # voxel k bins behind an occupied one
    out = near.copy()
    for k in range(1, band[1] + 1):
        out |= _shift(near, 1, k, grid.phi_wraps) | _shift(near, 1, -k, grid.phi_wraps)
    near = out.copy()
    for k in range(1, band[2] + 1):
        out |= _shift(near, 2, k, False) | _shift(near, 2, -k, False)
    return out


# ----------------------------------------------------------------------------------------------
# voxels whose centre lies in a box
@njit()
def _box_index_bounds(box: np.ndarray, params) -> tuple[int, int, int, int, int, int]:
    """Conservative (r_lo, r_hi, p_lo, p_hi, t_lo, t_hi) inclusive bin ranges containing the box; r_lo > r_hi
    when the box misses the grid. p_lo..p_hi may leave [0, n_phi) for a wrapping grid (take it modulo)."""
    r0, dr, p0, dp, t0, dt, n_r, n_phi, n_theta, wraps = params
    cx, cy, cz, l, w, h, yaw = box[0], box[1], box[2], box[3], box[4], box[5], box[6]
    c, s = math.cos(yaw), math.sin(yaw)
    # horizontal distance from the sensor to the footprint rectangle
    lx = -cx * c - cy * s
    ly = cx * s - cy * c
    qx = min(max(lx, -l / 2), l / 2)
    qy = min(max(ly, -w / 2), w / 2)
    rho_min = math.sqrt((lx - qx) ** 2 + (ly - qy) ** 2)
    rho_max = 0.0
    centre_phi = math.atan2(cy, cx)
    d_lo, d_hi = math.inf, -math.inf
    for sx in (-0.5, 0.5):
        for sy in (-0.5, 0.5):
            x = cx + sx * l * c - sy * w * s
            y = cy + sx * l * s + sy * w * c
            rho_max = max(rho_max, math.sqrt(x * x + y * y))
            d = math.atan2(y, x) - centre_phi
            d = (d + math.pi) % (2 * math.pi) - math.pi
            d_lo = min(d_lo, d)
            d_hi = max(d_hi, d)
    zb, zt = cz - h / 2, cz + h / 2
    dz = 0.0 if zb <= 0.0 <= zt else min(abs(zb), abs(zt))
    r_lo = math.floor((math.sqrt(rho_min * rho_min + dz * dz) - r0) / dr)
    r_hi = math.floor((math.sqrt(rho_max * rho_max + max(zb * zb, zt * zt)) - r0) / dr)
    th_lo, th_hi = math.inf, -math.inf
    for z in (zb, zt):
        for rho in (rho_min, rho_max):
            a = math.atan2(z, rho)
            th_lo = min(th_lo, a)
            th_hi = max(th_hi, a)
    t_lo = max(math.floor((th_lo - t0) / dt), 0)
    t_hi = min(math.floor((th_hi - t0) / dt), n_theta - 1)
    r_lo = max(r_lo, 0)
    r_hi = min(r_hi, n_r - 1)
    if rho_min <= 0.0:
        p_lo, p_hi = 0, n_phi - 1
    else:
        p_lo = math.floor((centre_phi + d_lo - p0) / dp)
        p_hi = math.floor((centre_phi + d_hi - p0) / dp)
        if wraps:
            if p_hi - p_lo >= n_phi:
                p_lo, p_hi = 0, n_phi - 1
        else:
            # the azimuth interval may straddle +-pi while the grid does not: clip both unwrapped copies
            lo, hi = p_lo, p_hi
            p_lo, p_hi = max(lo, 0), min(hi, n_phi - 1)
            if p_lo > p_hi:
                shift = round(2 * math.pi / dp)
                p_lo, p_hi = max(lo - shift, 0), min(hi - shift, n_phi - 1)
                if p_lo > p_hi:
                    p_lo, p_hi = max(lo + shift, 0), min(hi + shift, n_phi - 1)
    if t_lo > t_hi or p_lo > p_hi:
        r_lo, r_hi = 1, 0
    return r_lo, r_hi, p_lo, p_hi, t_lo, t_hi


@functools.lru_cache(maxsize=16)
def centre_tables(grid: SphericalGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Voxel-centre r, cos / sin of the centre phi and theta per bin: centre = (r cos(theta) cos(phi),
    r cos(theta) sin(phi), r sin(theta)), evaluated in that order everywhere so all paths agree bit for bit."""
    r0, dr, p0, dp, t0, dt, n_r, n_phi, n_theta, _ = grid.params
    r = r0 + (np.arange(n_r) + 0.5) * dr
    phi = p0 + (np.arange(n_phi) + 0.5) * dp
    theta = t0 + (np.arange(n_theta) + 0.5) * dt
    tables = (r, np.cos(phi), np.sin(phi), np.cos(theta), np.sin(theta))
    for t in tables:
        t.setflags(write=False)
    return tables


@njit()
def _box_voxel_op(boxes: np.ndarray, params, tables, flags: np.ndarray, bit: np.uint8, values: np.ndarray,
                  out: np.ndarray) -> None:
    """For every voxel whose centre is in box b (faces inclusive): flags |= bit, and out[b] = max of values
    (values / out may be empty to skip that part)."""
    r_c, cos_p, sin_p, cos_t, sin_t = tables
    n_phi = params[7]
    do_flags = flags.size > 0
    do_max = out.size > 0
    for b in range(boxes.shape[0]):
        box = boxes[b]
        c, s = math.cos(box[6]), math.sin(box[6])
        hl, hw, hh = box[3] / 2, box[4] / 2, box[5] / 2
        r_lo, r_hi, p_lo, p_hi, t_lo, t_hi = _box_index_bounds(box, params)
        best = -math.inf
        for ir in range(r_lo, r_hi + 1):
            r = r_c[ir]
            for it in range(t_lo, t_hi + 1):
                if abs(r * sin_t[it] - box[2]) > hh:
                    continue
                rc = r * cos_t[it]
                for pp in range(p_lo, p_hi + 1):
                    ip = pp % n_phi
                    x = rc * cos_p[ip] - box[0]
                    y = rc * sin_p[ip] - box[1]
                    if abs(x * c + y * s) <= hl and abs(-x * s + y * c) <= hw:
                        if do_flags:
                            flags[ir, ip, it] |= bit
                        if do_max and values[ir, ip, it] > best:
                            best = values[ir, ip, it]
        if do_max:
            out[b] = best


_NO_FLAGS = np.zeros((0, 0, 0), dtype=np.uint8)
_NO_VALUES = np.zeros((0, 0, 0), dtype=np.float64)
_NO_OUT = np.zeros(0, dtype=np.float64)


def mark_box_voxels(boxes: np.ndarray, grid: SphericalGrid, flags: np.ndarray, bit: np.uint8) -> None:
    """flags |= bit, in place, in every voxel whose centre lies in one of the (M, 7) boxes (faces inclusive);
    flags: dense (n_r, n_phi, n_theta) uint8."""
    boxes = np.ascontiguousarray(np.asarray(boxes, dtype=np.float64).reshape(-1, 7))
    if len(boxes):
        _box_voxel_op(boxes, grid.params, centre_tables(grid), flags, bit, _NO_VALUES, _NO_OUT)


def box_voxel_mask(boxes: np.ndarray, grid: SphericalGrid) -> np.ndarray:
    """Dense (n_r, n_phi, n_theta) bool: the voxel centre lies in at least one (M, 7) box (faces inclusive)."""
    flags = np.zeros(grid.shape, dtype=np.uint8)
    mark_box_voxels(boxes, grid, flags, np.uint8(1))
    return flags != 0


def box_voxel_max(values: np.ndarray, boxes: np.ndarray, grid: SphericalGrid) -> np.ndarray:
    """(M,) max of a dense (n_r, n_phi, n_theta) float array over the voxels whose centre lies in each box;
    -inf for a box that holds no voxel centre."""
    boxes = np.ascontiguousarray(np.asarray(boxes, dtype=np.float64).reshape(-1, 7))
    out = np.full(len(boxes), -np.inf)
    if len(boxes):
        _box_voxel_op(boxes, grid.params, centre_tables(grid), _NO_FLAGS,
                      np.uint8(0), np.ascontiguousarray(values, dtype=np.float64), out)
    return out


def grid_metadata(grid: SphericalGrid, config: RegionConfig) -> str:
    """JSON text of a grid and region config (for Parquet metadata)."""
    return json.dumps({"grid": grid.to_json(), "region": config.to_json()}, sort_keys=True)
