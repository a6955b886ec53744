"""Occupancy labels (Eq. 7-8), baking, and the shape-miss recovery experiment."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from click.testing import CliRunner

from btc_prep.geometry import from_canonical, points_in_boxes, to_canonical
from btc_prep.gtdb import frame_objects, objects_fingerprint
from btc_prep.kitti import KittiLayout, read_velodyne
from btc_prep.labels import (BORROWED, IN_BOX, OBSERVED, OWN, LabelConfig, SceneSource, bake_labels, compute_labels,
                             label_and_weight, read_labels, table_labels)
from btc_prep.parquet_io import list_column, with_metadata, write_table_atomic
from btc_prep.recover import parse_mode, recover_scene, shape_miss_kinds
from btc_prep.spherical import (OCCLUDED, OCCUPIED, SIGNAL_MISS, RegionConfig, SphericalGrid, compute_regions,
                                voxel_centres_cartesian, voxel_indices)
from cli.prep import main
from references import compute_labels_numpy, dense_labels_numpy

KITTI = SphericalGrid.kitti()


# ----------------------------------------------------------------------------------------------
# a hand-built scene: a car at x 10..14 whose left half (y > 0) is behind a wall at x = 8
CAR = np.array([12.0, 0.0, -0.9, 4.0, 1.6, 1.6, 0.0])


def ray_box(dirs: np.ndarray, box_min: np.ndarray, box_max: np.ndarray) -> np.ndarray:
    """Entry distance of rays from the origin into an axis-aligned box (inf on a miss)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = box_min / dirs
        t2 = box_max / dirs
    near = np.nanmax(np.minimum(t1, t2), axis=1)
    far = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((far >= near) & (near > 0), near, np.inf)


