"""btc-prep synth: ray casting against brute force, occlusion, labels, determinism, CLI."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numba
import numpy as np
import pytest
from click.testing import CliRunner

from btc_prep.geometry import camera_to_lidar_boxes, points_in_boxes, wrap_angle
from btc_prep.kitti import KittiLayout, fov_mask, read_calib, read_image_set, read_label, read_velodyne
from btc_prep.kitti_calib_pool import KITTI_CALIB_POOL, KITTI_GROUND_LINE, KITTI_RING_ELEVATIONS_DEG
from btc_prep.synth import (
    OWNER_GROUND, OWNER_NONE, RIGS, FrameGeometry, _cast_kernel, _column_lists, azimuth_grid, beam_elevations,
    cast_scene, frame_from_scene, frame_key, generate_frame, kitti_calib, occlusion_level, pool_calib,
    ray_primitive_hits, rect_ground_plane, write_dataset,
)
from btc_prep.synth_scene import (
    F_DROP, F_SIDE_DROP, F_SZ, F_Z, PRIM_BOX, PRIM_CYLINDER, GroundPlane, SynthConfig, _prim, make_car, make_wall,
    sample_scene,
)
from cli.prep import main

# Small scenes: a coarse azimuth grid keeps each cast cheap; physics does not depend on it.
EXACT = SynthConfig(range_noise_std=0.0, random_dropout=0.0, glass_dropout=0.0, grazing_dropout_max=0.0)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------------------------
# intersection kernels vs ray marching
def _march(origins: np.ndarray, dirs: np.ndarray, inside, t_max: float, step: float) -> np.ndarray:
    """First sample distance along each ray that lies inside the solid (inf if none)."""
    t = np.arange(0.0, t_max, step)
    out = np.full(len(origins), np.inf)
    for i, (o, d) in enumerate(zip(origins, dirs)):
        hit = np.flatnonzero(inside(o + t[:, None] * d))
        if len(hit):
            out[i] = t[hit[0]]
    return out


def _random_rays(rng: np.random.Generator, centre: np.ndarray, spread: np.ndarray, n: int,
                 origin_spread: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """Rays from within +-origin_spread of the origin towards points within +-spread (per axis) of centre."""
    origins = rng.uniform(-1.0, 1.0, (n, 3)) * np.asarray(origin_spread)
    targets = centre + rng.uniform(-1.0, 1.0, (n, 3)) * spread
    dirs = targets - origins
    return origins, dirs / np.linalg.norm(dirs, axis=1, keepdims=True)


@pytest.mark.slow
def test_ray_box_matches_ray_marching():
    rng = np.random.default_rng(7)
    step = 1e-3
    n_hit = 0
    for _ in range(6):
        centre = np.array([rng.uniform(4, 7), rng.uniform(-2, 2), rng.uniform(-1, 1)])
        size = rng.uniform(0.3, 2.5, 3)
        yaw = rng.uniform(-np.pi, np.pi)
        prim = _prim(PRIM_BOX, tuple(centre), tuple(size), yaw, 0.5)[None]
        c, s = math.cos(yaw), math.sin(yaw)

        def local(p):
            d = p - centre
            return np.stack([d[:, 0] * c + d[:, 1] * s, -d[:, 0] * s + d[:, 1] * c, d[:, 2]], axis=1)

        def inside(p):
            return (np.abs(local(p)) <= size / 2).all(axis=1)

        origins, dirs = _random_rays(rng, centre, 0.8 * size, 40)
        hits = ray_primitive_hits(origins, dirs, prim)
        ref = _march(origins, dirs, inside, 12.0, step)
        t = hits.t[:, 0]
        np.testing.assert_array_equal(np.isfinite(t), np.isfinite(ref))
        ok = np.isfinite(t)
        n_hit += ok.sum()
        assert np.all((t[ok] <= ref[ok] + 1e-9) & (ref[ok] - t[ok] <= step + 1e-9))
        # The entry face is the local axis where the hit point touches the box surface.
        q = local(origins[ok] + t[ok, None] * dirs[ok])
        axis = np.argmax(np.abs(q) / (size / 2), axis=1)
        normals_local = np.eye(3)[axis]
        dirs_local = local(centre + dirs[ok])
        np.testing.assert_allclose(hits.cos_incidence[ok, 0], np.abs((normals_local * dirs_local).sum(1)), atol=1e-9)
        np.testing.assert_array_equal(hits.side[ok, 0], axis != 2)
    assert 60 < n_hit < 6 * 40 - 30  # both hits and misses are exercised


def test_ray_cylinder_matches_ray_marching():
    rng = np.random.default_rng(8)
    step = 1e-3
    n_hit = n_cap = 0
    for _ in range(6):
        centre = np.array([rng.uniform(4, 7), rng.uniform(-2, 2), rng.uniform(-1, 1)])
        radius, height = rng.uniform(0.1, 1.2), rng.uniform(0.3, 3.0)
        prim = _prim(PRIM_CYLINDER, tuple(centre), (2 * radius, 2 * radius, height), 0.0, 0.5)[None]

        def inside(p):
            return (np.hypot(p[:, 0] - centre[0], p[:, 1] - centre[1]) <= radius) & \
                (np.abs(p[:, 2] - centre[2]) <= height / 2)

        # Origins up to 5 m above or below, so rays also enter through the caps.
        origins, dirs = _random_rays(rng, centre, 1.3 * np.array([radius, radius, height / 2]), 40, (1.0, 1.0, 5.0))
        hits = ray_primitive_hits(origins, dirs, prim)
        ref = _march(origins, dirs, inside, 12.0, step)
        t = hits.t[:, 0]
        np.testing.assert_array_equal(np.isfinite(t), np.isfinite(ref))
        ok = np.isfinite(t)
        n_hit += ok.sum()
        assert np.all((t[ok] <= ref[ok] + 1e-9) & (ref[ok] - t[ok] <= step + 1e-9))
        p = origins[ok] + t[ok, None] * dirs[ok]
        cap = np.abs(np.abs(p[:, 2] - centre[2]) - height / 2) < 1e-9
        n_cap += cap.sum()
        radial = np.stack([p[:, 0] - centre[0], p[:, 1] - centre[1], np.zeros(len(p))], axis=1) / radius
        normal = np.where(cap[:, None], np.array([0.0, 0.0, 1.0]), radial)
        np.testing.assert_allclose(hits.cos_incidence[ok, 0], np.abs((normal * dirs[ok]).sum(1)), atol=1e-9)
        np.testing.assert_array_equal(hits.side[ok, 0], ~cap)
    assert 60 < n_hit < 6 * 40 - 30 and n_cap > 3


def _exhaustive_first_hit(prims: np.ndarray, owner: np.ndarray, config: SynthConfig, geometry: FrameGeometry
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Per ray (beam-major): first-hit owner and distance over ALL primitives and the ground, no culling."""
    _, _, az = azimuth_grid(config)
    e, a = np.meshgrid(geometry.elevations, az, indexing="ij")
    dirs = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    hits = ray_primitive_hits(np.zeros_like(dirs), dirs, prims)
    # Ray t u meets n . p = d at t = d / (n . u), in front of the sensor when n . u < 0 (d < 0: sensor above).
    dn = dirs @ np.array(geometry.ground.normal)
    with np.errstate(divide="ignore"):
        t_ground = np.where(dn < 0, geometry.ground.offset / dn, np.inf)
    t_all = np.concatenate([hits.t, t_ground[:, None]], axis=1)
    first = np.argmin(t_all, axis=1)
    t = t_all[np.arange(len(dirs)), first]
    who = np.append(owner, OWNER_GROUND)[first]
    who[t >= config.max_range] = -1
    return who, t


