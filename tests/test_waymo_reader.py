"""Waymo v2 range images and reader: the numpy conversion against a per-pixel loop and closed forms, and
every bad input as one InputError naming the file (docs/waymo.md)."""

from __future__ import annotations

import math
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from btc_prep.errors import InputError
from btc_prep.parquet_io import write_table
from btc_prep.waymo import v2
from btc_prep.waymo.frame import WAYMO_CLASSES
from btc_prep.waymo.range_image import (
    beam_inclinations, column_azimuths, points_to_range_image, range_image_to_points, rotation_rpy,
)
from btc_prep.waymo.reader import ReaderConfig, read_segment, segment_files
from btc_prep.waymo.synth import WaymoSynthConfig, write_waymo_root


# ------------------------------------------------------------------------------------------------ references
def _rx(a):
    return np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]])


def _ry(a):
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _rz(a):
    return np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])


def _transform(rot, t):
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, t
    return m


def brute_force_points(ranges, extrinsic, row_inclinations, pixel_pose=None, frame_pose=None):
    """One pixel at a time, written from range_image_utils.py's formulas without sharing code with the package."""
    height, width = ranges.shape
    sensor_yaw = math.atan2(extrinsic[1, 0], extrinsic[0, 0])
    out = []
    for i in range(height):
        for j in range(width):
            r = float(ranges[i, j])
            if not r > 0:
                continue
            azimuth = ((width - j - 0.5) / width * 2.0 - 1.0) * math.pi - sensor_yaw
            inc = row_inclinations[i]
            p = np.array([r * math.cos(inc) * math.cos(azimuth), r * math.cos(inc) * math.sin(azimuth),
                          r * math.sin(inc), 1.0])
            p = extrinsic @ p
            if pixel_pose is not None:
                roll, pitch, yaw, x, y, z = (float(v) for v in pixel_pose[i, j])
                world = _transform(_rz(yaw) @ _ry(pitch) @ _rx(roll), (x, y, z)) @ p
                p = np.linalg.inv(frame_pose) @ world
            out.append(p[:3])
    return np.array(out).reshape(-1, 3)


def _random_extrinsic(rng):
    return _transform(_rz(rng.uniform(-math.pi, math.pi)) @ _ry(rng.uniform(-0.1, 0.1)) @ _rx(rng.uniform(-0.1, 0.1)),
                      rng.uniform(-2, 2, 3))


# ------------------------------------------------------------------------------------------------ geometry
def test_inclinations_reverse_values_and_centre_uniform_cells():
    values = np.array([-0.3, -0.1, 0.0, 0.05])
    assert np.array_equal(beam_inclinations(4, values, -1.0, 1.0), values[::-1])
    # Four equal cells between -0.4 and 0.4: centres -0.3, -0.1, 0.1, 0.3, highest row first.
    assert np.allclose(beam_inclinations(4, None, -0.4, 0.4), [0.3, 0.1, -0.1, -0.3])
    assert np.allclose(beam_inclinations(4, np.zeros(0), -0.4, 0.4), [0.3, 0.1, -0.1, -0.3])


def test_column_azimuths_closed_form():
    # Column 0 looks back-left at 3 pi / 4 (identity extrinsic, 4 columns), then clockwise in pi / 2 steps.
    assert np.allclose(column_azimuths(4, np.eye(4)), [0.75 * math.pi, 0.25 * math.pi, -0.25 * math.pi,
                                                       -0.75 * math.pi])
    # A sensor yawed by +0.3 rad sees the same vehicle-frame directions at azimuths 0.3 smaller.
    assert np.allclose(column_azimuths(4, _transform(_rz(0.3), (0, 0, 0))), column_azimuths(4, np.eye(4)) - 0.3)


def test_rotation_rpy_is_z_y_x():
    rng = np.random.default_rng(0)
    for _ in range(5):
        roll, pitch, yaw = rng.uniform(-1, 1, 3)
        assert np.allclose(rotation_rpy(np.array(roll), np.array(pitch), np.array(yaw)),
                           _rz(yaw) @ _ry(pitch) @ _rx(roll), atol=1e-12)


