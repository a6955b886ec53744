"""Ray-cast synthetic LiDAR scenes written in the KITTI layout (`btc-prep synth`).

A 64-beam spinning LiDAR casts one ray per (beam, azimuth column) against the ground plane and the scene's
primitives (btc_prep.synth_scene); the first hit is the return, so occlusion by other objects and
self-occlusion are exact. Returns are dropped on glass, at grazing incidence and at random; every random
number is a counter-based hash of (seed, frame, ray, stream), so the output does not depend on the number
of threads or processes. The model, label definitions and timings are in docs/synth.md.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numba
import numpy as np

from .errors import InputError
from .geometry import alpha_from_box, lidar_to_camera_boxes, project_boxes_to_image
from .jit import njit
from .kitti import Calib, KittiLayout, Labels, write_calib, write_label, write_velodyne
from .kitti_calib_pool import KITTI_CALIB_POOL, KITTI_GROUND_LINE, KITTI_RING_ELEVATIONS_DEG, LEVEL_RIG_ENTRY
from .runtime import OutputStage, map_frames
from .synth_scene import (
    F_COS, F_DROP, F_REFL, F_SIDE_DROP, F_SIN, F_SX, F_SY, F_SZ, F_TYPE, F_X, F_Y, F_Z, PRIM_BOX,
    GroundPlane, SceneObject, SynthConfig, sample_scene,
)

# Owner codes of a ray, besides object indices (labelled objects first, then occluders).
OWNER_NONE = -1  # no return: nothing within range, or the return was dropped
OWNER_GROUND = -2

def kitti_calib() -> Calib:
    """The one calibration of LevelRig frames: KITTI's 2011_09_26 drives."""
    return KITTI_CALIB_POOL[LEVEL_RIG_ENTRY].calib()


def beam_elevations(config: SynthConfig) -> np.ndarray:
    """Beam elevation angles in radians, top beam first.

    "hdl64": like the HDL-64E, an upper block (half the beams) from elevation_max_deg down to -8.33 deg
    and a lower block from -8.83 deg down to elevation_min_deg; "linear": evenly spaced.
    """
    n, top, bottom = config.n_beams, config.elevation_max_deg, config.elevation_min_deg
    if config.beam_layout == "linear" or not bottom < -8.83 < -8.33 < top:
        return np.radians(np.linspace(top, bottom, n))
    upper = n // 2
    return np.radians(np.concatenate([np.linspace(top, -8.33, upper), np.linspace(-8.83, bottom, n - upper)]))


def azimuth_grid(config: SynthConfig) -> tuple[float, float, np.ndarray]:
    """(first column edge, column width, column-centre azimuths), radians; azimuth 0 is +x, +y is left."""
    fov = math.radians(config.fov_deg)
    n = max(1, round(config.fov_deg / config.azimuth_step_deg))
    step = fov / n
    start = -fov / 2
    return start, step, start + (np.arange(n) + 0.5) * step


# ----------------------------------------------------------------------------------------------
# sensor rigs: where a frame's calibration, ground plane and beams come from
def rect_ground_plane(calib: Calib, a: float, b: float) -> GroundPlane:
    """The LiDAR-frame plane of the rectified-camera ground y = a + b z (camera y points down).

    A LiDAR point p maps to q = M p + t (calib.velo_to_rect); m . q = a with m = (0, 1, -b) is the plane, so in
    the LiDAR frame (M^T m) . p = a - m . t, scaled here to a unit normal pointing up (+z).
    """
    m = np.array([0.0, 1.0, -b])
    rt = calib.velo_to_rect
    normal = rt[:3, :3].T @ m
    offset = a - m @ rt[:3, 3]
    scale = -1.0 / np.linalg.norm(normal)  # camera-down -> LiDAR-up
    nx, ny, nz = (float(v) for v in normal * scale)
    return GroundPlane((nx, ny, nz), float(offset * scale))