@pytest.mark.parametrize("fov, step, rig", [(90.0, 0.08, "level"), (360.0, 0.4, "level"), (90.0, 0.16, "kitti")])
def test_culled_caster_equals_exhaustive_first_hit(fov, step, rig):
    config = dataclasses.replace(EXACT, fov_deg=fov, azimuth_step_deg=step, walls=(2, 3), poles=(3, 6))
    geometry = RIGS[rig].frame_geometry(config, 3)
    objects, occluders = sample_scene(config, np.random.default_rng(11), geometry.ground)
    for o in occluders:
        o.primitives[:, F_DROP] = 0.0  # bushes' porosity
    entities = objects + occluders
    prims = np.concatenate([e.primitives for e in entities])
    owner = np.repeat(np.arange(len(entities)), [len(e.primitives) for e in entities])
    cast = cast_scene(objects, occluders, config, seed=0, geometry=geometry)
    who, t = _exhaustive_first_hit(prims, owner, config, geometry)
    returned = who != -1
    np.testing.assert_array_equal(cast.owner, who[returned])
    np.testing.assert_allclose(np.linalg.norm(cast.points[:, :3], axis=1), t[returned], rtol=1e-6, atol=1e-5)
    assert (cast.owner >= 0).sum() > 1000
    np.testing.assert_array_equal(cast.visible_hits, np.bincount(cast.owner[cast.owner >= 0],
                                                                 minlength=len(entities))[:len(objects)])