def test_closed_form_pixel():
    ranges = np.zeros((2, 4))
    ranges[0, 1] = 10.0  # row 0: inclination 0.1; column 1: azimuth pi / 4
    ext = _transform(np.eye(3), (1.0, 2.0, 3.0))
    points, mask = range_image_to_points(ranges, ext, np.array([0.1, -0.1]))
    c = 10 * math.cos(0.1) / math.sqrt(2)
    assert np.allclose(points, [[1 + c, 2 + c, 3 + 10 * math.sin(0.1)]])
    assert mask.sum() == 1 and mask[0, 1]
    # The vehicle 1 m further along x at the pixel's time (frame pose: identity) moves the point by 1 m.
    pose = np.zeros((2, 4, 6))
    pose[..., 3] = 1.0
    moved, _ = range_image_to_points(ranges, ext, np.array([0.1, -0.1]), pose, np.eye(4))
    assert np.allclose(moved, points + [1.0, 0.0, 0.0])


@pytest.mark.parametrize("with_pose", [False, True])
def test_range_image_to_points_matches_per_pixel_loop(with_pose):
    rng = np.random.default_rng(1 + with_pose)
    height, width = 6, 20
    ranges = rng.uniform(0.5, 70.0, (height, width))
    ranges[rng.random((height, width)) < 0.3] = 0.0
    ranges[0, 0] = -1.0  # no return
    ext = _random_extrinsic(rng)
    incl = beam_inclinations(height, np.sort(rng.uniform(-0.3, 0.05, height)), -0.3, 0.05)
    pose = frame = None
    if with_pose:
        pose = np.concatenate([rng.uniform(-0.05, 0.05, (height, width, 2)),
                               rng.uniform(-math.pi, math.pi, (height, width, 1)),
                               rng.uniform(-500, 500, (height, width, 3))], axis=2)
        frame = _transform(_rz(0.7) @ _ry(0.02) @ _rx(-0.01), (120.0, -40.0, 3.0))
    points, mask = range_image_to_points(ranges, ext, incl, pose, frame)
    expected = brute_force_points(ranges, ext, incl, pose, frame)
    assert np.array_equal(mask, ranges > 0)
    assert np.allclose(points, expected, atol=1e-9)


def test_points_to_range_image_round_trip_through_pixel_pose():
    rng = np.random.default_rng(3)
    height, width = 8, 32
    ext = _random_extrinsic(rng)
    incl = beam_inclinations(height, None, -0.4, 0.1)
    ranges = np.where(rng.random((height, width)) < 0.6, rng.uniform(1.0, 60.0, (height, width)), 0.0)
    pose = np.concatenate([rng.uniform(-0.05, 0.05, (height, width, 2)), rng.uniform(-3, 3, (height, width, 1)),
                           rng.uniform(-50, 50, (height, width, 3))], axis=2)
    frame = _transform(_rz(0.2), (10.0, 5.0, 0.0))
    frame_points, mask = range_image_to_points(ranges, ext, incl, pose, frame)
    # Back to each pixel's own vehicle frame, then into a range image: the same ranges, the same pixels.
    rows, cols = np.nonzero(mask)
    at_pixel = []
    for p, i, j in zip(frame_points, rows, cols):
        roll, pitch, yaw, x, y, z = pose[i, j]
        world = frame @ np.append(p, 1.0)
        at_pixel.append((np.linalg.inv(_transform(_rz(yaw) @ _ry(pitch) @ _rx(roll), (x, y, z))) @ world)[:3])
    image, got_rows, got_cols = points_to_range_image(np.array(at_pixel), ext, incl, width,
                                                      features=np.arange(len(rows))[:, None])
    assert np.array_equal(got_rows, rows) and np.array_equal(got_cols, cols)
    assert np.allclose(image[..., 0], ranges, atol=1e-9)
    assert np.array_equal(image[rows, cols, 1], np.arange(len(rows)))
    again, _ = range_image_to_points(image[..., 0], ext, incl, pose, frame)
    assert np.allclose(again, frame_points, atol=1e-9)


