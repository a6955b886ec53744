"""Synthetic Waymo v2 roots: the reader gives back the cast points (through the per-pixel pose), the labels
follow the points, the bytes follow the seed, and the command refuses folders it did not write."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from btc_prep.errors import InputError
from btc_prep.geometry import points_in_boxes
from btc_prep.waymo import v2
from btc_prep.waymo.range_image import range_image_to_points
from btc_prep.waymo.reader import ReaderConfig, read_segment
from btc_prep.waymo.synth import (
    LIDARS, TOP_INCLINATIONS, WaymoSynthConfig, generate_segment, segment_name, write_waymo_root,
)
from cli.prep import main as prep_cli

SMALL = WaymoSynthConfig(training_segments=1, validation_segments=1, frames=2)
TINY = WaymoSynthConfig(seed=5, training_segments=1, validation_segments=0, frames=1)

# Reader points against the exact cast points. The stored values are float32, as in the dataset: ranges up to
# 75 m (half an ulp: 4 um), and TOP's pixel poses, whose x and y reach 4096 m (half an ulp: 0.24 mm per
# coordinate) and whose yaw (half an ulp of pi: 1.2e-7 rad) turns points up to 80 m away (10 um); the reader's
# float32 output adds 4 um. Together < 0.4 mm.
TOLERANCE_M = 5e-4


@pytest.fixture(scope="module")
def small_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("waymo_synth") / "root"
    write_waymo_root(root, SMALL)
    return root


@pytest.fixture(scope="module")
def truth():
    return generate_segment(SMALL, "training", 0)


DEFAULTS = ReaderConfig()


def _frames(root: Path, segment: str, config: ReaderConfig = DEFAULTS, split: str = "training"):
    return list(read_segment(v2.WaymoLayout(root), split, segment, config))


def test_reader_gives_back_the_cast_points_through_the_pixel_pose(small_root, truth):
    frames = _frames(small_root, truth.name, ReaderConfig(nlz_filter=False))
    assert [f.timestamp for f in frames] == sorted(truth.truth)
    for frame in frames:
        exact = truth.truth[frame.timestamp]
        assert frame.points.shape == exact.shape
        assert np.abs(frame.points[:, :3] - exact[:, :3]).max() < TOLERANCE_M
        assert np.abs(frame.points[:, 3] - exact[:, 3]).max() < 1e-6
    # The default drops the points flagged in a no-label zone, and only those.
    kept = _frames(small_root, truth.name)
    for frame in kept:
        exact = truth.truth[frame.timestamp][~truth.truth_nlz[frame.timestamp]]
        assert np.abs(frame.points[:, :3] - exact[:, :3]).max() < TOLERANCE_M


def test_the_pixel_pose_correction_matters(small_root, truth):
    layout = v2.WaymoLayout(small_root)
    table = pq.read_table(layout.path("training", v2.LIDAR, truth.name))
    top = next(i for i, n in enumerate(table.column(v2.LASER).to_pylist()) if n == 1)
    image = np.asarray(table.column(v2.RANGE_IMAGE[1][0])[top].values, np.float32).reshape(64, 2650, 4)
    frame = _frames(small_root, truth.name, ReaderConfig(lasers=(1,), second_return=False, nlz_filter=False))[0]
    # Without the per-pixel pose the vehicle's motion during the sweep (0.8 m, 1.1 deg) displaces the points.
    uncorrected, _ = range_image_to_points(image[..., 0], LIDARS[0].extrinsic(), LIDARS[0].row_inclinations())
    assert np.abs(uncorrected - frame.points[:, :3]).max() > 0.3


def test_labels_follow_the_points(small_root, truth):
    table = pq.read_table(v2.WaymoLayout(small_root).path("training", v2.LIDAR_BOX, truth.name))
    types = set(table.column(v2.BOX_TYPE).to_pylist())
    assert {1, 3} <= types <= {1, 2, 3, 4}
    for frame in _frames(small_root, truth.name, ReaderConfig(nlz_filter=False)):
        counted = points_in_boxes(frame.points, frame.boxes).sum(axis=0)
        # Equal up to a point on a box face moved by the float32 storage.
        assert np.abs(counted - frame.num_lidar_points).max() <= 1
        assert frame.num_lidar_points.max() > 50
        assert set(frame.stated_difficulty.tolist()) <= {0, 2}
        assert np.all(frame.num_lidar_points[frame.stated_difficulty == 2] > 5)
    difficulty = pq.read_table(v2.WaymoLayout(small_root).path("validation", v2.LIDAR_BOX,
                                                                segment_name(SMALL.seed, "validation", 0)))
    assert 2 in set(difficulty.column(v2.BOX_DIFFICULTY).to_pylist()) | set(table.column(v2.BOX_DIFFICULTY).to_pylist())


def test_calibration_and_range_image_sizes(small_root, truth):
    layout = v2.WaymoLayout(small_root)
    cal = pq.read_table(layout.path("training", v2.LIDAR_CALIBRATION, truth.name))
    rows = {n: i for i, n in enumerate(cal.column(v2.LASER).to_pylist())}
    top = np.array(cal.column(v2.INCLINATION_VALUES)[rows[1]].as_py())
    assert np.array_equal(top, TOP_INCLINATIONS) and len(top) == 64
    assert np.ptp(np.diff(top)) > 0.005  # non-uniform: spacing from 2.8 mrad to 11 mrad
    assert all(cal.column(v2.INCLINATION_VALUES)[rows[n]].as_py() is None for n in (2, 3, 4, 5))
    lidar = pq.read_table(layout.path("training", v2.LIDAR, truth.name))
    shapes = {(n, tuple(s)) for n, s in zip(lidar.column(v2.LASER).to_pylist(),
                                            lidar.column(v2.RANGE_IMAGE[1][1]).to_pylist())}
    assert shapes == {(1, (64, 2650, 4))} | {(n, (200, 600, 4)) for n in (2, 3, 4, 5)}
    pose = pq.read_table(layout.path("training", v2.LIDAR_POSE, truth.name))
    assert pose.column(v2.LASER).to_pylist() == [1, 1]
    assert [tuple(s) for s in pose.column(v2.PIXEL_POSE[1]).to_pylist()] == [(64, 2650, 6)] * 2
    # Transforms are 16 row-major values: the last row of every pose is 0 0 0 1.
    poses = np.asarray(pc.list_flatten(pq.read_table(layout.path("training", v2.VEHICLE_POSE, truth.name))
                                       .column(v2.WORLD_FROM_VEHICLE).combine_chunks())).reshape(-1, 4, 4)
    assert np.allclose(poses[:, 3], [0, 0, 0, 1]) and not np.allclose(poses[0], poses[1])
    heading = np.arctan2(poses[:, 1, 0], poses[:, 0, 0])
    assert abs(heading[1] - heading[0] - SMALL.yaw_rate * 0.1) < 1e-9


def test_same_seed_same_bytes(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_waymo_root(a, TINY)
    write_waymo_root(b, TINY)
    files = sorted(p.relative_to(a) for p in a.rglob("*.parquet"))
    assert len(files) == 5
    assert all((a / f).read_bytes() == (b / f).read_bytes() for f in files)
    assert (a / "synth.json").read_text() == (b / "synth.json").read_text()


def test_refuses_a_folder_it_did_not_write_and_cleans_its_own(tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine\n")
    with pytest.raises(InputError) as err:
        write_waymo_root(foreign, TINY)
    assert Path(err.value.path) == foreign and sorted(p.name for p in foreign.iterdir()) == ["notes.txt"]
    kitti = tmp_path / "kitti"
    kitti.mkdir()
    (kitti / "synth.json").write_text(json.dumps({"frames": 20}) + "\n")  # a KITTI synth root's marker
    with pytest.raises(InputError):
        write_waymo_root(kitti, TINY)
    # A rerun with fewer segments leaves exactly the new run's segments.
    root = tmp_path / "root"
    write_waymo_root(root, WaymoSynthConfig(seed=5, training_segments=2, validation_segments=0, frames=1))
    write_waymo_root(root, TINY)
    assert v2.WaymoLayout(root).segments("training") == [segment_name(5, "training", 0)]


def test_cli_synth_format_waymo(tmp_path):
    runner = CliRunner()
    out = tmp_path / "root"
    result = runner.invoke(prep_cli, ["synth", "--format", "waymo", "--out", str(out), "--seed", "5",
                                      "--train-segments", "1", "--val-segments", "0", "--segment-frames", "1",
                                      "--quiet"])
    assert result.exit_code == 0, result.output
    reference = tmp_path / "reference"
    write_waymo_root(reference, TINY)
    assert all((out / p.relative_to(reference)).read_bytes() == p.read_bytes() for p in reference.rglob("*.parquet"))
    frames = _frames(out, segment_name(5, "training", 0))
    assert len(frames) == 1 and len(frames[0].points) > 100_000
    # An option of the other format is a usage error; a foreign folder is one error line, exit 1.
    assert runner.invoke(prep_cli, ["synth", "--format", "waymo", "--out", str(out), "--fov", "360"]).exit_code == 2
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "data.bin").write_bytes(b"x")
    result = runner.invoke(prep_cli, ["synth", "--format", "waymo", "--out", str(foreign), "--quiet"])
    assert result.exit_code == 1
    assert result.output.strip().splitlines()[-1].startswith(f"error: {foreign}: holds files")
    assert "Traceback" not in result.output
