"""Spherical grid (Eq. 5), voxelization, R_OC / R_SM and box-voxel tests against hand-worked values and brute force."""

from __future__ import annotations

import math
from itertools import product

import numpy as np
import pytest

from btc_prep.geometry import points_in_boxes
from btc_prep.kitti import read_velodyne
from btc_prep.spherical import (OCCLUDED, OCCUPIED, SIGNAL_MISS, RegionConfig, SphericalGrid, box_voxel_mask,
                                box_voxel_max, cartesian_to_spherical, compute_regions, linear_key,
                                regions_from_indices, spherical_to_cartesian, voxel_centres,
                                voxel_centres_cartesian, voxel_indices, voxelize)

KITTI = SphericalGrid.kitti()
WAYMO = SphericalGrid.waymo()
# a small grid for brute-force loops: 16 x 20 x 7
SMALL = SphericalGrid(voxel_size=(0.5, 2.0, 2.0), r_range=(2.0, 10.0), phi_range=(-20.0, 20.0),
                      theta_range=(-10.0, 4.0), name="small")


def all_coords(grid: SphericalGrid) -> np.ndarray:
    return np.argwhere(np.ones(grid.shape, dtype=bool))


def brute_index(p: np.ndarray, grid: SphericalGrid) -> tuple[int, int, int] | None:
    """Eq. 5 and floor binning written out per point with the math module."""
    x, y, z = (float(v) for v in p[:3])
    r = math.sqrt(x * x + y * y + z * z)
    phi = math.degrees(math.atan2(y, x))
    theta = math.degrees(math.atan2(z, math.hypot(x, y)))
    n_r, n_phi, n_theta = grid.shape
    ir = math.floor((r - grid.r_range[0]) / ((grid.r_range[1] - grid.r_range[0]) / n_r))
    ip = math.floor((phi - grid.phi_range[0]) / ((grid.phi_range[1] - grid.phi_range[0]) / n_phi))
    it = math.floor((theta - grid.theta_range[0]) / ((grid.theta_range[1] - grid.theta_range[0]) / n_theta))
    if grid.phi_wraps:
        ip %= n_phi
    if 0 <= ir < n_r and 0 <= ip < n_phi and 0 <= it < n_theta:
        return ir, ip, it
    return None


def test_grid_presets():
    assert KITTI.shape == (214, 157, 49)  # the released code's support grid
    assert WAYMO.shape == (222, 444, 128)
    dr, dphi, dtheta = KITTI.bin_size
    assert dr == pytest.approx(0.32) and dphi == pytest.approx(81.38 / 157) and dtheta == pytest.approx(20.6 / 49)
    assert not KITTI.phi_wraps and WAYMO.phi_wraps
    assert SphericalGrid.from_json(WAYMO.to_json()) == WAYMO
    assert SphericalGrid.named("kitti") == KITTI
    with pytest.raises(ValueError):
        SphericalGrid.named("nuscenes")


def test_waymo_coarse_preset():
    """Twice the paper's Waymo bins over the same extent: 222/2 x 444/2 x 128/2 bins, a full circle in phi."""
    coarse = SphericalGrid.named("waymo_coarse")
    assert coarse.shape == (111, 222, 64) and coarse.num_voxels * 8 == WAYMO.num_voxels
    assert (coarse.r_range, coarse.phi_range, coarse.theta_range) == (WAYMO.r_range, WAYMO.phi_range,
                                                                      WAYMO.theta_range)
    assert coarse.phi_wraps
    # Just below +180 deg is the last phi bin, just above -180 deg the first; exactly +180 deg (atan2(+0, -x)),
    # one bin past the end, wraps to the first instead of falling outside the grid.
    pts = np.array([[-10.0, 1e-6, 0.0], [-10.0, -1e-6, 0.0], [-10.0, 0.0, 0.0]])
    idx = voxel_indices(pts, coarse)
    assert idx[:, 1].tolist() == [coarse.shape[1] - 1, 0, 0]
    assert len(set(idx[:, 0].tolist())) == 1 and len(set(idx[:, 2].tolist())) == 1
    assert SphericalGrid.from_json(coarse.to_json()) == coarse


def test_eq5_hand_values_and_round_trip():
    pts = np.array([[1.0, 0, 0], [0, 2.0, 0], [1.0, 1.0, math.sqrt(2)], [-3.0, 0, -3.0]])
    sph = cartesian_to_spherical(pts)
    np.testing.assert_allclose(sph, [[1, 0, 0], [2, math.pi / 2, 0], [2, math.pi / 4, math.pi / 4],
                                     [math.sqrt(18), math.pi, -math.pi / 4]], atol=1e-12)
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-60, 60, size=(1000, 3))
    np.testing.assert_allclose(spherical_to_cartesian(cartesian_to_spherical(xyz)), xyz, atol=1e-9)