def test_points_to_range_image_keeps_the_nearest_point_of_a_pixel():
    incl = np.array([0.0, -0.2])
    # All in column 3 (centred on azimuth pi / 8 for 8 columns), row 0.
    direction = np.array([math.cos(math.pi / 8), math.sin(math.pi / 8), 0.0])
    pts = np.array([10.0, 5.0, 7.0])[:, None] * direction + [0.0, 0.0, 0.01]
    image, rows, cols = points_to_range_image(pts, np.eye(4), incl, 8, features=np.array([[1.0], [2.0], [3.0]]))
    assert set(zip(rows, cols)) == {(0, 3)}
    assert image[0, 3, 0] == pytest.approx(np.linalg.norm(pts[1])) and image[0, 3, 1] == 2.0
    assert (image[..., 0] > 0).sum() == 1


# ------------------------------------------------------------------------------------------------ reader
@pytest.fixture(scope="module")
def small_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("waymo") / "root"
    write_waymo_root(root, WaymoSynthConfig(training_segments=1, validation_segments=0, frames=2))
    return root


@pytest.fixture()
def root(small_root, tmp_path) -> Path:
    copy = tmp_path / "root"
    shutil.copytree(small_root, copy)
    return copy


def _segment(root: Path) -> str:
    return v2.WaymoLayout(root).segments("training")[0]


DEFAULTS = ReaderConfig()


def _read_all(root: Path, config: ReaderConfig = DEFAULTS):
    return list(read_segment(v2.WaymoLayout(root), "training", _segment(root), config))


def _rewrite(path: Path, change) -> None:
    table = pq.read_table(path)
    write_table(change(table), path)


def _set_column(table: pa.Table, name: str, array) -> pa.Table:
    return table.set_column(table.schema.get_field_index(name), name, array)


def test_reader_frames_boxes_and_options(small_root):
    frames = _read_all(small_root)
    assert [f.timestamp for f in frames] == sorted(f.timestamp for f in frames) and len(frames) == 2
    boxes = pq.read_table(v2.WaymoLayout(small_root).path("training", v2.LIDAR_BOX, _segment(small_root)))
    kept = pc.is_in(boxes.column(v2.BOX_TYPE), pa.array([1, 2, 4], pa.int8()))
    assert sum(len(f.names) for f in frames) == pc.sum(kept).as_py() < boxes.num_rows  # signs (3) dropped
    for f in frames:
        assert set(f.names) <= set(WAYMO_CLASSES)
        assert f.points.dtype == np.float32 and f.points.shape[1] == 4
        assert 0 <= f.points[:, 3].min() and f.points[:, 3].max() < 1
        assert np.all((-math.pi <= f.boxes[:, 6]) & (f.boxes[:, 6] < math.pi))
        assert np.allclose(f.sensor_origin, [1.43, 0.0, 2.184])
        assert f.frame_id == f"{f.segment}_{f.timestamp}"
    first = _read_all(small_root, ReaderConfig(second_return=False, lasers=(1,)))
    assert 0 < len(first[0].points) < len(frames[0].points)
    every = _read_all(small_root, ReaderConfig(every=2))
    assert [f.timestamp for f in every] == [frames[0].timestamp]
    no_nlz = _read_all(small_root, ReaderConfig(nlz_filter=False))
    assert len(no_nlz[0].points) >= len(frames[0].points)


def test_heading_is_wrapped(root):
    path = v2.WaymoLayout(root).path("training", v2.LIDAR_BOX, _segment(root))
    _rewrite(path, lambda t: _set_column(t, v2.BOX_HEADING, pa.array(np.full(t.num_rows, math.pi))))
    assert all(np.all(f.boxes[:, 6] == -math.pi) for f in _read_all(root) if len(f.boxes))


def test_segment_files_are_the_five_components(small_root):
    files = segment_files(v2.WaymoLayout(small_root), "training", _segment(small_root))
    assert [p.parent.name for p in files] == list(v2.COMPONENTS) and all(p.is_file() for p in files)