@dataclass(frozen=True)
class FrameGeometry:
    """What one frame is cast and labelled with: calibration, ground plane (LiDAR frame), beam elevations."""

    calib: Calib
    ground: GroundPlane
    elevations: np.ndarray  # radians, top beam first


class Rig:
    """A sensor rig of `btc-prep synth` frames: gives each frame its FrameGeometry."""

    name = ""

    def frame_geometry(self, config: SynthConfig, frame_index: int) -> FrameGeometry:
        raise NotImplementedError


class LevelRig(Rig):
    """The baseline scene: KITTI's 2011_09_26 calibration for every frame, the ground level in the LiDAR
    frame at z = -sensor_height, the beams of config.beam_layout. Explicit scenes (cast_scene,
    frame_from_scene without a geometry) use it, and bench_sim2real measures it as the baseline."""

    name = "level"

    def frame_geometry(self, config: SynthConfig, frame_index: int) -> FrameGeometry:
        return FrameGeometry(kitti_calib(), GroundPlane.level(config.sensor_height), beam_elevations(config))


class KittiRig(Rig):
    """KITTI's own geometry, from the real sample (btc_prep.kitti_calib_pool): each frame draws one of the
    sample's 13 calib files (a hash of seed and frame, so the three distinct calibrations appear as often as
    in the sample), its ground is level in the rectified camera frame where KITTI's labels put it
    (KITTI_GROUND_LINE; slightly tilted in the LiDAR frame), and it has the 64 rings measured on the scans.
    config.sensor_height and the beam fields are not used."""

    name = "kitti"

    def frame_geometry(self, config: SynthConfig, frame_index: int) -> FrameGeometry:
        calib = pool_calib(config.seed, frame_index)
        return FrameGeometry(calib, rect_ground_plane(calib, *KITTI_GROUND_LINE),
                             np.radians(np.array(KITTI_RING_ELEVATIONS_DEG)))


RIGS: dict[str, Rig] = {rig.name: rig for rig in (KittiRig(), LevelRig())}


def pool_calib(seed: int, frame_index: int) -> Calib:
    """The calibration of frame `frame_index`: the calib file of one of the pool's sample frames."""
    files = [entry for entry in KITTI_CALIB_POOL for _ in entry.frames]
    # Its own hash stream: the ray randomness keys on frame_key(seed, frame) directly.
    return files[_mix64_py(frame_key(seed, frame_index) ^ 0xC2B2AE3D27D4EB4F) % len(files)].calib()


# ----------------------------------------------------------------------------------------------
# counter-based random numbers
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MASK64 = (1 << 64) - 1


def _mix64_py(x: int) -> int:
    x &= _MASK64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & _MASK64
    return x ^ (x >> 31)


def frame_key(seed: int, frame_index: int) -> int:
    """64-bit key of one frame's ray randomness."""
    return _mix64_py(_mix64_py(seed ^ 0x9E3779B97F4A7C15) + frame_index)


@numba.njit(inline="always")
def _mix64(x):
    x = (x ^ (x >> np.uint64(30))) * _M1
    x = (x ^ (x >> np.uint64(27))) * _M2
    return x ^ (x >> np.uint64(31))


@numba.njit(inline="always")
def _uniform(key, ray, stream):
    """Uniform in (0, 1) from (key, ray, stream); no state shared between rays."""
    h = _mix64(key ^ _mix64(np.uint64(ray) * _GOLDEN + np.uint64(stream)))
    return (np.float64(h >> np.uint64(11)) + 0.5) * (1.0 / 9007199254740992.0)


@numba.njit(inline="always")
def _gauss_pair(key, ray, stream):
    """Two independent standard normals (Box-Muller) from streams `stream` and `stream + 1`."""
    radius = math.sqrt(-2.0 * math.log(_uniform(key, ray, stream)))
    angle = 2.0 * math.pi * _uniform(key, ray, stream + 1)
    return radius * math.cos(angle), radius * math.sin(angle)


