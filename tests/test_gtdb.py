"""build-gtdb on the real sample and on tiny hand-made datasets, including every kind of bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from btc_prep import geometry as g
from btc_prep import kitti
from btc_prep.gtdb import GtdbConfig, build_gtdb, lidar_boxes, object_mirrored, object_points, read_objects
from cli.prep import main as prep_cli

P2 = np.array([[721.5377, 0, 609.5593, 44.85728], [0, 721.5377, 172.854, 0.2163791], [0, 0, 1, 0.002745884]])
TR = np.array([[0.0, -1.0, 0.0, -0.004], [0.0, 0.0, -1.0, -0.076], [1.0, 0.0, 0.0, -0.272]])
CALIB = kitti.Calib(P2, np.eye(3), TR)
CAR_LINE = "Car 0.00 0 -1.58 587.0 173.0 614.0 200.0 1.50 1.60 3.90 {x:.2f} 1.65 {z:.2f} -1.57\n"


def make_dataset(root: Path, n_frames: int = 3, seed: int = 0) -> Path:
    """Frames with one car at 10-30 m ahead, points on its surface and on the ground; plus a far, empty car."""
    rng = np.random.default_rng(seed)
    lines = []
    for i in range(n_frames):
        fid = f"{i:06d}"
        layout = kitti.KittiLayout(root)
        z = 10.0 + 10 * i
        box = g.camera_to_lidar_boxes(np.array([[0.5, 1.65, z]]), np.array([[1.5, 1.6, 3.9]]), np.array([-1.57]),
                                      CALIB)[0]
        local = rng.uniform(-0.5, 0.5, size=(400, 3)) * box[3:6]
        car = np.column_stack([g.from_canonical(local, box), rng.uniform(size=400)])
        ground = np.column_stack([rng.uniform(0, 40, 600), rng.uniform(-10, 10, 600), np.full(600, -1.73),
                                  rng.uniform(size=600)])
        kitti.write_velodyne(layout.velodyne(fid), np.concatenate([car, ground]).astype(np.float32))
        kitti.write_calib(layout.calib(fid), CALIB)
        layout.label(fid).parent.mkdir(parents=True, exist_ok=True)
        layout.label(fid).write_text(CAR_LINE.format(x=0.5, z=z) + CAR_LINE.format(x=-4.0, z=60.0)
                                     + "DontCare -1 -1 -10 1 2 3 4 -1 -1 -1 -1000 -1000 -1000 -10\n")
        lines.append(fid)
    (root / "ImageSets").mkdir(parents=True, exist_ok=True)
    (root / "ImageSets" / "train.txt").write_text("\n".join(lines) + "\n")
    return root


def run_cli(*args):
    return CliRunner().invoke(prep_cli, ["build-gtdb", *map(str, args)])


# ---------------------------------------------------------------------------------------------- real frames
def test_sample_object_counts(sample_gtdb):
    counts: dict[str, int] = {}
    for split in ("train", "val"):
        for name in read_objects(sample_gtdb / f"objects_{split}.parquet").column("class").to_pylist():
            counts[name] = counts.get(name, 0) + 1
    assert counts == {"Car": 35, "Pedestrian": 14, "Cyclist": 6, "Van": 1, "Truck": 1, "Misc": 1}


def test_sample_points_equal_brute_force(sample_gtdb, kitti_root):
    table = read_objects(sample_gtdb / "objects_val.parquet")
    boxes = lidar_boxes(table)
    layout = kitti.KittiLayout(kitti_root)
    frame_ids = table.column("frame_id").to_pylist()
    for i, fid in enumerate(frame_ids):
        scan = kitti.read_velodyne(layout.velodyne(fid)).astype(np.float64)
        local = g.to_canonical(scan, boxes[i])
        half = boxes[i][3:6] / 2
        inside = (np.abs(local[:, :3]) <= half).all(axis=1)
        pts = object_points(table, i)
        assert len(pts) == inside.sum() == table.column("num_points")[i].as_py()
        np.testing.assert_allclose(pts, local[inside].astype(np.float32), atol=1e-5)
        assert (np.abs(pts[:, :3]) <= half + 1e-4).all()


def test_sample_mirrors_only_for_car_and_cyclist(sample_gtdb):
    table = read_objects(sample_gtdb / "objects_train.parquet")
    for i, name in enumerate(table.column("class").to_pylist()):
        mirrored = object_mirrored(table, i)
        if name not in ("Car", "Cyclist"):
            assert len(mirrored) == 0
            continue
        own = object_points(table, i)
        assert len(mirrored) > 0
        back = mirrored.copy()
        back[:, 1] *= -1
        # every mirrored point is the reflection of one observed point
        d = np.linalg.norm(back[:, None, :3] - own[None, :, :3], axis=2).min(axis=1)
        assert d.max() < 1e-6


def test_sample_parquet_readable_without_our_code(sample_gtdb):
    path = sample_gtdb / "objects_train.parquet"
    table = pq.read_table(path)
    meta = json.loads(table.schema.metadata[b"btcdet"])
    assert meta["schema"] == "btcdet.gtdb/1" and meta["split"] == "train" and meta["table"] == "objects"
    assert meta["mirror_classes"] == ["Car", "Cyclist"]
    row = table.slice(0, 1).to_pylist()[0]
    assert len(row["points"]) == 4 * row["num_points"]
    frames = pq.read_table(sample_gtdb / "frames_train.parquet").to_pylist()
    assert [f["frame_id"] for f in frames] == ["000000", "000003", "000007", "000009", "000142", "000217"]
    assert frames[0]["image_width"] == 1224 and len(frames[0]["P2"]) == 12
    assert 0 < frames[0]["num_points_fov"] < frames[0]["num_points"]


def test_sample_difficulty_column(sample_gtdb):
    table = read_objects(sample_gtdb / "objects_val.parquet")
    rows = {(r["frame_id"], r["object_index"]): r["difficulty"] for r in
            table.select(["frame_id", "object_index", "difficulty"]).to_pylist()}
    assert rows[("000001", 0)] == 1 and rows[("000001", 1)] == -1 and rows[("000076", 1)] == 0


# ---------------------------------------------------------------------------------------------- tiny datasets
def test_rerun_is_byte_identical_and_workers_agree(tmp_path):
    root = make_dataset(tmp_path / "data", n_frames=4)
    build_gtdb(root, "train", tmp_path / "a")
    build_gtdb(root, "train", tmp_path / "b")
    build_gtdb(root, "train", tmp_path / "c", workers=2)
    for name in ("objects_train.parquet", "frames_train.parquet"):
        ref = (tmp_path / "a" / name).read_bytes()
        assert (tmp_path / "b" / name).read_bytes() == ref
        assert (tmp_path / "c" / name).read_bytes() == ref


def test_zero_point_object_kept_and_dontcare_excluded(tmp_path):
    root = make_dataset(tmp_path / "data", n_frames=1)
    summary = build_gtdb(root, "train", tmp_path / "out")
    table = read_objects(summary.objects_path)
    assert table.column("class").to_pylist() == ["Car", "Car"]
    assert table.column("object_index").to_pylist() == [0, 1]
    assert table.column("num_points").to_pylist()[1] == 0 and summary.objects_without_points == 1
    assert len(object_points(table, 1)) == 0 and len(object_mirrored(table, 1)) == 0


def test_class_selection(tmp_path):
    root = make_dataset(tmp_path / "data", n_frames=1)
    summary = build_gtdb(root, "train", tmp_path / "out", GtdbConfig(classes=("Pedestrian",)))
    assert read_objects(summary.objects_path).num_rows == 0
    with pytest.raises(ValueError, match="DontCare"):
        GtdbConfig(classes=("DontCare",))


def test_cli_prints_summary(tmp_path):
    root = make_dataset(tmp_path / "data", n_frames=2)
    result = run_cli("--data-root", root, "--split", "train", "--out", tmp_path / "out")
    assert result.exit_code == 0, result.output
    assert "Car" in result.output and "objects with 0 points: 2" in result.output


def _corrupt_bin(root):
    path = root / "training" / "velodyne" / "000001.bin"
    path.write_bytes(path.read_bytes()[:-4])
    return str(path), "not a multiple of 16"


def _nan_points(root):
    path = root / "training" / "velodyne" / "000001.bin"
    pts = kitti.read_velodyne(path)
    pts[7, 0] = np.nan
    pts.tofile(path)
    return str(path), "NaN/inf"


def _empty_scan(root):
    path = root / "training" / "velodyne" / "000002.bin"
    path.write_bytes(b"")
    return str(path), "empty point cloud"


def _bad_field_count(root):
    path = root / "training" / "label_2" / "000001.txt"
    path.write_text(path.read_text() + "Car 0.00 0 -1.58 587.0 173.0\n")
    return f"{path}:4", "6 fields, expected 15"


def _unknown_class(root):
    path = root / "training" / "label_2" / "000000.txt"
    lines = path.read_text().splitlines()
    lines[1] = lines[1].replace("Car", "Bus", 1)
    path.write_text("\n".join(lines) + "\n")
    return f"{path}:2", "unknown class 'Bus'"


def _calib_missing_key(root):
    path = root / "training" / "calib" / "000002.txt"
    path.write_text("\n".join(l for l in path.read_text().splitlines() if not l.startswith("Tr_velo_to_cam")))
    return str(path), "missing calib key(s): Tr_velo_to_cam"


def _missing_frame_files(root):
    image_set = root / "ImageSets" / "train.txt"
    image_set.write_text(image_set.read_text() + "000099\n")
    return f"{image_set}:4", "frame 000099: missing"


@pytest.mark.parametrize("breaker", [_corrupt_bin, _nan_points, _empty_scan, _bad_field_count, _unknown_class,
                                     _calib_missing_key, _missing_frame_files])
def test_bad_input_one_line_error_no_output(tmp_path, breaker):
    root = make_dataset(tmp_path / "data", n_frames=3)
    where, message = breaker(root)
    out = tmp_path / "out"
    result = run_cli("--data-root", root, "--split", "train", "--out", out, "--workers", "2")
    assert result.exit_code == 1
    err_lines = [line for line in result.output.splitlines() if line.startswith("error:")]
    assert len(err_lines) == 1, result.output
    assert where in err_lines[0] and message in err_lines[0]
    assert not out.exists() or list(out.iterdir()) == []