@pytest.mark.parametrize("grid", [KITTI, WAYMO, SMALL], ids=lambda g: g.name)
def test_voxel_centres_round_trip(grid):
    coords = all_coords(grid)
    if len(coords) > 2_000_000:  # Waymo: 12.6 M voxels; a fixed random half million keeps the test quick
        coords = coords[np.sort(np.random.default_rng(5).choice(len(coords), 500_000, replace=False))]
    centres = voxel_centres_cartesian(coords, grid)
    np.testing.assert_array_equal(voxel_indices(centres, grid), coords)
    # spherical centres by hand for one voxel
    n_r, n_phi, n_theta = grid.shape
    r, phi, theta = voxel_centres(np.array([[1, 2, 3]]), grid)[0]
    assert r == pytest.approx(grid.r_range[0] + 1.5 * (grid.r_range[1] - grid.r_range[0]) / n_r)
    assert math.degrees(phi) == pytest.approx(grid.phi_range[0] + 2.5 * (grid.phi_range[1] - grid.phi_range[0]) / n_phi)
    assert math.degrees(theta) == pytest.approx(grid.theta_range[0] + 3.5 * (grid.theta_range[1] - grid.theta_range[0]) / n_theta)
    keys = linear_key(all_coords(grid), grid)
    assert np.all(np.diff(keys) == 1)  # argwhere order is the linear-key order


@pytest.mark.parametrize("grid", [KITTI, WAYMO], ids=lambda g: g.name)
def test_voxel_indices_brute_force(grid):
    rng = np.random.default_rng(1)
    pts = rng.uniform([-80, -80, -6], [80, 80, 4], size=(3000, 3)).astype(np.float32)
    got = voxel_indices(pts, grid)
    for p, g in zip(pts.astype(np.float64), got):
        ref = brute_index(p, grid)
        assert tuple(g) == (ref if ref is not None else (-1, -1, -1))


def test_half_open_bounds():
    d = KITTI.bin_size[0]
    pts = np.array([[2.24, 0, 0], [70.72, 0, 0], [70.72 - 1e-6, 0, 0], [2.24 - 1e-6, 0, 0], [-10, 0, 0]])
    got = voxel_indices(pts, KITTI)
    assert got[0, 0] == 0 and got[2, 0] == 213
    assert (got[[1, 3, 4]] == -1).all()
    assert d == pytest.approx(0.32)


def test_voxelize_brute_force():
    rng = np.random.default_rng(2)
    pts = np.concatenate([rng.uniform([2, -8, -2], [9, 8, 0.5], size=(4000, 3)),
                          rng.uniform(0, 1, size=(4000, 1))], axis=1).astype(np.float32)
    pts = np.concatenate([pts, pts[:500] + np.float32(0.01)])  # many points per voxel
    vox = voxelize(pts, SMALL)
    ref: dict[tuple[int, int, int], list[np.ndarray]] = {}
    for p in pts:
        k = brute_index(p.astype(np.float64), SMALL)
        if k is not None:
            ref.setdefault(k, []).append(p.astype(np.float64))
    keys = sorted(ref)
    assert [tuple(c) for c in vox.coords] == keys
    np.testing.assert_array_equal(vox.num_points, [len(ref[k]) for k in keys])
    np.testing.assert_allclose(vox.features, [np.mean(ref[k], axis=0) for k in keys], rtol=1e-6, atol=1e-6)
    for i, p in enumerate(pts):
        k = brute_index(p.astype(np.float64), SMALL)
        assert (vox.point_voxel[i] == -1) if k is None else (tuple(vox.coords[vox.point_voxel[i]]) == k)


def test_point_on_x_axis_occludes_only_behind_it():
    regions = compute_regions(np.array([[10.0, 0.0, 0.0, 0.5]]), KITTI)
    ir, ip, it = voxel_indices(np.array([[10.0, 0.0, 0.0]]), KITTI)[0]
    assert ir == math.floor((10.0 - 2.24) / 0.32)
    ray = regions.flags[:, ip, it]
    assert np.all(ray[ir:] & OCCLUDED) and not np.any(ray[:ir] & OCCLUDED)
    assert ray[ir] & OCCUPIED and not np.any(ray[ir + 1:] & OCCUPIED)
    assert regions.first_hit[ip, it] == ir
    assert regions.num_occluded == KITTI.shape[0] - ir
    # a lone return: its 8 empty neighbours see one hit each, below the default threshold of 2
    assert regions.num_signal_miss == 0
    loose = compute_regions(np.array([[10.0, 0.0, 0.0, 0.5]]), KITTI, RegionConfig(sm_min_neighbours=1))
    sm_rays = {(p, t) for p, t in np.argwhere(loose.signal_miss)}
    assert sm_rays == {(ip + a, it + b) for a, b in product((-1, 0, 1), repeat=2) if (a, b) != (0, 0)}
    assert loose.num_signal_miss == 8 * KITTI.shape[0]