# ----------------------------------------------------------------------------------------------
# ray / primitive intersection
@numba.njit(inline="always")
def _slab(o, d, half, k, tmin, tmax, axis):
    if abs(d) < 1e-12:
        if abs(o) > half:
            return tmin, -np.inf, axis
        return tmin, tmax, axis
    t1 = (-half - o) / d
    t2 = (half - o) / d
    if t1 > t2:
        t1, t2 = t2, t1
    if t1 > tmin:
        tmin = t1
        axis = k
    tmax = min(tmax, t2)
    return tmin, tmax, axis


@numba.njit(inline="always")
def _ray_box(ox, oy, oz, dx, dy, dz, prims, p):
    """Entry distance of a ray into an oriented box (inf: miss or origin inside), |cos incidence|, side face."""
    c, s = prims[p, F_COS], prims[p, F_SIN]
    rx, ry, rz = ox - prims[p, F_X], oy - prims[p, F_Y], oz - prims[p, F_Z]
    lox, loy = rx * c + ry * s, -rx * s + ry * c
    ldx, ldy = dx * c + dy * s, -dx * s + dy * c
    tmin, tmax, axis = -np.inf, np.inf, -1
    tmin, tmax, axis = _slab(lox, ldx, prims[p, F_SX] / 2, 0, tmin, tmax, axis)
    tmin, tmax, axis = _slab(loy, ldy, prims[p, F_SY] / 2, 1, tmin, tmax, axis)
    tmin, tmax, axis = _slab(rz, dz, prims[p, F_SZ] / 2, 2, tmin, tmax, axis)
    if tmax < tmin or tmin <= 1e-9:
        return np.inf, 0.0, False
    # The entry face's normal is the local axis `axis`, so |cos incidence| is that direction component.
    cos_inc = abs(ldx) if axis == 0 else (abs(ldy) if axis == 1 else abs(dz))
    return tmin, cos_inc, axis != 2


@numba.njit(inline="always")
def _ray_cylinder(ox, oy, oz, dx, dy, dz, prims, p):
    """Entry distance into a vertical cylinder (lateral surface or caps), |cos incidence|, side surface."""
    r = prims[p, F_SX] / 2
    z0 = prims[p, F_Z] - prims[p, F_SZ] / 2
    z1 = prims[p, F_Z] + prims[p, F_SZ] / 2
    rx, ry = ox - prims[p, F_X], oy - prims[p, F_Y]
    best, cos_inc, side = np.inf, 0.0, False
    a = dx * dx + dy * dy
    if a > 1e-18:
        b = rx * dx + ry * dy
        disc = b * b - a * (rx * rx + ry * ry - r * r)
        if disc >= 0.0:
            t = (-b - math.sqrt(disc)) / a
            z = oz + t * dz
            if t > 1e-9 and z0 <= z <= z1:
                best = t
                cos_inc = abs(((rx + t * dx) * dx + (ry + t * dy) * dy) / r)
                side = True
    if abs(dz) > 1e-12:
        for zc in (z0, z1):
            t = (zc - oz) / dz
            if 1e-9 < t < best:
                px, py = rx + t * dx, ry + t * dy
                if px * px + py * py <= r * r:
                    best, cos_inc, side = t, abs(dz), False
    return best, min(cos_inc, 1.0), side


@numba.njit(inline="always")
def _ray_prim(ox, oy, oz, dx, dy, dz, prims, p):
    if prims[p, F_TYPE] == PRIM_BOX:
        return _ray_box(ox, oy, oz, dx, dy, dz, prims, p)
    return _ray_cylinder(ox, oy, oz, dx, dy, dz, prims, p)


@njit()
def _ray_prims_kernel(origins, dirs, prims, t_out, cos_out, side_out):
    for i in range(origins.shape[0]):
        for p in range(prims.shape[0]):
            t, c, s = _ray_prim(origins[i, 0], origins[i, 1], origins[i, 2], dirs[i, 0], dirs[i, 1], dirs[i, 2],
                                prims, p)
            t_out[i, p] = t
            cos_out[i, p] = c
            side_out[i, p] = s