def car_wall_scene(drop_rays: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scan (one return per voxel ray through the car's azimuths), the car's complete surface S-bar (canonical)
    and the canonical visible returns. drop_rays: lose a patch of the car's returns (signal miss)."""
    coords = np.argwhere(np.ones(KITTI.shape[1:], dtype=bool))
    rays = voxel_centres_cartesian(np.column_stack([np.zeros(len(coords), int), coords]), KITTI)
    dirs = rays / np.linalg.norm(rays, axis=1, keepdims=True)
    t_car = ray_box(dirs, CAR[:3] - CAR[3:6] / 2, CAR[:3] + CAR[3:6] / 2)
    t_wall = ray_box(dirs, np.array([7.9, 0.0, -1.73]), np.array([8.0, 3.0, 1.0]))
    t = np.minimum(t_car, t_wall)
    hit = np.isfinite(t)
    if drop_rays:
        phi = np.degrees(np.arctan2(dirs[:, 1], dirs[:, 0]))
        theta = np.degrees(np.arcsin(dirs[:, 2]))
        hit &= ~((phi > -3.0) & (phi < -1.5) & (theta > -5.0) & (theta < -3.0))
    points = np.column_stack([dirs[hit] * t[hit, None], np.full(hit.sum(), 0.3)])
    # S-bar: the box surface sampled every 5 cm, canonical frame
    h = CAR[3:6] / 2
    g = [np.arange(-h[i], h[i] + 1e-9, 0.05) for i in range(3)]
    faces = []
    for axis in range(3):
        others = [g[a] for a in range(3) if a != axis]
        uu, vv = np.meshgrid(*others, indexing="ij")
        for sign in (-1, 1):
            f = np.zeros((uu.size, 3))
            f[:, axis] = sign * h[axis]
            f[:, [a for a in range(3) if a != axis]] = np.column_stack([uu.ravel(), vv.ravel()])
            faces.append(f)
    shape = np.concatenate(faces)
    visible = to_canonical(points[points_in_boxes(points, CAR[None])[:, 0]], CAR)[:, :3]
    return points.astype(np.float32), shape, visible


def test_car_half_behind_wall():
    points, surface, visible = car_wall_scene()
    shape = np.concatenate([visible, surface])  # own returns first, then the "borrowed" complete surface
    labels = compute_labels(points, CAR[None], [shape], [len(visible)], KITTI)
    lab = {tuple(c): (int(f), int(l), float(w)) for c, f, l, w in
           zip(labels.coords, labels.flags, labels.label, labels.weight)}
    world = from_canonical(surface, CAR)
    idx = voxel_indices(world, KITTI)
    hidden = (world[:, 1] > 0.3) & (idx[:, 0] >= 0)
    assert hidden.sum() > 1000
    for c in {tuple(v) for v in idx[hidden]}:
        flags, label, weight = lab[c]
        assert label == 1 and flags & OCCLUDED and flags & BORROWED
        assert not flags & OBSERVED
        assert weight == pytest.approx(0.2)
    # the wall hides the hidden half: the first return on those rays is the wall at x ~ 8
    regions = labels.region()
    for c in list({tuple(v) for v in idx[hidden]})[:50]:
        r_first = regions.first_hit[c[1], c[2]]
        assert KITTI.r_range[0] + r_first * 0.32 < 8.5
    # the visible half: observed positives with weight 1
    vis = voxel_indices(from_canonical(visible, CAR), KITTI)
    for c in {tuple(v) for v in vis if v[0] >= 0}:
        flags, label, weight = lab[c]
        assert label == 1 and flags & OBSERVED and flags & OCCUPIED and weight == 1.0
    # voxels in front of the wall and the car are visible free space: never listed as positive
    front = (labels.label == 1) & ((labels.flags & (OCCLUDED | SIGNAL_MISS)) == 0)
    assert not front.any()
    # code variant: positives all weight 1; in-box negatives 0.2
    code = compute_labels(points, CAR[None], [shape], [len(visible)], KITTI, LabelConfig(delta_mode="code"))
    assert np.all(code.weight[code.label == 1] == 1.0)
    assert np.all(code.weight[(code.label == 0) & ((code.flags & IN_BOX) != 0) & ((code.flags & 3) != 0)]
                  == np.float32(0.2))


def test_label_and_weight_rules():
    f = np.array([
        OCCLUDED | OCCUPIED | OBSERVED | OWN | IN_BOX,  # observed surface: certain positive
        OCCLUDED | BORROWED | IN_BOX,                    # hidden, borrowed only
        OCCLUDED | OWN | IN_BOX,                         # hidden, mirrored (own) point
        OCCLUDED | IN_BOX,                               # hidden, empty in the template
        SIGNAL_MISS | BORROWED,                          # borrowed point outside the box, in R_SM
        OCCLUDED | OCCUPIED,                             # background return
        OCCUPIED | OBSERVED | OWN,                       # outside the (filtered) region
    ], dtype=np.uint8)
    label, w = label_and_weight(f, LabelConfig())
    np.testing.assert_array_equal(label, [1, 1, 1, 0, 1, 0, 0])
    np.testing.assert_allclose(w, [1, 0.2, 0.2, 0.2, 0.2, 1, 0])
    _, w = label_and_weight(f, LabelConfig(delta_mode="borrowed", delta=0.5))
    np.testing.assert_allclose(w, [1, 0.5, 1, 1, 0.5, 1, 0])
    _, w = label_and_weight(f, LabelConfig(delta_mode="code"))
    np.testing.assert_allclose(w, [1, 1, 1, 0.2, 1, 1, 0])
    with pytest.raises(ValueError):
        LabelConfig(delta_mode="paper")


# ----------------------------------------------------------------------------------------------
# real frames
def kitti_scene(root, fid: str):
    objects = frame_objects(KittiLayout(root), fid)
    return objects.points, objects.boxes, objects.shapes(), np.array([len(o) for o in objects.own])


def assert_labels_equal(a, b):
    np.testing.assert_array_equal(a.coords, b.coords)
    np.testing.assert_array_equal(a.flags, b.flags)
    np.testing.assert_array_equal(a.label, b.label)
    np.testing.assert_array_equal(a.weight, b.weight)


def test_numba_matches_dense_numpy_on_real_frames(kitti_root):
    rng = np.random.default_rng(0)
    configs = [LabelConfig(), LabelConfig(delta_mode="code", region=RegionConfig(ground_cut=True, surface_band=True))]
    for fid, config in zip(("000008", "000142"), configs):
        points, boxes, shapes, _ = kitti_scene(kitti_root, fid)
        # half of every shape counts as own, the rest as borrowed, plus jittered borrowed points
        shapes = [np.concatenate([s, s + rng.normal(0, 0.1, s.shape)]) for s in shapes]
        num_own = [len(s) // 2 for s in shapes]
        got = compute_labels(points, boxes, shapes, num_own, KITTI, config)
        ref = compute_labels_numpy(points, boxes, shapes, num_own, KITTI, config)
        assert_labels_equal(got, ref)
        assert got.label.sum() > 100 and (got.flags & BORROWED).any()
        mask, label, weight = got.dense()
        ref_mask, _, _ = ref.dense()
        np.testing.assert_array_equal(mask, ref_mask)
        assert label.sum() == got.label.sum()


def test_numba_matches_dense_numpy_on_full_circle_grid():
    rng = np.random.default_rng(1)
    # the Waymo layout (phi wraps) at coarse bins, so the dense reference stays quick
    grid = SphericalGrid(voxel_size=(0.5, 3.0, 2.0), r_range=(2.94, 74.0), phi_range=(-180.0, 180.0),
                         theta_range=(-33.8, 6.0), name="coarse-waymo")
    points = np.column_stack([rng.uniform(-60, 60, (20000, 2)), rng.uniform(-2.5, 2, 20000), rng.uniform(0, 1, 20000)])
    boxes = np.array([[-20.0, 0.2, -1.0, 4.5, 2.0, 1.7, 1.0], [10.0, 10.0, -0.9, 4.0, 1.8, 1.6, -0.4],
                      [1.0, 0.0, -1.0, 4.0, 2.0, 2.0, 0.0]])
    shapes = [rng.uniform(-b[3:6] / 2, b[3:6] / 2, (800, 3)) for b in boxes]
    got = compute_labels(points, boxes, shapes, [300, 800, 0], grid)
    assert_labels_equal(got, compute_labels_numpy(points, boxes, shapes, [300, 800, 0], grid))


def test_every_object_with_points_has_positive_voxels(kitti_root):
    print("\nframe   objects  positives  delta   listed")
    for path in sorted((kitti_root / "training" / "velodyne").glob("*.bin")):
        points, boxes, shapes, counts = kitti_scene(kitti_root, path.stem)
        labels = compute_labels(points, boxes, shapes, [len(s) for s in shapes], KITTI)
        positive = np.zeros(KITTI.shape, dtype=bool)
        c = labels.coords[labels.label == 1].astype(int)
        positive[c[:, 0], c[:, 1], c[:, 2]] = True
        print(f"{path.stem}  {len(boxes):6d}  {int(labels.label.sum()):8d}  "
              f"{int((labels.weight == np.float32(0.2)).sum()):6d}  {len(labels.coords):7d}")
        for box, shape, n in zip(boxes, shapes, counts):
            idx = voxel_indices(from_canonical(shape, box), KITTI)
            idx = idx[idx[:, 0] >= 0]
            if n == 0:
                continue
            if len(idx) == 0:  # every point outside the grid (beyond its azimuth / elevation / range)
                continue
            assert positive[idx[:, 0], idx[:, 1], idx[:, 2]].any()


# ----------------------------------------------------------------------------------------------
# baking
def write_shapes_table(gtdb_dir, split, out_dir, rng) -> dict:
    """A shapes table per the schema: own + mirrored points, then a few borrowed (jittered) points."""
    import pyarrow.parquet as pq
    objects = pq.read_table(gtdb_dir / f"objects_{split}.parquet")
    rows = {"frame_id": [], "object_index": [], "class": [], "num_own": [], "num_borrowed": [], "points": []}
    for i in range(objects.num_rows):
        own = np.asarray(objects.column("points")[i].values, np.float32).reshape(-1, 4)[:, :3]
        mir = np.asarray(objects.column("mirrored")[i].values, np.float32).reshape(-1, 4)[:, :3]
        base = np.concatenate([own, mir])
        borrowed = (base + rng.normal(0, 0.2, base.shape)).astype(np.float32)
        rows["frame_id"].append(objects.column("frame_id")[i].as_py())
        rows["object_index"].append(objects.column("object_index")[i].as_py())
        rows["class"].append(objects.column("class")[i].as_py())
        rows["num_own"].append(len(base))
        rows["num_borrowed"].append(len(borrowed))
        rows["points"].append(np.concatenate([base, borrowed]))
    table = pa.table({"frame_id": pa.array(rows["frame_id"]), "object_index": pa.array(rows["object_index"], pa.int32()),
                      "class": pa.array(rows["class"]), "num_own": pa.array(rows["num_own"], pa.int32()),
                      "num_borrowed": pa.array(rows["num_borrowed"], pa.int32()),
                      "points": list_column(rows["points"])})
    made_from = objects_fingerprint(gtdb_dir / f"objects_{split}.parquet", split)
    meta = {"schema": "btcdet.shapes/1", "split": split, "table": "shapes", "fingerprint": f"test-{split}",
            "gtdb_fingerprint": made_from}
    write_table_atomic(with_metadata(table, meta), out_dir / f"shapes_{split}.parquet")
    return {(f, o): (p, n) for f, o, p, n in zip(rows["frame_id"], rows["object_index"], rows["points"],
                                                  rows["num_own"])}


def test_baked_labels_equal_the_dense_reference(kitti_root, sample_gtdb, tmp_path):
    """Every baked row, its count columns and its dense arrays equal the dense numpy labels of the frame's scan,
    boxes and shapes-table S-bar; the bytes do not depend on the number of workers."""
    shapes_dir = tmp_path / "shapes"
    expected_shapes = write_shapes_table(sample_gtdb, "val", shapes_dir, np.random.default_rng(2))
    summary = bake_labels(kitti_root, sample_gtdb, "val", tmp_path / "a", shapes_dir=shapes_dir)
    table = read_labels(summary.path)
    source = SceneSource(kitti_root, sample_gtdb, "val", shapes_dir)
    assert table.column("frame_id").to_pylist() == source.frame_ids
    assert summary.objects_without_positives == 0
    for i in range(table.num_rows):
        task = source.task(i)
        assert task.from_shapes_table.all()
        for j, oi in enumerate(task.object_index):
            pts, n = expected_shapes[(task.frame_id, int(oi))]
            np.testing.assert_array_equal(task.shapes[j], pts)
            assert task.num_own[j] == n
        dense = dense_labels_numpy(read_velodyne(task.velodyne_path), task.boxes, task.shapes, task.num_own, KITTI)
        baked = table_labels(table, i)
        assert_labels_equal(baked, dense.sparse(KITTI, LabelConfig()))
        for x, y in zip(baked.dense(), (dense.region, dense.label, dense.weight)):
            np.testing.assert_array_equal(x, y)
        listed = dense.listed
        assert table.column("num_objects")[i].as_py() == len(task.boxes)
        assert table.column("num_occluded")[i].as_py() == np.count_nonzero(dense.flags & OCCLUDED)
        assert table.column("num_signal_miss")[i].as_py() == np.count_nonzero(dense.flags & SIGNAL_MISS)
        assert table.column("num_positive")[i].as_py() == dense.label[listed].sum()
        assert table.column("num_delta")[i].as_py() == np.count_nonzero((dense.weight > 0) & (dense.weight < 1))
        assert (baked.flags & BORROWED).any()
    # same bytes on a rerun and with two workers
    again = bake_labels(kitti_root, sample_gtdb, "val", tmp_path / "b", shapes_dir=shapes_dir, workers=2)
    assert summary.path.read_bytes() == again.path.read_bytes()


def test_bake_cli_fallback_shapes_and_errors(kitti_root, sample_gtdb, tmp_path):
    runner = CliRunner()
    out = tmp_path / "labels"
    res = runner.invoke(main, ["bake-labels", "--data-root", str(kitti_root), "--gtdb", str(sample_gtdb),
                               "--split", "train", "--out", str(out), "--quiet", "--ground-cut"])
    assert res.exit_code == 0, res.output
    table = read_labels(out / "labels_train.parquet")
    labels = table_labels(table, 0)
    assert labels.config.region.ground_cut
    source = SceneSource(kitti_root, sample_gtdb, "train")
    task = source.task(0)
    assert not task.from_shapes_table.any()
    ref = compute_labels_numpy(read_velodyne(task.velodyne_path), task.boxes, task.shapes, task.num_own, KITTI,
                               labels.config)
    assert_labels_equal(labels, ref)
    # a missing table: one line naming the file, exit 1, no output
    bad = tmp_path / "nothing"
    bad.mkdir()
    res = runner.invoke(main, ["bake-labels", "--data-root", str(kitti_root), "--gtdb", str(bad), "--split", "val",
                               "--out", str(tmp_path / "o2")])
    assert res.exit_code == 1 and "frames_val.parquet" in res.output and "Parquet file not found" in res.output
    assert not (tmp_path / "o2").exists() or not any((tmp_path / "o2").iterdir())


# ----------------------------------------------------------------------------------------------
# recovery experiment
def test_recover_kinds_on_car_behind_wall():
    points, surface, visible = car_wall_scene(drop_rays=True)
    codes = shape_miss_kinds(points, CAR[None], [surface], KITTI)[0]
    world = from_canonical(surface, CAR)
    ok = voxel_indices(world, KITTI)[:, 0] >= 0
    eo, sm, so = codes == 1, codes == 2, codes == 4
    # behind the wall: external occlusion; the far faces of the visible half: self-occlusion
    assert eo.sum() > 500 and np.all(world[eo, 1] > -0.1)
    assert so.sum() > 500 and np.all(world[so, 1] < 0.1)
    # signal miss: on empty rays only; the dropped patch (azimuth -3..-1.5 deg, elevation -5..-3 deg) gives
    # some, the rays just past the car's silhouette (empty, bordering returns) the rest
    sidx = voxel_indices(world[sm], KITTI)
    first_hit = compute_regions(points, KITTI).first_hit
    assert np.all(first_hit[sidx[:, 1], sidx[:, 2]] == KITTI.shape[0])
    phi = np.degrees(np.arctan2(world[sm, 1], world[sm, 0]))
    theta = np.degrees(np.arctan2(world[sm, 2], np.hypot(world[sm, 0], world[sm, 1])))
    assert np.count_nonzero((phi > -3.6) & (phi < -0.9) & (theta > -5.5) & (theta < -2.5)) > 20
    assert not np.any(codes[~ok])
    # nothing is added in front of the first return: every added point is at or behind its ray's first hit
    added, counts = recover_scene(points, CAR[None], [surface], parse_mode("eo+sm"), KITTI)
    assert len(added) == len(points) + eo.sum() + sm.sum()
    assert counts == {"eo": int(eo.sum()), "sm": int(sm.sum()), "so": 0}
    np.testing.assert_allclose(added[len(points):, 3], 0.3, atol=1e-6)
    with pytest.raises(ValueError):
        parse_mode("eo+xx")


def test_recover_cli_writes_kitti_layout(kitti_root, sample_gtdb, tmp_path):
    out = tmp_path / "rec"
    res = CliRunner().invoke(main, ["recover-shapes", "--data-root", str(kitti_root), "--gtdb", str(sample_gtdb),
                                    "--split", "val", "--out", str(out), "--mode", "eo+sm+so", "--quiet"])
    assert res.exit_code == 0, res.output
    ids = (out / "ImageSets" / "val.txt").read_text().split()
    assert ids == (kitti_root / "ImageSets" / "val.txt").read_text().split()
    grew = 0
    for fid in ids:
        src = read_velodyne(kitti_root / "training" / "velodyne" / f"{fid}.bin")
        dst = read_velodyne(out / "training" / "velodyne" / f"{fid}.bin")
        np.testing.assert_array_equal(dst[:len(src)], src)
        grew += len(dst) > len(src)
        for sub, ext in (("label_2", "txt"), ("calib", "txt"), ("image_2", "png")):
            assert (out / "training" / sub / f"{fid}.{ext}").read_bytes() == \
                (kitti_root / "training" / sub / f"{fid}.{ext}").read_bytes()
    assert grew >= 3
    assert not any(p.name.startswith(".recover") for p in out.iterdir())
    # an unknown kind is a usage error that names it, before anything is written: the earlier output stays
    before = {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()}
    res = CliRunner().invoke(main, ["recover-shapes", "--data-root", str(kitti_root), "--gtdb", str(sample_gtdb),
                                    "--split", "val", "--out", str(out), "--mode", "xx"])
    assert res.exit_code == 2
    assert "mode 'xx': expected '+'-joined kinds from" in res.output, res.output
    assert {p: p.read_bytes() for p in sorted(out.rglob("*")) if p.is_file()} == before