@pytest.mark.parametrize("kwargs", [dict(every=0), dict(lasers=()), dict(lasers=(6,)), dict(lasers=(1, 1))])
def test_reader_config_is_validated(kwargs):
    with pytest.raises(InputError):
        ReaderConfig(**kwargs)


def _drop_rows(column: str, value) -> callable:
    return lambda t: t.filter(pc.invert(pc.equal(t.column(column), value)))


def _lidar_row(table: pa.Table, ret: int, row: int, shape) -> pa.Table:
    values_col, shape_col = v2.RANGE_IMAGE[ret]
    shapes = table.column(shape_col).to_pylist()
    shapes[row] = list(shape)
    return _set_column(table, shape_col, pa.array(shapes, table.schema.field(shape_col).type))


def _second_frame(table: pa.Table) -> int:
    return sorted(set(table.column(v2.TIMESTAMP).to_pylist()))[1]


CASES = {
    "missing component folder": (lambda root, seg: shutil.rmtree(root / "training" / v2.LIDAR_POSE),
                                 lambda root, seg: root / "training" / v2.LIDAR_POSE, "missing component folder"),
    "segment missing from a component": (
        lambda root, seg: (root / "training" / v2.VEHICLE_POSE / f"{seg}.parquet").unlink(),
        lambda root, seg: root / "training" / v2.VEHICLE_POSE / f"{seg}.parquet", "has no vehicle_pose file"),
    "laser missing from calibration": (
        lambda root, seg: _rewrite(root / "training" / v2.LIDAR_CALIBRATION / f"{seg}.parquet",
                                   _drop_rows(v2.LASER, 3)),
        lambda root, seg: root / "training" / v2.LIDAR_CALIBRATION / f"{seg}.parquet", "no calibration for laser 3"),
    "frame missing from vehicle pose": (
        lambda root, seg: _rewrite(root / "training" / v2.VEHICLE_POSE / f"{seg}.parquet",
                                   lambda t: _drop_rows(v2.TIMESTAMP, _second_frame(t))(t)),
        lambda root, seg: root / "training" / v2.VEHICLE_POSE / f"{seg}.parquet", "no vehicle pose for frame"),
    "frame missing from TOP pixel pose": (
        lambda root, seg: _rewrite(root / "training" / v2.LIDAR_POSE / f"{seg}.parquet",
                                   lambda t: _drop_rows(v2.TIMESTAMP, _second_frame(t))(t)),
        lambda root, seg: root / "training" / v2.LIDAR_POSE / f"{seg}.parquet", "no TOP pixel pose for frame"),
    "laser missing from a frame": (
        lambda root, seg: _rewrite(root / "training" / v2.LIDAR / f"{seg}.parquet",
                                   lambda t: t.filter(pc.invert(pc.and_(
                                       pc.equal(t.column(v2.LASER), 4),
                                       pc.equal(t.column(v2.TIMESTAMP), _second_frame(t)))))),
        lambda root, seg: root / "training" / v2.LIDAR / f"{seg}.parquet", "has no range image of laser 4"),
    "values length differs from the shape": (
        lambda root, seg: _rewrite(root / "training" / v2.LIDAR / f"{seg}.parquet",
                                   lambda t: _lidar_row(t, 1, 0, (64, 2649, 4))),
        lambda root, seg: root / "training" / v2.LIDAR / f"{seg}.parquet", "values, but its shape"),
    "three channels": (
        lambda root, seg: _rewrite(root / "training" / v2.LIDAR / f"{seg}.parquet",
                                   lambda t: _lidar_row(t, 2, 1, (200, 800, 3))),
        lambda root, seg: root / "training" / v2.LIDAR / f"{seg}.parquet", "expected [H, W, 4]"),
    "rows differ from the inclinations": (
        lambda root, seg: _rewrite(root / "training" / v2.LIDAR / f"{seg}.parquet",
                                   lambda t: _lidar_row(t, 1, 0, (32, 5300, 4))),
        lambda root, seg: root / "training" / v2.LIDAR / f"{seg}.parquet", "has 32 rows, but laser 1 has 64"),
    "pixel pose of another size": (
        lambda root, seg: _rewrite(root / "training" / v2.LIDAR_POSE / f"{seg}.parquet",
                                   lambda t: _lidar_like_pose(t)),
        lambda root, seg: root / "training" / v2.LIDAR_POSE / f"{seg}.parquet", "the pixel pose has shape"),
    "missing column": (
        lambda root, seg: _rewrite(root / "training" / v2.LIDAR_BOX / f"{seg}.parquet",
                                   lambda t: t.drop_columns([v2.BOX_HEADING])),
        lambda root, seg: root / "training" / v2.LIDAR_BOX / f"{seg}.parquet",
        "missing column '[LiDARBoxComponent].box.heading'"),
    "truncated file": (
        lambda root, seg: _truncate(root / "training" / v2.LIDAR / f"{seg}.parquet"),
        lambda root, seg: root / "training" / v2.LIDAR / f"{seg}.parquet", "not a readable Parquet file"),
    "corrupt data page": (
        lambda root, seg: _corrupt(root / "training" / v2.LIDAR / f"{seg}.parquet"),
        lambda root, seg: root / "training" / v2.LIDAR / f"{seg}.parquet", "corrupt Parquet file"),
}