@dataclass
class RayHits:
    """Per (ray, primitive): entry distance t (inf for a miss), |cos incidence|, whether a side face was hit."""

    t: np.ndarray
    cos_incidence: np.ndarray
    side: np.ndarray


def ray_primitive_hits(origins: np.ndarray, directions: np.ndarray, primitives: np.ndarray) -> RayHits:
    """Intersect R rays (unit directions) with P primitives exactly as the caster does; arrays are (R, P)."""
    origins = np.ascontiguousarray(origins, dtype=np.float64).reshape(-1, 3)
    directions = np.ascontiguousarray(directions, dtype=np.float64).reshape(-1, 3)
    prims = np.ascontiguousarray(primitives, dtype=np.float64)
    shape = (len(origins), len(prims))
    hits = RayHits(np.empty(shape), np.empty(shape), np.empty(shape, dtype=np.bool_))
    if len(origins) and len(prims):
        _ray_prims_kernel(origins, directions, prims, hits.t, hits.cos_incidence, hits.side)
    return hits


# ----------------------------------------------------------------------------------------------
# the caster
@numba.njit(inline="always")
def _keep_probability(cos_inc, side, drop, side_drop, random_drop, graze_start, cos_graze_start, graze_max):
    keep = (1.0 - random_drop) * (1.0 - drop)
    if side:
        keep *= 1.0 - side_drop
    if cos_inc < cos_graze_start:
        g = (math.acos(cos_inc) - graze_start) / (0.5 * math.pi - graze_start)
        keep *= 1.0 - graze_max * g * g
    return keep


@njit(parallel=True)
def _cast_kernel(elev, az, prims, owner, n_labelled, col_ptr, col_idx, params, key,
                 out_points, out_owner, alone, ground_normal=None):
    """The ground is the plane ground_normal . p = params[0] (unit normal pointing up, the sensor above it);
    without ground_normal it is level, z = params[0], and the arithmetic is exactly the level-only kernel's
    (0 * dx + 0 * dy + 1 * dz == dz in IEEE arithmetic), so level scenes keep their bytes."""
    ground_d, max_range, noise_std, noise_clip = params[0], params[1], params[2], params[3]
    random_drop, graze_start, graze_max = params[4], params[5], params[6]
    ground_refl, intensity_noise = params[7], params[8]
    if ground_normal is None:
        gnx, gny, gnz = 0.0, 0.0, 1.0
    else:
        gnx, gny, gnz = ground_normal[0], ground_normal[1], ground_normal[2]
    cos_graze_start = math.cos(graze_start)
    n_cols = az.shape[0]
    cos_az, sin_az = np.cos(az), np.sin(az)
    for b in numba.prange(elev.shape[0]):
        ce, dz = math.cos(elev[b]), math.sin(elev[b])
        for c in range(n_cols):
            dx, dy = ce * cos_az[c], ce * sin_az[c]
            ray = b * n_cols + c
            u = _uniform(key, ray, 0)
            best_t, best_owner, best_prim, best_cos, best_side = max_range, OWNER_NONE, -1, 0.0, False
            dn = gnx * dx + gny * dy + gnz * dz
            if dn < 0.0 and ground_d / dn < best_t:
                best_t, best_owner, best_cos = ground_d / dn, OWNER_GROUND, -dn
            # An object alone (with the ground) is seen when it is nearer than the ground and max range.
            limit = best_t
            # Primitives of one object are contiguous in the column list: track each object's nearest hit.
            cur_owner, cur_prim, cur_t, cur_cos, cur_side = -1, -1, np.inf, 0.0, False
            end = col_ptr[c + 1]
            for k in range(col_ptr[c], end + 1):
                p = col_idx[k] if k < end else -1
                o = owner[p] if k < end else -1
                if k == end or o != cur_owner:
                    if cur_prim >= 0 and cur_t < limit:
                        if cur_owner < n_labelled:
                            kp = _keep_probability(cur_cos, cur_side, prims[cur_prim, F_DROP],
                                                   prims[cur_prim, F_SIDE_DROP], random_drop, graze_start,
                                                   cos_graze_start, graze_max)
                            if u < kp:
                                alone[b, cur_owner] += 1
                        if cur_t < best_t:
                            best_t, best_owner, best_prim, best_cos, best_side = (cur_t, cur_owner, cur_prim,
                                                                                  cur_cos, cur_side)
                    if k == end:
                        break
                    cur_owner, cur_prim, cur_t = o, -1, np.inf
                t, cs, sd = _ray_prim(0.0, 0.0, 0.0, dx, dy, dz, prims, p)
                if t < cur_t:
                    cur_t, cur_prim, cur_cos, cur_side = t, p, cs, sd
            out_owner[b, c] = OWNER_NONE
            if best_owner == OWNER_NONE:
                continue
            drop, side_drop, refl = 0.0, 0.0, ground_refl
            if best_owner != OWNER_GROUND:
                drop = prims[best_prim, F_DROP]
                side_drop = prims[best_prim, F_SIDE_DROP]
                refl = prims[best_prim, F_REFL]
            keep = _keep_probability(best_cos, best_side, drop, side_drop, random_drop, graze_start,
                                     cos_graze_start, graze_max)
            if u >= keep:
                continue
            n_range, n_intensity = _gauss_pair(key, ray, 1)
            r = best_t + min(max(noise_std * n_range, -noise_clip), noise_clip)
            out_points[b, c, 0] = r * dx
            out_points[b, c, 1] = r * dy
            out_points[b, c, 2] = r * dz
            # Lambertian-like falloff with a floor: grazing surfaces still return some signal.
            inten = refl * (0.3 + 0.7 * best_cos) + intensity_noise * n_intensity
            out_points[b, c, 3] = min(max(inten, 0.0), 1.0)
            out_owner[b, c] = best_owner


