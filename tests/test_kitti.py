"""KITTI file I/O, difficulty and FOV against hand-worked values and brute force, on the real sample."""

from __future__ import annotations

import numpy as np
import pytest

from btc_prep import kitti
from btc_prep.errors import InputError


def _layout(root):
    return kitti.KittiLayout(root)


def _all_ids(root):
    return sorted(kitti.read_image_set(root / "ImageSets" / "train.txt")
                  + kitti.read_image_set(root / "ImageSets" / "val.txt"))


def test_label_counts_per_class(kitti_root):
    counts: dict[str, int] = {}
    for fid in _all_ids(kitti_root):
        for name in kitti.read_label(_layout(kitti_root).label(fid)).names:
            counts[name] = counts.get(name, 0) + 1
    assert counts == {"Car": 35, "Pedestrian": 14, "Cyclist": 6, "Van": 1, "Truck": 1, "Misc": 1, "DontCare": 26}


def test_label_round_trip_reproduces_file_text(kitti_root, tmp_path):
    for fid in _all_ids(kitti_root):
        path = _layout(kitti_root).label(fid)
        labels = kitti.read_label(path)
        original = [" ".join(line.split()) for line in path.read_text().splitlines() if line.strip()]
        written = kitti.format_label(labels).splitlines()
        # DontCare lines carry integer sentinels (-1, -1000) that we write with 2 decimals like every value.
        keep = [i for i, line in enumerate(original) if not line.startswith("DontCare")]
        assert [written[i] for i in keep] == [original[i] for i in keep]
        np.testing.assert_array_equal([[float(v) for v in line.split()[1:]] for line in written],
                                      [[float(v) for v in line.split()[1:]] for line in original])
        kitti.write_label(tmp_path / f"{fid}.txt", labels)
        again = kitti.read_label(tmp_path / f"{fid}.txt")
        assert again.names == labels.names
        np.testing.assert_array_equal(again.location, labels.location)


def test_prediction_labels_with_score_round_trip(tmp_path):
    path = tmp_path / "p.txt"
    path.write_text("Car   -1 -1 0.50 10.00 20.00 110.00 80.00 1.50 1.60 3.90 1.00 1.70 20.00 -1.57 0.912345\n\n")
    labels = kitti.read_label(path, with_score=True)
    assert labels.score.tolist() == [0.912345]
    kitti.write_label(tmp_path / "q.txt", labels)
    assert kitti.read_label(tmp_path / "q.txt", with_score=True).score.tolist() == [0.912345]


@pytest.mark.parametrize("text,with_score,needle", [
    ("Car 0 0 0 1 2 3 4 1 1 1 1 1 1\n", None, ":1: 14 fields"),
    ("Car 0 0 0 1 2 3 4 1 1 1 1 1 1 0\nCar 0 0 0 1 2 3 4 1 1 1 1 1 1 0 0.5\n", None, ":2: 16 fields"),
    ("Car 0 0 0 1 2 3 4 1 1 1 1 1 1 0\n", True, ":1: 15 fields, expected 16"),
    ("Bus 0 0 0 1 2 3 4 1 1 1 1 1 1 0\n", None, ":1: unknown class 'Bus'"),
    ("Car 0 0 x 1 2 3 4 1 1 1 1 1 1 0\n", None, ":1: non-numeric"),
    ("Car 0 0 nan 1 2 3 4 1 1 1 1 1 1 0\n", None, ":1: NaN/inf"),
])
def test_label_errors_name_file_and_line(tmp_path, text, with_score, needle):
    path = tmp_path / "000001.txt"
    path.write_text(text)
    with pytest.raises(InputError) as err:
        kitti.read_label(path, with_score=with_score)
    assert str(path) + needle in str(err.value)


def test_calib_matches_explicit_matrix_products(kitti_root):
    calib = kitti.read_calib(_layout(kitti_root).calib("000008"))
    rng = np.random.default_rng(0)
    pts = rng.uniform(-40, 40, size=(50, 3))
    expected = np.array([calib.R0_rect @ (calib.Tr_velo_to_cam @ np.append(p, 1.0)) for p in pts])
    np.testing.assert_allclose(calib.lidar_to_rect(pts), expected, atol=1e-12)
    np.testing.assert_allclose(calib.rect_to_lidar(expected), pts, atol=1e-9)
    uv, depth = calib.rect_to_image(expected)
    hom = np.array([calib.P2 @ np.append(p, 1.0) for p in expected])
    np.testing.assert_allclose(uv, hom[:, :2] / hom[:, 2:], rtol=1e-12)
    np.testing.assert_allclose(depth, hom[:, 2])