def _lidar_like_pose(table: pa.Table) -> pa.Table:
    values_col, shape_col = v2.PIXEL_POSE
    shapes = [[64, 2000, 6]] * table.num_rows
    values = [np.zeros(64 * 2000 * 6, np.float32)] * table.num_rows
    table = _set_column(table, shape_col, pa.array(shapes, table.schema.field(shape_col).type))
    return _set_column(table, values_col, pa.array(values, pa.list_(pa.float32())))


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])


def _corrupt(path: Path) -> None:
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    path.write_bytes(bytes(data))


@pytest.mark.parametrize("case", list(CASES))
def test_bad_input_names_the_file(root, case):
    damage, named, reason = CASES[case]
    seg = _segment(root)
    damage(root, seg)
    with pytest.raises(InputError) as err:
        v2.WaymoLayout(root).segments("training")
        _read_all(root)
    assert Path(err.value.path) == named(root, seg), str(err.value)
    assert reason in err.value.reason
    assert "\n" not in str(err.value)


def test_segment_missing_from_a_component_fails_read_segment_too(root):
    seg = _segment(root)
    missing = root / "training" / v2.LIDAR_BOX / f"{seg}.parquet"
    missing.unlink()
    with pytest.raises(InputError) as err:
        list(read_segment(v2.WaymoLayout(root), "training", seg))
    assert Path(err.value.path) == missing


# ------------------------------------------------------------------------------------------------ real data
REAL_VEHICLE_POSE = os.environ.get("WAYMO_V2_VEHICLE_POSE")


@pytest.mark.skipif(not REAL_VEHICLE_POSE, reason="set WAYMO_V2_VEHICLE_POSE to a released vehicle_pose Parquet file "
                                                 "(e.g. waymo-open-dataset src/waymo_open_dataset/v2/testdata/dataset/"
                                                 "vehicle_pose/10023947602400723454_1120_000_1140_000.parquet)")
def test_real_vehicle_pose_file_has_our_columns_and_row_major_transforms():
    path = Path(REAL_VEHICLE_POSE)
    table = v2.read_component(path, [v2.SEGMENT, v2.TIMESTAMP, v2.WORLD_FROM_VEHICLE])
    values = np.asarray(pc.list_flatten(table.column(v2.WORLD_FROM_VEHICLE).combine_chunks()), np.float64)
    poses = values.reshape(-1, 4, 4)
    assert np.allclose(poses[:, 3], [0, 0, 0, 1])  # row-major: the translation is the last column
    rot = poses[:, :3, :3]
    assert np.allclose(rot @ rot.transpose(0, 2, 1), np.eye(3), atol=1e-5)