def _column_lists(prims: np.ndarray, config: SynthConfig) -> tuple[np.ndarray, np.ndarray]:
    """CSR lists of the primitives each azimuth column can hit (BEV angular extent seen from the sensor).

    Within a column, primitives keep their table order, so each object's primitives stay contiguous.
    """
    start, step, centres = azimuth_grid(config)
    n_cols = len(centres)
    full = config.fov_deg >= 360.0
    cols_per_prim = []
    for row in prims:
        cx, cy = row[F_X], row[F_Y]
        centre = math.atan2(cy, cx)
        if row[F_TYPE] == PRIM_BOX:
            hl, hw = row[F_SX] / 2, row[F_SY] / 2
            c, s = row[F_COS], row[F_SIN]
            lx, ly = -cx * c - cy * s, cx * s - cy * c
            inside = abs(lx) <= hl and abs(ly) <= hw
            corners = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
            angles = np.arctan2(cy + corners[:, 0] * s + corners[:, 1] * c, cx + corners[:, 0] * c - corners[:, 1] * s)
            rel = (angles - centre + np.pi) % (2 * np.pi) - np.pi
            lo, hi = centre + rel.min(), centre + rel.max()
        else:
            d, r = math.hypot(cx, cy), row[F_SX] / 2
            inside = d <= r * 1.001
            half = math.asin(min(r / d, 1.0)) if not inside else np.pi
            lo, hi = centre - half, centre + half
        if inside or hi - lo >= np.pi:
            cols = np.arange(n_cols)
        else:
            # One column of slack either side absorbs rounding at the edges.
            c_lo = math.floor((lo - start) / step - 0.5) - 1
            c_hi = math.ceil((hi - start) / step - 0.5) + 1
            cols = np.arange(c_lo, c_hi + 1)
            cols = np.unique(cols % n_cols) if full else cols[(cols >= 0) & (cols < n_cols)]
        cols_per_prim.append(cols)
    counts = np.array([len(c) for c in cols_per_prim], dtype=np.int64)
    col = np.concatenate(cols_per_prim) if len(cols_per_prim) else np.zeros(0, np.int64)
    prim = np.repeat(np.arange(len(prims)), counts)
    order = np.lexsort((prim, col))
    ptr = np.zeros(n_cols + 1, dtype=np.int64)
    np.cumsum(np.bincount(col, minlength=n_cols), out=ptr[1:])
    return ptr, prim[order].astype(np.int32)