# ----------------------------------------------------------------------------------------------
# the ground plane
def _tilted(deg: float, azimuth_deg: float, height: float) -> GroundPlane:
    t, a = math.radians(deg), math.radians(azimuth_deg)
    return GroundPlane((math.sin(t) * math.cos(a), math.sin(t) * math.sin(a), math.cos(t)), -height)


@pytest.mark.parametrize("plane", [_tilted(0.0, 0.0, 1.73), _tilted(3.0, 20.0, 1.6), _tilted(8.0, 200.0, 1.9)])
def test_ground_returns_lie_on_the_plane_at_the_closed_form_range(plane):
    config = dataclasses.replace(EXACT, azimuth_step_deg=0.5, fov_deg=360.0)
    elev = beam_elevations(config)
    cast = cast_scene([], [], config, seed=2, geometry=FrameGeometry(kitti_calib(), plane, elev))
    _, _, az = azimuth_grid(config)
    e, a = np.meshgrid(elev, az, indexing="ij")
    u = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], axis=-1).reshape(-1, 3)
    # The point of ray t u on the plane (n . (t u) = d) by hand: dot products over the components.
    nx, ny, nz = plane.normal
    dn = nx * u[:, 0] + ny * u[:, 1] + nz * u[:, 2]
    with np.errstate(divide="ignore"):
        t = np.where(dn < 0, plane.offset / dn, np.inf)
    expect = t < config.max_range
    assert 0.2 * len(u) < expect.sum() < len(u)
    assert (cast.owner == OWNER_GROUND).all() and len(cast.points) == expect.sum()
    np.testing.assert_allclose(cast.points[:, :3], (t[expect, None] * u[expect]).astype(np.float32), atol=2e-5)
    np.testing.assert_allclose(cast.points[:, :3].astype(np.float64) @ np.array(plane.normal), plane.offset, atol=3e-5)
    # Lambertian term: intensity = reflectance * (0.3 + 0.7 |cos incidence|) with |cos| = -n . u.
    np.testing.assert_allclose(cast.points[:, 3], config.ground_reflectance * (0.3 - 0.7 * dn[expect]), atol=0.1)


def test_level_kernel_without_a_normal_is_bit_identical():
    """The Waymo writer calls the kernel without ground_normal: it must give what (0, 0, 1) gives, bit for bit."""
    config = dataclasses.replace(SynthConfig(), azimuth_step_deg=0.3)
    objects, occluders = sample_scene(config, np.random.default_rng(4))
    entities = objects + occluders
    prims = np.ascontiguousarray(np.concatenate([e.primitives for e in entities]))
    owner = np.repeat(np.arange(len(entities), dtype=np.int32), [len(e.primitives) for e in entities])
    ptr, idx = _column_lists(prims, config)
    elev, (_, _, az) = beam_elevations(config), azimuth_grid(config)
    params = np.array([-config.sensor_height, config.max_range, config.range_noise_std, config.range_noise_clip,
                       config.random_dropout, math.radians(config.grazing_start_deg), config.grazing_dropout_max,
                       config.ground_reflectance, config.intensity_noise_std])
    outs = []
    for normal in (None, np.array([0.0, 0.0, 1.0])):
        points = np.zeros((len(elev), len(az), 4), dtype=np.float32)
        who = np.empty((len(elev), len(az)), dtype=np.int32)
        alone = np.zeros((len(elev), len(objects)), dtype=np.int64)
        args = (elev, az, prims, owner, len(objects), ptr, idx, params, np.uint64(frame_key(0, 1)), points, who, alone)
        _cast_kernel(*args) if normal is None else _cast_kernel(*args, normal)
        outs.append((points.tobytes(), who.tobytes(), alone.tobytes()))
    assert outs[0] == outs[1]
    assert (np.frombuffer(outs[0][1], dtype=np.int32) != OWNER_NONE).sum() > 5000