def test_range_view_hole_gives_border_rays():
    n_r, n_phi, n_theta = KITTI.shape
    block = np.zeros((n_phi, n_theta), dtype=bool)
    block[50:81, 10:31] = True
    block[60:65, 18:22] = False  # a 5 x 4 hole
    rays = np.argwhere(block)
    idx = np.stack([np.full(len(rays), 40), rays[:, 0], rays[:, 1]], axis=1)
    regions = regions_from_indices(idx, KITTI)
    expected = set()
    # hole: its perimeter rays border the block; its 3 x 2 interior sees no return
    for p, t in product(range(60, 65), range(18, 22)):
        if p in (60, 64) or t in (18, 21):
            expected.add((p, t))
    # outside the block: the rays along its edges (3 hits in the window), not the 4 diagonal corners (1 hit)
    for p in range(50, 81):
        expected |= {(p, 9), (p, 31)}
    for t in range(10, 31):
        expected |= {(49, t), (81, t)}
    assert {(int(p), int(t)) for p, t in np.argwhere(regions.signal_miss)} == expected
    assert len(expected) == 14 + 2 * 31 + 2 * 21
    sm = (regions.flags & SIGNAL_MISS) != 0
    assert sm.sum() == n_r * len(expected)
    assert not np.any(sm & ((regions.flags & OCCLUDED) != 0))
    for p, t in expected:
        assert sm[:, p, t].all()


def test_signal_miss_wraps_in_azimuth_on_a_full_circle_grid():
    n_r, n_phi, n_theta = WAYMO.shape
    idx = np.array([[10, 0, 60], [10, 0, 61]])
    regions = regions_from_indices(idx, WAYMO)
    assert regions.signal_miss[n_phi - 1, 60] and regions.signal_miss[1, 60]
    assert not regions.signal_miss[n_phi - 2, 60]


def regions_reference(idx: np.ndarray, grid: SphericalGrid, config: RegionConfig) -> np.ndarray:
    """R_OC / R_SM / occupied flags by per-ray Python loops over the definitions."""
    n_r, n_phi, n_theta = grid.shape
    occ = np.zeros(grid.shape, dtype=bool)
    for ir, ip, it in idx:
        if ir >= 0:
            occ[ir, ip, it] = True
    hit = occ.any(axis=0)
    flags = np.zeros(grid.shape, dtype=np.uint8)
    k = config.sm_neighbourhood
    for p in range(n_phi):
        for t in range(n_theta):
            if hit[p, t]:
                first = int(np.argmax(occ[:, p, t]))
                flags[first:, p, t] |= OCCLUDED
                continue
            count = 0
            for a in range(-k, k + 1):
                q = (p + a) % n_phi if grid.phi_wraps else p + a
                for b in range(-k, k + 1):
                    if 0 <= q < n_phi and 0 <= t + b < n_theta and hit[q, t + b]:
                        count += 1
            if count >= config.sm_min_neighbours:
                flags[:, p, t] |= SIGNAL_MISS
    flags[occ] |= OCCUPIED
    return flags


def test_regions_match_reference_on_real_frame(kitti_root):
    pts = read_velodyne(kitti_root / "training" / "velodyne" / "000008.bin")
    for config in (RegionConfig(), RegionConfig(sm_neighbourhood=2, sm_min_neighbours=5)):
        regions = compute_regions(pts, KITTI, config)
        np.testing.assert_array_equal(regions.flags, regions_reference(voxel_indices(pts, KITTI), KITTI, config))