@dataclass
class CastResult:
    """Returns of one scan. owner: object index (labelled objects first, then occluders) or OWNER_GROUND.

    visible_hits[j]: returns of labelled object j in the full scene; unoccluded_hits[j]: returns it would
    give with only itself and the ground in the scene (same rays, same dropout draws).
    """

    points: np.ndarray  # (N, 4) float32 x, y, z, intensity
    owner: np.ndarray  # (N,) int32
    visible_hits: np.ndarray  # (M,) int64
    unoccluded_hits: np.ndarray  # (M,) int64


def cast_scene(objects: list[SceneObject], occluders: list[SceneObject], config: SynthConfig, seed: int,
               frame_index: int = 0, geometry: FrameGeometry | None = None) -> CastResult:
    """Cast every ray of one scan at an explicit scene (labelled objects and unlabelled occluders).

    geometry gives the ground plane and beams (None: LevelRig's, the ground the make_* builders default to)."""
    geometry = geometry or LevelRig().frame_geometry(config, frame_index)
    entities = list(objects) + list(occluders)
    tables = [e.primitives for e in entities]
    prims = np.ascontiguousarray(np.concatenate(tables) if tables else np.zeros((0, 13)))
    owner = np.repeat(np.arange(len(entities), dtype=np.int32), [len(t) for t in tables]).astype(np.int32)
    ptr, idx = _column_lists(prims, config)
    elev = np.ascontiguousarray(geometry.elevations, dtype=np.float64)
    _, _, az = azimuth_grid(config)
    params = np.array([
        geometry.ground.offset, config.max_range, config.range_noise_std, config.range_noise_clip,
        config.random_dropout, math.radians(config.grazing_start_deg), config.grazing_dropout_max,
        config.ground_reflectance, config.intensity_noise_std,
    ])
    out_points = np.empty((len(elev), len(az), 4), dtype=np.float32)
    out_owner = np.empty((len(elev), len(az)), dtype=np.int32)
    alone = np.zeros((len(elev), max(len(objects), 1)), dtype=np.int64)
    _cast_kernel(elev, az, prims, owner, len(objects), ptr, idx, params, np.uint64(frame_key(seed, frame_index)),
                 out_points, out_owner, alone, np.array(geometry.ground.normal))
    hit = out_owner != OWNER_NONE
    points = out_points[hit]
    point_owner = out_owner[hit]
    visible = np.bincount(point_owner[point_owner >= 0], minlength=len(entities))[:len(objects)]
    return CastResult(points, point_owner, visible.astype(np.int64), alone.sum(axis=0)[:len(objects)])


# ----------------------------------------------------------------------------------------------
# labels
def occlusion_level(visible: np.ndarray, unoccluded: np.ndarray, thresholds: tuple[float, float] = (0.8, 0.4)
                    ) -> np.ndarray:
    """KITTI occlusion 0/1/2 from the visible fraction visible / unoccluded of an object's LiDAR returns.

    fraction > thresholds[0] -> 0 (fully visible), > thresholds[1] -> 1 (partly), else 2 (largely
    occluded); an object with no visible return is 2 (KITTI's 3, "unknown", is not used).
    """
    visible = np.asarray(visible, dtype=np.float64)
    unoccluded = np.asarray(unoccluded, dtype=np.float64)
    fraction = np.divide(visible, unoccluded, out=np.zeros_like(visible), where=unoccluded > 0)
    level = np.full(len(visible), 2, dtype=np.int64)
    level[fraction > thresholds[1]] = 1
    level[fraction > thresholds[0]] = 0
    level[visible == 0] = 2
    return level