def test_rect_ground_plane_is_the_camera_frame_line():
    rng = np.random.default_rng(0)
    for entry in KITTI_CALIB_POOL:
        calib = entry.calib()
        a, b = 1.5, 0.02
        plane = rect_ground_plane(calib, a, b)
        assert np.linalg.norm(plane.normal) == pytest.approx(1.0) and plane.normal[2] > 0.99 and plane.offset < 0
        xy = rng.uniform(-30, 60, (50, 2))
        lidar = np.c_[xy, [plane.z_at(x, y) for x, y in xy]]
        rect = calib.lidar_to_rect(lidar)
        np.testing.assert_allclose(rect[:, 1], a + b * rect[:, 2], atol=1e-9)
    level = rect_ground_plane(kitti_calib(), *KITTI_GROUND_LINE)
    # The camera-level ground is tilted in the LiDAR frame, by well under a degree.
    assert 0.1 < math.degrees(math.acos(level.normal[2])) < 1.5


# ----------------------------------------------------------------------------------------------
# KittiRig: calibrations, ground and rings of the real sample
def test_pool_calib_is_deterministic_and_draws_like_the_sample():
    counts = {id(e): 0 for e in KITTI_CALIB_POOL}
    n = 600
    for f in range(n):
        calib = pool_calib(3, f)
        assert np.array_equal(calib.velo_to_rect, pool_calib(3, f).velo_to_rect)
        for e in KITTI_CALIB_POOL:
            if np.array_equal(calib.P2, np.array(e.P2)):
                counts[id(e)] += 1
    total = sum(len(e.frames) for e in KITTI_CALIB_POOL)
    for e in KITTI_CALIB_POOL:
        p = len(e.frames) / total
        assert abs(counts[id(e)] / n - p) < 4 * math.sqrt(p * (1 - p) / n)
    assert any(not np.array_equal(pool_calib(3, f).P2, pool_calib(4, f).P2) for f in range(10))


def test_pool_is_the_sample_calib_files_and_the_ground_line_its_label_fit(kitti_root):
    layout = KittiLayout(kitti_root)
    files = sorted(p.stem for p in (kitti_root / "training" / "calib").glob("*.txt"))
    assert sorted(f for e in KITTI_CALIB_POOL for f in e.frames) == files
    for entry in KITTI_CALIB_POOL:
        for fid in entry.frames:
            calib = read_calib(layout.calib(fid))
            for name in ("P2", "R0_rect", "Tr_velo_to_cam"):
                np.testing.assert_array_equal(getattr(calib, name), getattr(entry.calib(), name))
    y, z = [], []
    for fid in files:
        labels = read_label(layout.label(fid))
        keep = [k for k, n in enumerate(labels.names) if n != "DontCare"]
        y += list(labels.location[keep, 1])
        z += list(labels.location[keep, 2])
    b, a = np.polyfit(z, y, 1)
    assert (a, b) == pytest.approx(KITTI_GROUND_LINE, abs=1e-4)


def test_kitti_rig_labels_are_level_where_kitti_labels_are(frames):
    """Label bottoms of generated frames follow y = a + b z of the real labels (the level rig's do not)."""
    y = np.concatenate([f.labels.location[:, 1] for f in frames])
    z = np.concatenate([f.labels.location[:, 2] for f in frames])
    a, b = KITTI_GROUND_LINE
    # An upright box's bottom centre sits on the plane; KITTI's label moves the camera-frame centre by h/2 along
    # camera y, which differs from the LiDAR's z by the calib's ~1 deg: a few tenths of a millimetre.
    assert len(y) > 20 and np.abs(y - (a + b * z)).max() < 1e-3
    config = SynthConfig()
    level = [generate_frame(config, i, RIGS["level"]) for i in range(2)]
    y_old = np.concatenate([f.labels.location[:, 1] for f in level])
    z_old = np.concatenate([f.labels.location[:, 2] for f in level])
    # LevelRig: bottoms on z = -1.73 in the LiDAR frame, far off KITTI's line at range.
    assert all(np.allclose(f.boxes_lidar[:, 2] - f.boxes_lidar[:, 5] / 2, -config.sensor_height) for f in level)
    off = y_old - (a + b * z_old)
    assert off.min() > 0.05 and np.median(off) > 0.2