def test_calib_round_trip_and_missing_key(tmp_path, kitti_root):
    calib = kitti.read_calib(_layout(kitti_root).calib("000000"))
    kitti.write_calib(tmp_path / "c.txt", calib)
    again = kitti.read_calib(tmp_path / "c.txt")
    np.testing.assert_allclose(again.velo_to_rect, calib.velo_to_rect, rtol=1e-12)
    text = [line for line in (tmp_path / "c.txt").read_text().splitlines() if not line.startswith("R0_rect")]
    (tmp_path / "bad.txt").write_text("\n".join(text))
    with pytest.raises(InputError, match=r"bad\.txt: missing calib key\(s\): R0_rect"):
        kitti.read_calib(tmp_path / "bad.txt")


def test_png_size_from_header(kitti_root):
    layout = _layout(kitti_root)
    assert kitti.png_size(layout.image("000000")) == (1224, 370)
    assert kitti.png_size(layout.image("000006")) == (1238, 374)
    assert layout.image_size("000008") == (1242, 375)


def test_difficulty_hand_worked(kitti_root):
    layout = _layout(kitti_root)

    def levels(fid):
        lab = kitti.read_label(layout.label(fid))
        return dict(zip(range(len(lab)), kitti.difficulty(lab.bbox, lab.occluded, lab.truncated).tolist()))

    # 000001: Truck height 32.85 px, visible -> moderate; Car 21.58 px -> unknown; Cyclist occlusion 3 -> unknown.
    assert [levels("000001")[i] for i in range(3)] == [1, -1, -1]
    # 000076: truncation 0.28 -> moderate; 131.8 px fully visible -> easy; occlusion 2 -> hard (twice)
    lv = levels("000076")
    assert [lv[0], lv[1], lv[2], lv[8]] == [1, 0, 2, 2]
    # 000142: truncation 0.75 -> unknown
    assert levels("000142")[0] == -1


def test_difficulty_boundaries_follow_the_devkit():
    # The devkit ignores height <= MIN_HEIGHT: exactly 40 px is moderate, exactly 25 px is in no difficulty.
    bbox = np.array([[0, 0, 10, 40.01], [0, 0, 10, 40.0], [0, 0, 10, 25.01], [0, 0, 10, 25.0], [0, 0, 10, 50]])
    level = kitti.difficulty(bbox, np.zeros(5, int), np.zeros(5))
    assert level.tolist() == [0, 1, 1, -1, 0]
    trunc = np.array([0.15, 0.16, 0.3, 0.31, 0.5, 0.51])
    level = kitti.difficulty(np.tile([0, 0, 10, 50.0], (6, 1)), np.zeros(6, int), trunc)
    assert level.tolist() == [0, 1, 1, 2, 2, -1]


def test_fov_mask_against_per_point_projection(kitti_root):
    layout = _layout(kitti_root)
    points = kitti.read_velodyne(layout.velodyne("000003"))[::50]
    calib = kitti.read_calib(layout.calib("000003"))
    w, h = layout.image_size("000003")
    m = calib.P2 @ calib.velo_to_rect
    expected = []
    for p in points:
        u, v, d = m @ np.append(p[:3].astype(np.float64), 1.0)
        expected.append(d > 0 and 0 <= u / d < w and 0 <= v / d < h)
    np.testing.assert_array_equal(kitti.fov_mask(points, calib, (w, h)), expected)
    assert 0.1 < np.mean(expected) < 0.25  # a full 360-degree scan, about 1/6 of it in the camera view


def test_velodyne_errors(tmp_path):
    (tmp_path / "odd.bin").write_bytes(b"\0" * 20)
    with pytest.raises(InputError, match=r"odd\.bin: size 20 bytes is not a multiple of 16"):
        kitti.read_velodyne(tmp_path / "odd.bin")
    (tmp_path / "empty.bin").write_bytes(b"")
    with pytest.raises(InputError, match=r"empty\.bin: empty point cloud"):
        kitti.read_velodyne(tmp_path / "empty.bin")
    assert kitti.read_velodyne(tmp_path / "empty.bin", allow_empty=True).shape == (0, 4)
    pts = np.ones((5, 4), np.float32)
    pts[3, 2] = np.inf
    pts.tofile(tmp_path / "inf.bin")
    with pytest.raises(InputError, match=r"inf\.bin: 1 points with NaN/inf values \(first at point index 3\)"):
        kitti.read_velodyne(tmp_path / "inf.bin")


def test_velodyne_reduced_layout(tmp_path):
    layout = kitti.KittiLayout(tmp_path, velodyne_dir="velodyne_reduced")
    pts = np.arange(16, dtype=np.float32).reshape(4, 4)
    kitti.write_velodyne(layout.velodyne("000001"), pts)
    assert layout.velodyne("000001") == tmp_path / "training" / "velodyne_reduced" / "000001.bin"
    np.testing.assert_array_equal(kitti.read_velodyne(layout.velodyne("000001")), pts)
