"""The Waymo pipeline: WaymoFrames -> gtdb rows in the sensor frame, the points store, sharded builds, the Waymo
training config, and a synthetic v2 root through build-gtdb, assemble-shapes, bake-labels, btc-train,
inference and the Waymo metric."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from btc_model.config import ConfigError, config_from_dict, load_config
from btc_prep.errors import InputError
from btc_prep.geometry import points_in_boxes, to_canonical
from btc_prep.gtdb import Shard, open_split
from btc_prep.parquet_io import table_metadata
from btc_prep.scans import PointsStore, points_digest, scan_source, write_points_store
from btc_prep.waymo.frame import WaymoFrame
from btc_prep.waymo.gtdb import build_waymo_gtdb, frame_rows, tables_from_rows
from btc_prep.waymo.synth import WaymoSynthConfig, write_waymo_root
from conftest import tiny_config_tables

ORIGIN = np.array([1.43, -0.25, 2.18])


def _frame(seed: int = 0) -> WaymoFrame:
    """A vehicle with 30 returns, a pedestrian with 3 and a cyclist with none, plus 200 ground points; vehicle frame."""
    rng = np.random.default_rng(seed)
    boxes = np.array([[12.0, 3.0, 0.9, 4.6, 2.0, 1.7, 0.4],
                      [-6.0, -8.0, 0.85, 0.8, 0.7, 1.7, -2.0],
                      [30.0, 10.0, 0.9, 1.8, 0.8, 1.7, 3.0]])
    car = rng.uniform([-2.2, -0.9, -0.8], [2.2, 0.9, 0.8], (30, 3))
    c, s = math.cos(0.4), math.sin(0.4)
    car = car @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + boxes[0, :3]
    ped = boxes[1, :3] + rng.uniform(-0.2, 0.2, (3, 3))
    ground = np.column_stack([rng.uniform(-40, 40, (200, 2)), np.full(200, -0.05)])
    xyz = np.concatenate([car, ped, ground])
    points = np.column_stack([xyz, rng.uniform(0, 0.9, len(xyz))]).astype(np.float32)
    return WaymoFrame(segment="seg_a", timestamp=1_000_000 + seed, points=points, sensor_origin=ORIGIN,
                      world_from_vehicle=np.eye(4), boxes=boxes, names=("Vehicle", "Pedestrian", "Cyclist"),
                      object_ids=("v", "p", "c"), num_lidar_points=np.array([30, 3, 0]),
                      stated_difficulty=np.array([0, 0, 2], np.int8))


def test_frame_rows_are_in_the_sensor_frame():
    frame = _frame()
    rows = frame_rows(frame, "scans_training/seg_a.parquet", 0)
    expected_points = frame.points.astype(np.float64)
    expected_points[:, :3] -= ORIGIN  # hand-computed: the vehicle frame moved by minus the TOP position
    np.testing.assert_allclose(rows.points, expected_points, atol=1e-5)
    expected_boxes = frame.boxes.copy()
    expected_boxes[:, :3] -= ORIGIN
    boxes = np.column_stack([rows.objects[c] for c in ("box_x", "box_y", "box_z", "box_l", "box_w", "box_h",
                                                        "box_yaw")])
    np.testing.assert_allclose(boxes, expected_boxes, atol=1e-12)
    assert (rows.frame["sensor_x"], rows.frame["sensor_y"], rows.frame["sensor_z"]) == tuple(ORIGIN)
    inside = points_in_boxes(rows.points, expected_boxes)
    for k in range(3):
        np.testing.assert_allclose(rows.own[k], to_canonical(rows.points[inside[:, k]], expected_boxes[k]), atol=1e-5)
    assert [len(o) for o in rows.own] == [30, 3, 0]
    # mirrored: Vehicle and Cyclist (no points), never Pedestrian
    assert len(rows.mirrored[0]) > 0 and len(rows.mirrored[1]) == 0
    # detection level: not stated and > 5 points -> 1; not stated and <= 5 -> 2; stated 2 -> 2
    assert rows.objects["difficulty"] == [1, 2, 2]
    assert rows.objects["object_id"] == ["v", "p", "c"]

    frames, objects, _ = tables_from_rows([rows])
    assert objects.column("truncated").null_count == objects.num_rows  # KITTI label fields are null
    assert frames.column("scan_bytes").to_pylist() == [points_digest(rows.points)[0]]


def test_points_store_round_trip(tmp_path):
    frames = [_frame(0), _frame(1)]
    rows = [frame_rows(f, "scans_training/seg_a.parquet", i) for i, f in enumerate(frames)]
    path = tmp_path / "scans_training" / "seg_a.parquet"
    path.parent.mkdir()
    write_points_store(path, "training", "seg_a", [r.frame["frame_id"] for r in rows], [r.points for r in rows])
    assert pq.ParquetFile(path).num_row_groups == 2  # one per frame: a read decodes only its own
    from btc_prep.provenance import ScanRecord

    store = PointsStore(tmp_path, tmp_path / "frames_training.parquet", "v2root")
    records = [ScanRecord(r.frame["frame_id"], r.frame["scan_path"], r.frame["scan_bytes"], r.frame["scan_sha256"],
                          r.frame["scan_row"]) for r in rows]
    store.check(records)
    for rec, r in zip(records, rows):
        np.testing.assert_array_equal(store.read(rec), r.points)
    wrong = ScanRecord(records[0].frame_id, records[0].path, records[0].scan_bytes, "0" * 64, 0)
    with pytest.raises(InputError, match="another build-gtdb run"):
        store.check([wrong])
    with pytest.raises(InputError, match="differs in content"):
        store.read(wrong)


def test_waymo_config_refuses_fov_only(tmp_path):
    data = {"data": {"dataset": "waymo", "classes": ["Vehicle"], "fov_only": True},
            "model": {"rpn": {"anchors": [{"name": "Vehicle", "size": [4.7, 2.1, 1.7], "bottom_height": -2.2,
                                           "matched_threshold": 0.55, "unmatched_threshold": 0.4}]}}}
    with pytest.raises(ConfigError, match="data.fov_only: must be false for waymo"):
        config_from_dict(data)
    path = tmp_path / "bad.toml"
    text = (Path(__file__).resolve().parents[1] / "btc_model/configs/waymo_vehicle.toml").read_text()
    path.write_text(text.replace("fov_only = false", "fov_only = true"))
    with pytest.raises(InputError, match="data.fov_only: must be false") as err:
        load_config(path)
    assert Path(err.value.path) == path
    config = load_config("waymo_vehicle")
    assert config.data.grid_size == (1504, 1504, 40) and config.data.classes == ("Vehicle",)


# ------------------------------------------------------------------------------------------ synthetic root
@pytest.fixture(scope="module")
def v2_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("waymo") / "v2"
    write_waymo_root(root, WaymoSynthConfig(seed=3, training_segments=2, validation_segments=1, frames=2))
    return root


def _rows(table):
    return table.replace_schema_metadata(None).to_pylist()


def test_sharded_build_equals_unsharded(v2_root, tmp_path):
    whole, sharded = tmp_path / "whole", tmp_path / "sharded"
    build_waymo_gtdb(v2_root, "training", whole)
    for k in (1, 2):
        build_waymo_gtdb(v2_root, "training", sharded, shard=Shard(k, 2))
    a, b = open_split(whole, "training"), open_split(sharded, "training")
    assert a.dataset == b.dataset == "waymo" and len(set(a.frames.column("segment").to_pylist())) == 2
    assert _rows(b.objects) == _rows(a.objects)
    drop = ["scan_path"]  # the shards' stores are in scans_training.shard-K-of-2/
    assert _rows(b.frames.drop_columns(drop)) == _rows(a.frames.drop_columns(drop))
    for g in (a, b):
        source = scan_source(g, None)
        records = source.records(g)
        source.verify_all(records)
        assert [source.read(r).shape[0] for r in records] == g.frames.column("num_points").to_pylist()
    with pytest.raises(InputError, match="Waymo gtdb reads its scans from its own folder"):
        scan_source(a, v2_root)
    assert table_metadata(sharded / "frames_training.shard-2-of-2.parquet")["shard"] == "2/2"

    (sharded / "objects_training.shard-2-of-2.parquet").unlink()
    with pytest.raises(InputError, match="missing: shard 2 of 2") as err:
        open_split(sharded, "training")
    assert Path(err.value.path) == sharded / "objects_training.shard-2-of-2.parquet"


def test_shards_from_other_settings_are_refused(v2_root, tmp_path):
    from btc_prep.waymo.reader import ReaderConfig

    build_waymo_gtdb(v2_root, "training", tmp_path, shard=Shard(1, 2))
    build_waymo_gtdb(v2_root, "training", tmp_path, shard=Shard(2, 2), reader=ReaderConfig(second_return=False))
    with pytest.raises(InputError, match="other settings.*reader"):
        open_split(tmp_path, "training")


@pytest.mark.slow
def test_pipeline_end_to_end(v2_root, tmp_path, torch_one_thread):
    from btc_model.data.dataset import DataSources
    from btc_model.evaluation.waymo import evaluate_waymo, load_waymo
    from btc_model.infer import waymo_detections
    from btc_model.train import train
    from btc_prep.labels import bake_labels, read_labels
    from btc_prep.spherical import SphericalGrid
    from cli.eval import main as eval_main
    from cli.prep import main as prep

    gtdb, shapes, labels = tmp_path / "gtdb", tmp_path / "shapes", tmp_path / "labels"
    runner = CliRunner()
    for split in ("training", "validation"):
        result = runner.invoke(prep, ["build-gtdb", "--dataset", "waymo", "--data-root", str(v2_root), "--split",
                                      split, "--out", str(gtdb)])
        assert result.exit_code == 0, result.output
    result = runner.invoke(prep, ["assemble-shapes", "--gtdb", str(gtdb), "--out", str(shapes), "--quiet"])
    assert result.exit_code == 0, result.output
    assert {p.name for p in shapes.glob("*.parquet")} == {"shapes_training.parquet", "shapes_validation.parquet"}
    result = runner.invoke(prep, ["bake-labels", "--gtdb", str(gtdb), "--shapes", str(shapes), "--split",
                                  "validation", "--out", str(labels), "--grid", "waymo", "--quiet"])
    assert result.exit_code == 0, result.output
    baked = read_labels(labels / "labels_validation.parquet")
    assert baked.num_rows == 2 and sum(baked.column("num_positive").to_pylist()) > 0
    # a KITTI data root for a Waymo gtdb is refused, naming it
    with pytest.raises(InputError, match="own folder"):
        bake_labels(v2_root, gtdb, "validation", tmp_path / "labels2", grid=SphericalGrid.waymo())

    config = config_from_dict(tiny_config_tables(
        {"data": {"dataset": "waymo", "classes": ["Vehicle"], "fov_only": False,
                  "point_cloud_range": [-25.6, -25.6, -4.2, 25.6, 25.6, 1.8], "voxel_size": [0.16, 0.16, 0.15]},
         "optim": {"epochs": 1, "batch_size": 1}},
        # Omega on the coarse Waymo grid: the paper's grid costs 8x the voxels and checks nothing more here (the
        # baked labels above use it).
        **{"data.augment.gt_sample_counts": [["Vehicle", 2]], "model.occupancy.grid": "waymo_coarse",
           "model.rpn.anchors": [{"name": "Vehicle", "size": [4.7, 2.1, 1.7], "bottom_height": -2.2,
                                  "matched_threshold": 0.55, "unmatched_threshold": 0.4}]}))
    run = train(config, DataSources(None, gtdb, "training", shapes), tmp_path / "run", max_steps=2, progress=False)
    assert run.state.step == 2 and math.isfinite(run.last_losses["total"])

    out = tmp_path / "detections_validation.parquet"
    table = waymo_detections(run.checkpoint, gtdb, "validation", out=out)
    meta = table_metadata(out)
    assert meta["schema"] == "btcdet.detections/1" and len(meta["frame_ids"]) == 2
    assert table.column_names == ["frame_id", "class", "score", "x", "y", "z", "l", "w", "h", "yaw"]
    inputs = load_waymo(gtdb, "validation", out)
    report = evaluate_waymo(inputs.gt, inputs.pred, classes=("Vehicle",))
    values = [(c.ap, c.aph) for (cls, _, level), c in report.curves.items() if cls == "Vehicle" and level in (1, 2)]
    assert values and all(0.0 <= ap <= 1.0 and 0.0 <= aph <= ap + 1e-9 for ap, aph in values)

    # btc-eval --dataset waymo --checkpoint: the same table and the same numbers in one command
    result = runner.invoke(eval_main, ["--dataset", "waymo", "--checkpoint", str(run.checkpoint), "--gtdb", str(gtdb),
                                       "--classes", "Vehicle", "--out-dir", str(tmp_path / "eval"),
                                       "--out-json", str(tmp_path / "eval.json")])
    assert result.exit_code == 0, result.output
    assert (tmp_path / "eval" / "detections_validation.parquet").read_bytes() == out.read_bytes()
    assert json.loads((tmp_path / "eval.json").read_text()) == report.to_json_dict()
    assert report.format() in result.output


def test_copied_gtdb_keeps_its_scans(v2_root, tmp_path):
    """The points store travels with the gtdb folder: a moved gtdb still reads its scans."""
    build_waymo_gtdb(v2_root, "validation", tmp_path / "a")
    shutil.copytree(tmp_path / "a", tmp_path / "b")
    g = open_split(tmp_path / "b", "validation")
    source = scan_source(g, tmp_path / "b")
    assert all(len(source.read(r)) > 0 for r in source.records(g))


@pytest.mark.parametrize("args, code, says", [
    (["--shard", "3/2"], 1, "error: shard: shard 3/2: need 1 <= K <= N"),
    (["--shard", "0/4"], 1, "error: shard: shard 0/4: need 1 <= K <= N"),
    (["--shard", "two"], 1, "error: shard: 'two' is not K/N"),
    (["--every", "0"], 2, "--every"),
    (["--lasers", "TOP,ROOF"], 2, "unknown lidar 'ROOF'"),
])
def test_bad_waymo_build_options(v2_root, tmp_path, args, code, says):
    """A bad --shard / --every / --lasers value: one line naming it, and nothing written."""
    from cli.prep import main as prep

    out = tmp_path / "gtdb"
    result = CliRunner().invoke(prep, ["build-gtdb", "--dataset", "waymo", "--data-root", str(v2_root), "--split",
                                       "training", "--out", str(out), *args])
    assert result.exit_code == code, result.output
    assert says in result.output and "Traceback" not in result.output
    assert not out.exists()


def test_waymo_only_options_are_refused_for_kitti(tmp_path):
    from cli.prep import main as prep

    out = tmp_path / "gtdb"
    result = CliRunner().invoke(prep, ["build-gtdb", "--data-root", str(tmp_path), "--out", str(out),
                                       "--shard", "1/2"])
    assert result.exit_code == 2 and "--shard apply to" in result.output
    assert not out.exists()