def test_objects_rest_on_the_tilted_ground(frames):
    config = SynthConfig()
    for i, frame in enumerate(frames):
        geometry = RIGS["kitti"].frame_geometry(config, i)
        assert np.array_equal(frame.calib.velo_to_rect, geometry.calib.velo_to_rect)
        bottoms = frame.boxes_lidar[:, 2] - frame.boxes_lidar[:, 5] / 2
        np.testing.assert_allclose(bottoms, [geometry.ground.z_at(x, y) for x, y in frame.boxes_lidar[:, :2]],
                                   atol=1e-9)
        assert np.ptp(bottoms) > 0.05  # the tilt is there: bottoms differ by place
    objects, _ = sample_scene(config, np.random.default_rng(1), geometry.ground)
    for obj in objects:
        lowest = (obj.primitives[:, F_Z] - obj.primitives[:, F_SZ] / 2).min()
        assert lowest == pytest.approx(geometry.ground.z_at(*obj.box[:2]) + config.label_margin, abs=1e-9)


def test_kitti_rig_casts_the_measured_rings(frames):
    elev = np.radians(np.array(KITTI_RING_ELEVATIONS_DEG))
    assert len(elev) == 64 and np.all(np.diff(elev) < 0)
    points = frames[0].points
    got = np.arcsin(points[:, 2] / np.linalg.norm(points[:, :3], axis=1))
    # Every return lies on one of the 64 ring cones (range noise moves a point along its ray only).
    assert np.abs(got[:, None] - elev[None]).min(axis=1).max() < 1e-5


# ----------------------------------------------------------------------------------------------
# occlusion
COARSE = dataclasses.replace(SynthConfig(), azimuth_step_deg=0.16)


def test_wall_occludes_and_unoccluded_count_equals_open_scene():
    car = make_car(20.0, 0.0, 0.3, config=COARSE)
    open_scene = cast_scene([car], [], COARSE, seed=3)
    # A wall at 12 m covering the left half of the car's angular extent.
    wall = make_wall(12.0, 1.5, np.pi / 2, 3.0, 0.3, 2.0, config=COARSE)
    walled = cast_scene([car], [wall], COARSE, seed=3)
    assert open_scene.visible_hits[0] > 200
    assert 0 < walled.visible_hits[0] < 0.75 * open_scene.visible_hits[0]
    # Same rays and the same dropout draws: "the object alone" is exactly the open scene.
    assert walled.unoccluded_hits[0] == open_scene.visible_hits[0] == open_scene.unoccluded_hits[0]
    frame = frame_from_scene([car], [wall], COARSE, seed=3)
    assert frame.labels.occluded[0] == occlusion_level(walled.visible_hits, walled.unoccluded_hits)[0] >= 1


def test_fully_hidden_object_has_no_points_and_highest_level():
    car = make_car(20.0, 0.0, 0.0, config=COARSE)
    wall = make_wall(12.0, 0.0, np.pi / 2, 10.0, 0.3, 3.0, config=COARSE)
    frame = frame_from_scene([car], [wall], COARSE, seed=3)
    assert frame.labels.names == ["Car"]
    assert frame.visible_hits[0] == 0 and frame.unoccluded_hits[0] > 200
    assert not (frame.point_object == 0).any()
    assert not points_in_boxes(frame.points, frame.boxes_lidar).any()
    assert frame.labels.occluded[0] == 2