def box_truncation(boxes: np.ndarray, calib: Calib, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(clipped 2D boxes, truncation = 1 - clipped area / unclipped area of the projected 3D box).

    Truncation is 1 for a box whose projection misses the image (or that lies behind the camera).
    """
    full = project_boxes_to_image(boxes, calib)
    clipped = project_boxes_to_image(boxes, calib, image_size)

    def area(b: np.ndarray) -> np.ndarray:
        return np.clip(b[:, 2] - b[:, 0], 0, None) * np.clip(b[:, 3] - b[:, 1], 0, None)

    a_full, a_clip = area(full), area(clipped)
    trunc = np.ones(len(boxes))
    ok = a_full > 0
    trunc[ok] = 1.0 - a_clip[ok] / a_full[ok]
    return clipped, np.clip(trunc, 0.0, 1.0)


@dataclass
class SynthFrame:
    """One generated frame. Row j of labels, boxes_lidar, visible_hits, unoccluded_hits is one object.

    Only objects whose 3D box projects into the image are labelled (KITTI labels only what the camera
    sees); point_object[i] is the label row that produced point i, or -1 (ground, occluders, unlabelled).
    """

    frame_id: str
    points: np.ndarray  # (N, 4) float32
    point_object: np.ndarray  # (N,) int32
    labels: Labels
    boxes_lidar: np.ndarray  # (M, 7) LiDAR boxes of the labels
    visible_hits: np.ndarray  # (M,)
    unoccluded_hits: np.ndarray  # (M,)
    calib: Calib
    image_size: tuple[int, int]


def frame_from_scene(objects: list[SceneObject], occluders: list[SceneObject], config: SynthConfig, seed: int,
                     frame_index: int = 0, geometry: FrameGeometry | None = None) -> SynthFrame:
    """Cast an explicit scene and derive its KITTI labels (geometry None: LevelRig's, as in cast_scene)."""
    geometry = geometry or LevelRig().frame_geometry(config, frame_index)
    calib = geometry.calib
    cast = cast_scene(objects, occluders, config, seed, frame_index, geometry)
    boxes = np.array([o.box for o in objects]).reshape(-1, 7)
    bbox, trunc = box_truncation(boxes, calib, config.image_size)
    keep = np.flatnonzero(trunc < 1.0)
    boxes = boxes[keep]
    location, dims, rotation_y = lidar_to_camera_boxes(boxes, calib)
    visible, unoccluded = cast.visible_hits[keep], cast.unoccluded_hits[keep]
    labels = Labels(
        names=[objects[i].kind for i in keep],
        truncated=trunc[keep],
        occluded=occlusion_level(visible, unoccluded, config.occlusion_thresholds),
        alpha=alpha_from_box(boxes, calib),
        bbox=bbox[keep],
        dimensions=dims,
        location=location,
        rotation_y=rotation_y,
    )
    row_of = np.full(len(objects) + len(occluders), -1, dtype=np.int32)
    row_of[keep] = np.arange(len(keep), dtype=np.int32)
    point_object = np.full(len(cast.owner), -1, dtype=np.int32)
    entity = cast.owner >= 0
    point_object[entity] = row_of[cast.owner[entity]]
    width, height = config.image_size
    return SynthFrame(f"{frame_index:06d}", cast.points, point_object, labels, boxes, visible, unoccluded, calib,
                      (width, height))


def scene_rng(config: SynthConfig, frame_index: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([config.seed, frame_index]))


def generate_frame(config: SynthConfig, frame_index: int, rig: Rig = RIGS["kitti"]) -> SynthFrame:
    """Frame `frame_index` of the dataset defined by config and rig (a pure function of the three)."""
    geometry = rig.frame_geometry(config, frame_index)
    objects, occluders = sample_scene(config, scene_rng(config, frame_index), geometry.ground)
    return frame_from_scene(objects, occluders, config, config.seed, frame_index, geometry)


# ----------------------------------------------------------------------------------------------
# dataset
def write_frame(layout: KittiLayout, frame: SynthFrame) -> None:
    write_velodyne(layout.velodyne(frame.frame_id), frame.points)
    write_label(layout.label(frame.frame_id), frame.labels)
    write_calib(layout.calib(frame.frame_id), frame.calib)


@dataclass
class FrameStats:
    points: int
    classes: list[str]
    occluded: list[int]


@dataclass
class SynthSummary:
    root: Path
    frames: int
    train: int
    val: int
    points: int
    objects: dict[str, int] = field(default_factory=dict)
    occlusion: dict[int, int] = field(default_factory=dict)  # occlusion level -> objects
    seconds: float = 0.0

    @property
    def frames_per_second(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")

    def format(self) -> str:
        per_class = ", ".join(f"{k} {v}" for k, v in sorted(self.objects.items())) or "none"
        occ = ", ".join(f"{k}: {v}" for k, v in sorted(self.occlusion.items())) or "none"
        return (f"{self.frames} frames ({self.train} train, {self.val} val) in {self.root}\n"
                f"points: {self.points} ({self.points / max(self.frames, 1):.0f} per frame)\n"
                f"objects: {per_class}\nocclusion levels: {occ}\n"
                f"{self.seconds:.1f} s, {self.frames_per_second:.1f} frames/s")


def _make_and_write(root: Path, config: SynthConfig, rig: Rig, frame_index: int) -> FrameStats:
    frame = generate_frame(config, frame_index, rig)
    write_frame(KittiLayout(root), frame)
    return FrameStats(len(frame.points), list(frame.labels.names), [int(v) for v in frame.labels.occluded])


def _worker_task(args: tuple[Path, SynthConfig, Rig, int]) -> FrameStats:
    return _make_and_write(*args)


SYNTH_MARKER = "synth.json"


def write_dataset(root: str | Path, config: SynthConfig, progress: bool = True, workers: int = 1,
                  rig: Rig = RIGS["kitti"]) -> SynthSummary:
    """Generate config.frames frames of `rig` into ROOT/training/{velodyne,label_2,calib} and ROOT/ImageSets.

    Each file depends only on (config, frame index), so a re-run with the same config gives identical bytes
    whatever `workers` is. The frames are staged and appear together; files of frames beyond config.frames
    from an earlier run are left as they are (ImageSets lists only the new frames). ROOT/synth.json marks the
    folder as ours: a folder holding any other dataset is refused, so real scans are never written over.
    """
    root = Path(root)
    if ((root / "training").exists() or (root / "ImageSets").exists()) and not (root / SYNTH_MARKER).is_file():
        raise InputError(root, f"holds a dataset that btc-prep synth did not write (no {SYNTH_MARKER}); refusing "
                               "to write over it, choose a new or empty --out")
    t0 = time.perf_counter()
    final = KittiLayout(root)
    with OutputStage(root) as stage:
        tasks = [(stage.stage_dir, config, rig, i) for i in range(config.frames)]
        stats = list(map_frames(_worker_task, tasks, workers, desc="synth", progress=progress))
        ids = [f"{i:06d}" for i in range(config.frames)]
        for fid in ids:
            for path in (final.velodyne(fid), final.label(fid), final.calib(fid)):
                stage.file(path)  # written by the worker at this staged path already
        n_train = math.floor(config.frames * config.train_fraction + 0.5)
        for split, part in (("train", ids[:n_train]), ("val", ids[n_train:])):
            stage.file(final.image_set(split)).write_text("".join(f"{i}\n" for i in part))
        stage.file(root / SYNTH_MARKER).write_text(json.dumps({**asdict(config), "rig": rig.name}, sort_keys=True)
                                                   + "\n")
    summary = SynthSummary(root, config.frames, n_train, config.frames - n_train, sum(s.points for s in stats),
                           seconds=time.perf_counter() - t0)
    for s in stats:
        for name, occ in zip(s.classes, s.occluded):
            summary.objects[name] = summary.objects.get(name, 0) + 1
            summary.occlusion[occ] = summary.occlusion.get(occ, 0) + 1
    return summary