def test_filters_match_brute_force():
    rng = np.random.default_rng(3)
    pts = rng.uniform([2, -6, -2.5], [10, 6, 1.0], size=(150, 3))
    idx = voxel_indices(pts, SMALL)
    base = compute_regions(pts, SMALL)
    config = RegionConfig(ground_cut=True, ground_floor=-1.5, ceiling=0.3, surface_band=True, band=(2, 1, 1))
    got = compute_regions(pts, SMALL, config)
    occ = (base.flags & OCCUPIED) != 0
    coords = all_coords(SMALL)
    centres = voxel_centres_cartesian(coords, SMALL)
    r0, dr = SMALL.r_range[0], SMALL.bin_size[0]
    ring = [math.floor((math.hypot(c[0], c[1]) - r0) / dr) for c in centres]
    occ_list = [tuple(c) for c in np.argwhere(occ)]
    floor = {}
    for (ir, ip, it) in occ_list:
        i = int(np.flatnonzero((coords == (ir, ip, it)).all(axis=1))[0])
        key = max(ring[i], -1)
        floor[key] = min(floor.get(key, np.inf), centres[i][2])
    expected = base.flags.copy()
    for i, (ir, ip, it) in enumerate(coords):
        z = centres[i][2]
        f = max(floor.get(max(ring[i], -1), config.ground_floor), config.ground_floor)
        height_ok = f <= z < config.ceiling
        band_ok = any(0 <= ir - a <= 2 and abs(ip - b) <= 1 and abs(it - c) <= 1 for a, b, c in occ_list)
        if not (height_ok and band_ok):
            expected[ir, ip, it] &= ~(OCCLUDED | SIGNAL_MISS)
    np.testing.assert_array_equal(got.flags, expected)
    assert got.num_occluded < base.num_occluded
    assert len(idx) == len(pts)


@pytest.mark.slow
def test_box_voxels_match_brute_force():
    rng = np.random.default_rng(4)
    boxes = np.array([
        [10.0, 0.0, -0.8, 3.9, 1.6, 1.56, 0.3],     # ahead
        [6.0, 5.0, -0.5, 4.5, 1.8, 1.7, 2.0],       # near the FOV edge
        [0.5, 0.0, -1.0, 4.0, 2.0, 2.0, 0.0],       # contains the sensor
        [40.0, -20.0, 1.0, 12.0, 2.5, 3.5, -1.0],   # long truck far away
        [-10.0, 0.0, -1.0, 4.0, 2.0, 1.5, 0.0],     # behind the sensor (outside the KITTI grid)
        [-20.0, 0.3, -1.0, 4.0, 3.0, 1.5, 1.2],     # straddles phi = +-180 deg
    ])
    boxes = np.concatenate([boxes, np.column_stack([rng.uniform(-30, 50, (6, 2)), rng.uniform(-2, 1, 6),
                                                    rng.uniform(0.5, 6, (6, 3)), rng.uniform(-3, 3, 6)])])
    for grid in (KITTI, WAYMO):
        coords = all_coords(grid)
        inside = points_in_boxes(voxel_centres_cartesian(coords, grid), boxes)
        values = rng.uniform(0, 1, size=grid.shape)
        flat = values.reshape(-1)
        for j in range(len(boxes)):
            ref = np.zeros(grid.num_voxels, dtype=bool)
            ref[inside[:, j]] = True
            np.testing.assert_array_equal(box_voxel_mask(boxes[j:j + 1], grid).reshape(-1), ref)
            got = box_voxel_max(values, boxes[j:j + 1], grid)[0]
            assert got == (flat[ref].max() if ref.any() else -np.inf)
        np.testing.assert_array_equal(box_voxel_mask(boxes, grid).reshape(-1), inside.any(axis=1))


def test_region_sizes_on_kitti_sample_are_plausible(kitti_root):
    n = KITTI.num_voxels
    print(f"\nKITTI grid {KITTI.shape} = {n} voxels")
    print("frame    occupied  R_OC        R_SM       R_SM rays  empty rays")
    for path in sorted((kitti_root / "training" / "velodyne").glob("*.bin")):
        regions = compute_regions(read_velodyne(path), KITTI)
        occupied = int(np.count_nonzero(regions.flags & OCCUPIED))
        hits = int(np.count_nonzero(regions.first_hit < KITTI.shape[0]))
        rays = regions.first_hit.size
        print(f"{path.stem}  {occupied:8d}  {regions.num_occluded:8d} {regions.num_occluded / n:5.1%} "
              f"{regions.num_signal_miss:7d} {regions.num_signal_miss / n:5.1%} "
              f"{int(regions.signal_miss.sum()):6d}  {rays - hits - int(regions.signal_miss.sum()):6d}")
        # an HDL-64 scan returns on most camera-FOV rays; the sky rows and dropouts make the rest
        assert 4000 < occupied < 40000
        assert 0.4 < regions.num_occluded / n < 0.85
        assert 0.02 < regions.num_signal_miss / n < 0.35
        assert hits / rays > 0.6