def test_occlusion_level_thresholds():
    visible = np.array([10, 9, 8, 5, 4, 1, 0, 0])
    unoccluded = np.array([10, 10, 10, 10, 10, 10, 10, 0])
    np.testing.assert_array_equal(occlusion_level(visible, unoccluded, (0.8, 0.4)), [0, 0, 1, 1, 2, 2, 2, 2])


# ----------------------------------------------------------------------------------------------
# dropout and noise against closed forms
def test_ground_return_rate_and_noise_match_the_model():
    config = dataclasses.replace(SynthConfig(), random_dropout=0.05, range_noise_std=0.02, range_noise_clip=0.05)
    cast = cast_scene([], [], config, seed=5)
    elev = beam_elevations(config)
    _, _, az = azimuth_grid(config)
    assert (cast.owner == OWNER_GROUND).all()
    # Ground incidence angle of a beam at elevation e < 0 is 90 deg - |e|.
    incidence = np.pi / 2 - np.abs(elev)
    start = math.radians(config.grazing_start_deg)
    g = np.clip((incidence - start) / (np.pi / 2 - start), 0, None)
    keep = (1 - config.random_dropout) * (1 - config.grazing_dropout_max * g ** 2)
    reach = (elev < 0) & (config.sensor_height / np.abs(np.sin(np.minimum(elev, -1e-9))) < config.max_range)
    keep[~reach] = 0.0
    r = np.linalg.norm(cast.points[:, :3], axis=1)
    beam = np.argmin(np.abs(np.arcsin(cast.points[:, 2] / r)[:, None] - elev[None]), axis=1)
    observed = np.bincount(beam, minlength=len(elev)) / len(az)
    sigma = np.sqrt(keep * (1 - keep) / len(az))
    assert np.all(np.abs(observed - keep) <= 4.5 * sigma + 1e-9)
    assert keep[reach].min() < 0.8  # the grazing term is exercised
    # Range noise: clipped Gaussian along the ray, so |z + h| <= clip * |sin e|.
    sin_e = np.abs(np.sin(elev[beam]))
    dz = cast.points[:, 2] + config.sensor_height
    assert np.all(np.abs(dz) <= config.range_noise_clip * sin_e + 1e-5)
    np.testing.assert_allclose(np.std(dz / sin_e), config.range_noise_std, rtol=0.05)
    assert cast.points[:, 3].min() >= 0 and cast.points[:, 3].max() <= 1


def test_glass_windows_drop_returns():
    base = dataclasses.replace(COARSE, random_dropout=0.0, grazing_dropout_max=0.0)
    counts = {}
    for glass in (0.0, 0.9):
        config = dataclasses.replace(base, glass_dropout=glass)
        car = make_car(8.0, 0.0, np.pi / 2, config=config)  # broadside
        cabin = car.primitives[-1]
        assert cabin[F_SIDE_DROP] == glass
        cast = cast_scene([car], [], config, seed=1)
        z = cast.points[cast.owner == 0, 2]
        lo, hi = cabin[F_Z] - cabin[F_SZ] / 2, cabin[F_Z] + cabin[F_SZ] / 2
        counts[glass] = int(((z > lo + 0.02) & (z < hi - 0.02)).sum())
    assert counts[0.0] > 100
    ratio = counts[0.9] / counts[0.0]
    assert abs(ratio - 0.1) < 4 * math.sqrt(0.09 / counts[0.0])


# ----------------------------------------------------------------------------------------------
# labels
@pytest.fixture(scope="module")
def frames() -> list:
    config = SynthConfig()
    return [generate_frame(config, i) for i in range(3)]


def test_object_points_lie_in_their_label_boxes(frames):
    n_obj_points = 0
    for frame in frames:
        inside = points_in_boxes(frame.points, frame.boxes_lidar)
        mine = frame.point_object >= 0
        n_obj_points += mine.sum()
        assert inside[np.flatnonzero(mine), frame.point_object[mine]].all()
        np.testing.assert_array_equal(np.bincount(frame.point_object[mine], minlength=len(frame.labels)),
                                      frame.visible_hits)
        assert np.all(frame.visible_hits <= frame.unoccluded_hits)
    assert n_obj_points > 1000


