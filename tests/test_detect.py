"""btc-detect: on the real sample's val frames with their labels hidden it gives exactly btc-eval
--checkpoint's predictions; the submission follows the benchmark's format; the Parquet table holds the same
detections; bad input ends as one error line naming the file with --out untouched."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from btc_model.config import load_config
from btc_model.detect import DETECTIONS_SCHEMA
from btc_model.detector import BtcDet
from btc_model.train import TrainState, build_optimizer, save_checkpoint
from btc_prep.kitti import read_image_set, read_label
from btc_prep.parquet_io import read_table
from cli.detect import main as detect_cli
from cli.eval import main as eval_cli
from conftest import synth_sources

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def _untrained_checkpoint(path: Path, score_threshold: float | None = None) -> Path:
    config = load_config(REPO / "btc_model" / "configs" / "synth_tiny.toml")
    if score_threshold is not None:
        roi = dataclasses.replace(config.model.roi, score_threshold=score_threshold)
        config = dataclasses.replace(config, model=dataclasses.replace(config.model, roi=roi))
    torch.manual_seed(0)
    model = BtcDet(config)
    optimizer, scheduler = build_optimizer(model, config, 1)
    save_checkpoint(path, model, optimizer, scheduler, TrainState(), config)
    return path


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    """An untrained synth_tiny model: its random weights still give boxes (score 0.5) to compare."""
    return _untrained_checkpoint(tmp_path_factory.mktemp("ckpt") / "latest.pt")


@pytest.fixture(scope="module")
def hidden(kitti_root, tmp_path_factory) -> Path:
    """The val frames in a test layout, ROOT/ImageSets/test.txt and ROOT/testing/..., without label_2."""
    root = tmp_path_factory.mktemp("hidden")
    ids = read_image_set(kitti_root / "ImageSets" / "val.txt")
    (root / "ImageSets").mkdir()
    (root / "ImageSets" / "test.txt").write_text("".join(f"{i}\n" for i in ids))
    for sub, ext in (("velodyne", "bin"), ("calib", "txt"), ("image_2", "png")):
        (root / "testing" / sub).mkdir(parents=True)
        for i in ids:
            shutil.copy(kitti_root / "training" / sub / f"{i}.{ext}", root / "testing" / sub)
    return root


def _snapshot(path: Path) -> dict:
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(path.rglob("*"))}


def test_same_predictions_as_btc_eval(checkpoint, hidden, kitti_root, sample_gtdb, tmp_path):
    ref = tmp_path / "eval_pred"
    res = CliRunner().invoke(eval_cli, ["--checkpoint", str(checkpoint), "--data-root", str(kitti_root),
                                        "--gtdb", str(sample_gtdb), "--split", "val", "--classes", "Car",
                                        "--out-dir", str(ref)])
    assert res.exit_code == 0, res.output
    out, table = tmp_path / "submission", tmp_path / "detections.parquet"
    res = CliRunner().invoke(detect_cli, ["--checkpoint", str(checkpoint), "--data-root", str(hidden),
                                          "--split", "test", "--out", str(out), "--parquet", str(table),
                                          "--batch-size", "2"])
    assert res.exit_code == 0, res.output + res.stderr
    ids = read_image_set(hidden / "ImageSets" / "test.txt")
    # Every frame has its file and nothing else is there (no lock, no staging folder left behind).
    assert sorted(p.name for p in out.iterdir()) == [f"{i}.txt" for i in ids]
    n_lines = 0
    for i in ids:
        text = (out / f"{i}.txt").read_text()
        assert text == (ref / f"{i}.txt").read_text(), i  # the same boxes, scores and camera fields
        for line in text.splitlines():
            fields = line.split()
            assert len(fields) == 16 and fields[0] == "Car" and fields[1:3] == ["0.00", "0"]
            left, top, right, bottom = map(float, fields[4:8])
            assert 0 <= left <= right <= 1241 and 0 <= top <= bottom <= 374  # clipped to the 1242 x 375 image
            n_lines += 1
        read_label(out / f"{i}.txt", with_score=True)
    assert n_lines > 0
    det = read_table(table, DETECTIONS_SCHEMA)
    assert det.num_rows == n_lines
    first = read_label(out / f"{ids[0]}.txt", with_score=True)
    rows = det.filter(np.array(det.column("frame_id").to_pylist()) == ids[0])
    np.testing.assert_allclose(rows.column("score").to_numpy(), first.score, atol=5e-7)
    np.testing.assert_allclose(np.column_stack([rows.column(c).to_numpy() for c in ("cam_x", "cam_y", "cam_z")]),
                               first.location, atol=5e-3)
    assert {"x", "y", "z", "l", "w", "h", "yaw", "alpha", "bbox_left", "class"} <= set(det.column_names)


def _scan_folder(kitti_root: Path, tmp: Path) -> Path:
    scans = tmp / "scans"
    scans.mkdir()
    shutil.copy(kitti_root / "training" / "velodyne" / "000001.bin", scans / "a.bin")
    # The only point is behind the car: the FOV crop leaves an empty scan, which must still get its file.
    np.array([[-20.0, 0.0, 0.0, 0.5]], "<f4").tofile(scans / "b.bin")
    return scans


def test_scan_folder(checkpoint, kitti_root, tmp_path):
    scans, calib = _scan_folder(kitti_root, tmp_path), kitti_root / "training" / "calib" / "000001.txt"
    out = tmp_path / "out"
    res = CliRunner().invoke(detect_cli, ["--checkpoint", str(checkpoint), "--scans", str(scans), "--calib",
                                          str(calib), "--out", str(out)])
    assert res.exit_code == 0, res.output + res.stderr
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "b.txt"]
    lines = (out / "a.txt").read_text().splitlines()
    assert lines and all(len(line.split()) == 16 for line in lines)


def test_frames_without_detections_get_empty_files(kitti_root, tmp_path):
    # The untrained head scores every box 0.5: a 0.9 threshold leaves every frame without a detection.
    strict = _untrained_checkpoint(tmp_path / "strict.pt", score_threshold=0.9)
    scans, calib = _scan_folder(kitti_root, tmp_path), kitti_root / "training" / "calib" / "000001.txt"
    out, table = tmp_path / "out", tmp_path / "d.parquet"
    res = CliRunner().invoke(detect_cli, ["--checkpoint", str(strict), "--scans", str(scans), "--calib",
                                          str(calib), "--out", str(out), "--parquet", str(table)])
    assert res.exit_code == 0, res.output + res.stderr
    assert {p.name: p.read_bytes() for p in out.iterdir()} == {"a.txt": b"", "b.txt": b""}
    det = read_table(table, DETECTIONS_SCHEMA)
    assert det.num_rows == 0 and json.loads(det.schema.metadata[b"btcdet"])["frame_ids"] == ["a", "b"]


def _bad_root(hidden: Path, tmp: Path) -> Path:
    root = tmp / "root"
    shutil.copytree(hidden, root)
    return root


def _missing_calib(hidden, kitti_root, tmp):
    root = _bad_root(hidden, tmp)
    (root / "testing" / "calib" / "000004.txt").unlink()
    return ["--data-root", str(root)], root / "testing" / "calib" / "000004.txt"


def _truncated_scan(hidden, kitti_root, tmp):
    root = _bad_root(hidden, tmp)
    scan = root / "testing" / "velodyne" / "000005.bin"  # not the first frame: detection is under way
    scan.write_bytes(scan.read_bytes()[:-3])
    return ["--data-root", str(root)], scan


def _empty_scan_folder(hidden, kitti_root, tmp):
    scans = tmp / "scans"
    scans.mkdir()
    (scans / "notes.txt").write_text("no scans here\n")
    return ["--scans", str(scans), "--calib", str(kitti_root / "training" / "calib" / "000001.txt")], scans


@pytest.mark.parametrize("case", [_missing_calib, _truncated_scan, _empty_scan_folder])
def test_bad_input(case, checkpoint, hidden, kitti_root, tmp_path):
    args, names = case(hidden, kitti_root, tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "000001.txt").write_text("Car 0.00 0 0.00 1 2 3 4 1.5 1.6 3.9 1 1.7 20 0 0.5\n")  # an earlier run
    before = _snapshot(out)
    res = CliRunner().invoke(detect_cli, ["--checkpoint", str(checkpoint), *args, "--out", str(out)])
    assert res.exit_code == 1, res.output
    assert isinstance(res.exception, SystemExit)
    assert "Traceback" not in res.output + res.stderr
    errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and errors[0] == res.stderr.strip().splitlines()[-1]
    assert str(names) in errors[0], errors[0]
    assert _snapshot(out) == before


def test_usage_errors(checkpoint, hidden, tmp_path):
    res = CliRunner().invoke(detect_cli, ["--checkpoint", str(checkpoint), "--data-root", str(hidden)])
    assert res.exit_code == 2 and "--out" in res.output
    res = CliRunner().invoke(detect_cli, ["--checkpoint", str(checkpoint), "--scans", str(hidden), "--out",
                                          str(tmp_path / "o")])
    assert res.exit_code == 2 and "--calib" in res.output
    assert not (tmp_path / "o").exists()


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    """Three synthetic frames in a KITTI layout (training/, ImageSets/train.txt) with their gtdb in ROOT/gtdb."""
    return synth_sources(tmp_path_factory.mktemp("synth"), frames=3).data_root


def _predictions(out: Path) -> dict[str, str]:
    return {p.name: p.read_text() for p in sorted(out.iterdir())}


def test_worker_processes_give_the_same_predictions(checkpoint, synth_root, tmp_path):
    runs = {}
    for workers in ("0", "2"):
        out = tmp_path / f"eval_{workers}"
        res = CliRunner().invoke(eval_cli, ["--checkpoint", str(checkpoint), "--data-root", str(synth_root),
                                            "--gtdb", str(synth_root / "gtdb"), "--split", "train", "--classes",
                                            "Car", "--out-dir", str(out), "--workers", workers])
        assert res.exit_code == 0, res.output
        runs[f"btc-eval --workers {workers}"] = _predictions(out)
        out = tmp_path / f"detect_{workers}"
        res = CliRunner().invoke(detect_cli, ["--checkpoint", str(checkpoint), "--data-root", str(synth_root),
                                              "--subset", "training", "--split", "train", "--out", str(out),
                                              "--workers", workers])
        assert res.exit_code == 0, res.output + res.stderr
        runs[f"btc-detect --workers {workers}"] = _predictions(out)
    reference = runs["btc-eval --workers 0"]
    assert sorted(reference) == ["000000.txt", "000001.txt", "000002.txt"]
    assert any(reference.values())  # boxes to compare, not only empty files
    for name, predictions in runs.items():
        assert predictions == reference, name


def test_an_error_in_a_worker_is_the_same_one_line(checkpoint, synth_root, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(synth_root, root)
    scan = root / "training" / "velodyne" / "000001.bin"  # a worker's frame, not the first batch's
    scan.write_bytes(scan.read_bytes()[:-3])
    lines = []
    for workers in ("0", "2"):
        res = CliRunner().invoke(detect_cli, ["--checkpoint", str(checkpoint), "--data-root", str(root), "--subset",
                                              "training", "--split", "train", "--out", str(tmp_path / "out"),
                                              "--workers", workers])
        assert res.exit_code == 1 and isinstance(res.exception, SystemExit), res.output
        assert "Traceback" not in res.output + res.stderr
        errors = [line for line in res.stderr.splitlines() if line.startswith("error:")]
        assert len(errors) == 1 and str(scan) in errors[0], res.stderr
        lines.append(errors[0])
    assert lines[0] == lines[1]
    assert not (tmp_path / "out").exists()


def test_eval_refuses_a_class_the_model_does_not_have_before_any_work(checkpoint, kitti_root, sample_gtdb, tmp_path,
                                                                       monkeypatch):
    """btc-eval --checkpoint --classes Pedestrian on a Car model: one line naming the class and the model's
    classes, before inference runs or any file is written."""
    from btc_model import infer

    def no_inference(*args, **kwargs):
        raise AssertionError("inference ran before the classes were checked")

    monkeypatch.setattr(infer, "run_inference", no_inference)
    out = tmp_path / "pred"
    res = CliRunner().invoke(eval_cli, ["--checkpoint", str(checkpoint), "--data-root", str(kitti_root),
                                        "--gtdb", str(sample_gtdb), "--split", "val", "--classes", "Car,Pedestrian",
                                        "--out-dir", str(out), "--out-json", str(tmp_path / "eval.json")])
    assert res.exit_code == 1, res.output
    assert res.stderr.strip().splitlines() == [
        f"error: {checkpoint}: the model detects no Pedestrian; its classes: Car"], res.stderr
    assert not out.exists() and not (tmp_path / "eval.json").exists()