def test_labels_round_trip_through_files(frames, tmp_path):
    config = dataclasses.replace(SynthConfig(), frames=2)
    write_dataset(tmp_path, config, progress=False)
    layout = KittiLayout(tmp_path)
    for frame in frames[:2]:
        labels = read_label(layout.label(frame.frame_id))
        assert labels.names == frame.labels.names and len(labels) > 0
        for name in ("truncated", "alpha", "bbox", "dimensions", "location", "rotation_y"):
            np.testing.assert_allclose(getattr(labels, name), getattr(frame.labels, name), atol=0.0051)
        np.testing.assert_array_equal(labels.occluded, frame.labels.occluded)
        calib = read_calib(layout.calib(frame.frame_id))
        np.testing.assert_allclose(calib.velo_to_rect, frame.calib.velo_to_rect, atol=1e-12)
        boxes = camera_to_lidar_boxes(labels.location, labels.dimensions, labels.rotation_y, calib)
        np.testing.assert_allclose(boxes[:, :6], frame.boxes_lidar[:, :6], atol=0.015)
        assert np.abs(wrap_angle(boxes[:, 6] - frame.boxes_lidar[:, 6])).max() < 0.006
        # Unrounded: LiDAR -> camera -> LiDAR is exact.
        exact = camera_to_lidar_boxes(frame.labels.location, frame.labels.dimensions, frame.labels.rotation_y, calib)
        np.testing.assert_allclose(exact[:, :6], frame.boxes_lidar[:, :6], atol=1e-9)
        np.testing.assert_array_equal(read_velodyne(layout.velodyne(frame.frame_id)), frame.points)
    assert read_image_set(tmp_path / "ImageSets" / "train.txt") == ["000000"]
    assert read_image_set(tmp_path / "ImageSets" / "val.txt") == ["000001"]
    assert not (tmp_path / "training" / "image_2").exists()


def test_2d_boxes_contain_visible_points_and_truncation(frames):
    checked = 0
    for frame in frames:
        w, h = frame.image_size
        uv, _ = frame.calib.lidar_to_image(frame.points)
        in_image = fov_mask(frame.points, frame.calib, (w - 1, h - 1))
        for j in range(len(frame.labels)):
            sel = (frame.point_object == j) & in_image
            l, t, r, b = frame.labels.bbox[j]
            assert np.all((uv[sel, 0] >= l - 1e-6) & (uv[sel, 0] <= r + 1e-6))
            assert np.all((uv[sel, 1] >= t - 1e-6) & (uv[sel, 1] <= b + 1e-6))
            checked += sel.sum()
        assert np.all((frame.labels.truncated >= 0) & (frame.labels.truncated < 1))
    assert checked > 1000


def test_truncation_at_image_edge_and_unlabelled_outside():
    calib = kitti_calib()
    # Just inside the left image edge (+y is left): a car straddling it is truncated.
    edge = np.arctan2(calib.P2[0, 2], calib.P2[0, 0])
    straddle = make_car(10 * math.cos(edge), 10 * math.sin(edge), 0.0, config=COARSE)
    centred = make_car(15.0, 0.0, 0.0, config=COARSE)
    outside = make_car(10.0 * math.cos(np.radians(60)), 10.0 * math.sin(np.radians(60)), 0.0, config=COARSE)
    full = dataclasses.replace(COARSE, fov_deg=360.0)
    frame = frame_from_scene([straddle, centred, outside], [], full, seed=0)
    assert len(frame.labels) == 2  # the car outside the image is not labelled ...
    cast = cast_scene([straddle, centred, outside], [], full, seed=0)
    assert cast.visible_hits[2] > 0  # ... though the LiDAR sees it
    # Independent truncation: projected corner extents clipped to the image, area ratio.
    from btc_prep.geometry import box_corners
    uv, _ = calib.lidar_to_image(box_corners(straddle.box)[0])
    full = (uv[:, 0].max() - uv[:, 0].min()) * (uv[:, 1].max() - uv[:, 1].min())
    cl = np.clip(uv, 0, [1241, 374])
    clipped = (cl[:, 0].max() - cl[:, 0].min()) * (cl[:, 1].max() - cl[:, 1].min())
    assert 0.2 < frame.labels.truncated[0] < 0.8
    assert frame.labels.truncated[0] == pytest.approx(1 - clipped / full, abs=1e-9)
    assert frame.labels.truncated[1] == 0.0
    assert frame.labels.alpha[1] == pytest.approx(wrap_angle(frame.labels.rotation_y[1] - np.arctan2(
        frame.labels.location[1, 0], frame.labels.location[1, 2])))


# ----------------------------------------------------------------------------------------------
# determinism, layout, CLI
@pytest.mark.slow
def test_same_seed_same_bytes_any_threads_or_workers(tmp_path):
    config = dataclasses.replace(SynthConfig(), frames=3, seed=4)
    write_dataset(tmp_path / "a", config, progress=False)
    threads = numba.get_num_threads()
    numba.set_num_threads(1)
    try:
        write_dataset(tmp_path / "b", config, progress=False)
    finally:
        numba.set_num_threads(threads)
    write_dataset(tmp_path / "c", config, progress=False, workers=2)
    a = _files(tmp_path / "a")
    assert len(a) == 3 * 3 + 2 + 1  # velodyne, label, calib per frame; two ImageSets; synth.json
    assert a == _files(tmp_path / "b") == _files(tmp_path / "c")
    write_dataset(tmp_path / "d", dataclasses.replace(config, seed=5), progress=False)
    d = _files(tmp_path / "d")
    assert d.keys() == a.keys()
    assert all(d[k] != a[k] for k in a if "velodyne" in k or "label_2" in k)


def test_cli_writes_layout_and_is_reproducible(tmp_path):
    runner = CliRunner()
    for name in ("one", "two"):
        result = runner.invoke(main, ["synth", "--out", str(tmp_path / name), "--frames", "2", "--seed", "9",
                                      "--azimuth-step", "0.16", "--quiet"])
        assert result.exit_code == 0, result.output
    one = _files(tmp_path / "one")
    assert sorted(one) == sorted([
        "ImageSets/train.txt", "ImageSets/val.txt", "synth.json",
        *(f"training/{d}/00000{i}.{e}" for d, e in (("velodyne", "bin"), ("label_2", "txt"), ("calib", "txt"))
          for i in range(2)),
    ])
    assert one == _files(tmp_path / "two")
    result = runner.invoke(main, ["synth", "--out", str(tmp_path / "x"), "--fov", "180"])
    assert result.exit_code == 2 and "180" in result.output
    result = runner.invoke(main, ["synth", "--out", str(tmp_path / "full"), "--frames", "1", "--fov", "360",
                                  "--azimuth-step", "0.5"])
    assert result.exit_code == 0, result.output
    assert "1 frames" in result.output
    points = read_velodyne(KittiLayout(tmp_path / "full").velodyne("000000"))
    assert (points[:, 0] < -5).sum() > 100  # returns behind the car
    labels = read_label(KittiLayout(tmp_path / "full").label("000000"))
    assert np.all(labels.location[:, 2] > 0)  # labels only in front of the camera


def test_config_validation():
    with pytest.raises(ValueError, match="fov_deg"):
        SynthConfig(fov_deg=180.0)
    with pytest.raises(ValueError, match="beam_layout"):
        SynthConfig(beam_layout="fancy")
    elev = np.degrees(beam_elevations(SynthConfig()))
    assert len(elev) == 64 and elev[0] == pytest.approx(2.0) and elev[-1] == pytest.approx(-24.8)
    assert np.all(np.diff(elev) < 0)
    _, step, az = azimuth_grid(SynthConfig())
    assert len(az) == 539 and np.degrees(az[0] - step / 2) == pytest.approx(-45.0)  # 90 deg / 0.167 deg


def test_empty_scene_has_ground_only_and_no_labels(tmp_path):
    none = (0, 0)
    config = dataclasses.replace(COARSE, frames=1, cars=none, parked_cars=none, pedestrians=none, cyclists=none,
                                 walls=none, poles=none, bushes=none)
    frame = generate_frame(config, 0)
    assert len(frame.labels) == 0 and frame.boxes_lidar.shape == (0, 7) and len(frame.points) > 1000
    assert (frame.point_object == -1).all()
    write_dataset(tmp_path, config, progress=False)
    assert (tmp_path / "training" / "label_2" / "000000.txt").read_bytes() == b""
