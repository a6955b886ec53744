"""btc-eval on the real KITTI sample (GT as predictions), file parsing and errors, JSON / PNG outputs."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from btc_model.evaluation import evaluate, load_frames
from btc_prep.errors import InputError
from btc_prep.kitti import read_label, write_label
from cli.eval import main

REPO = Path(__file__).resolve().parents[1]
LIMITS = ((40, 0, 0.15), (25, 1, 0.3), (25, 2, 0.5))


def _write_gt_as_predictions(gt_dir: Path, out: Path) -> None:
    out.mkdir()
    for path in sorted(gt_dir.glob("*.txt")):
        labels = read_label(path)
        keep = np.array([i for i, n in enumerate(labels.names) if n != "DontCare"], dtype=np.int64)
        labels = labels.select(keep)
        labels.score = np.ones(len(labels))
        write_label(out / path.name, labels)


def _valid_counts(gt_dir: Path, cls: str) -> list[int]:
    """Objects per difficulty by the devkit rule (height > min, occlusion and truncation <= max)."""
    counts = [0, 0, 0]
    for path in gt_dir.glob("*.txt"):
        for line in path.read_text().splitlines():
            f = line.split()
            if not f or f[0] != cls:
                continue
            height = float(f[7]) - float(f[5])
            for d, (h, occ, tr) in enumerate(LIMITS):
                counts[d] += height > h and int(f[2]) <= occ and float(f[1]) <= tr
    return counts


def _expected_perfect(n: int) -> tuple[float, float]:
    """(R11, R40) of a perfect detector with equal scores: n thresholds of precision 1 (at most 41)."""
    if n == 0:
        return 0.0, 0.0
    m = min(n, 41)
    return 100 * math.ceil(m / 4) / 11, 100 * (m - 1) / 40


@pytest.fixture()
def sample(kitti_root, tmp_path):
    gt_dir = kitti_root / "training" / "label_2"
    pred_dir = tmp_path / "pred"
    _write_gt_as_predictions(gt_dir, pred_dir)
    return gt_dir, pred_dir, tmp_path


def test_cli_gt_as_predictions_on_real_sample(sample):
    gt_dir, pred_dir, tmp = sample
    out_json, out_png = tmp / "eval.json", tmp / "pr.png"
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir), "--out-json", str(out_json),
                                    "--pr-png", str(out_png), "--loose"])
    assert res.exit_code == 0, res.output
    assert "Car AP@0.70, 0.70, 0.70:" in res.output and "Car AP_R40@0.70, 0.50, 0.50:" in res.output
    assert "Pedestrian AP@0.50, 0.25, 0.25:" in res.output and "aos  AP:" in res.output
    doc = json.loads(out_json.read_text())
    assert doc["n_frames"] == 13 and doc["missing_predictions"] == [] and doc["compute_aos"] is True
    for cls in ("Car", "Pedestrian", "Cyclist"):
        counts = _valid_counts(gt_dir, cls)
        assert list(doc["classes"][cls]["n_valid_gt"].values()) == counts
        for s in ("strict", "loose"):
            for kind in ("bbox", "bev", "3d", "aos"):
                for d, diff in enumerate(("easy", "moderate", "hard")):
                    entry = doc["classes"][cls]["overlap_sets"][s]["results"][kind][diff]
                    r11, r40 = _expected_perfect(counts[d])
                    assert entry["ap_r11"] == pytest.approx(r11, abs=1e-9), (cls, s, kind, diff)
                    assert entry["ap_r40"] == pytest.approx(r40, abs=1e-9), (cls, s, kind, diff)
                    assert len(entry["precision"]) == 41
    # the table prints the same numbers (4 decimals)
    r11, r40 = _expected_perfect(_valid_counts(gt_dir, "Car")[1])
    assert f"{r11:.4f}" in res.output and f"{r40:.4f}" in res.output
    assert doc["summary"]["Car_3d/moderate_R40"] == pytest.approx(r40)
    assert out_png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_perfect_with_enough_objects_gives_100(sample):
    """The 13 frames repeated until every class has >= 41 valid objects per difficulty: all 100."""
    gt_dir, pred_dir, tmp = sample
    frames = load_frames(gt_dir, pred_dir)
    min_count = min(min(_valid_counts(gt_dir, c)) for c in ("Car", "Pedestrian", "Cyclist"))
    reps = math.ceil(41 / min_count)
    r = evaluate(frames.gt * reps, frames.pred * reps)
    assert r.n_gt.min() >= 41
    assert np.all(r.ap_r11 == 100.0) and np.all(r.ap_r40 == 100.0)


def _snapshot(root: Path) -> dict:
    return {p.relative_to(root): p.read_bytes() if p.is_file() else None for p in sorted(root.rglob("*"))}


def _assert_input_error(res, path) -> str:
    """Exit 1, no traceback, nothing on stdout, and the last stderr line names `path`; returns that line."""
    assert res.exit_code == 1, res.output
    assert isinstance(res.exception, SystemExit) and "Traceback" not in res.output
    assert res.stdout == ""
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {path}: "), last
    return last


def test_missing_prediction_file_is_an_error_naming_the_ids(sample):
    gt_dir, pred_dir, tmp = sample
    gone = sorted(p.stem for p in pred_dir.glob("*.txt"))[3:5]
    for fid in gone:
        (pred_dir / f"{fid}.txt").unlink()
    before = _snapshot(tmp)
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir), "--out-json", str(tmp / "e.json")])
    last = _assert_input_error(res, pred_dir)
    assert f"no prediction file for 2 of 13 frames: {gone[0]}, {gone[1]} (--allow-missing" in last
    assert _snapshot(tmp) == before
    with pytest.raises(InputError, match="no prediction file for 2 of 13 frames"):
        load_frames(gt_dir, pred_dir)


def test_allow_missing_counts_a_missing_file_as_empty_and_warns(sample):
    gt_dir, pred_dir, tmp = sample
    car_frame = max(sorted(gt_dir.glob("*.txt")), key=lambda p: read_label(p).names.count("Car")).stem
    (pred_dir / f"{car_frame}.txt").unlink()
    out_json = tmp / "e.json"
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir), "--out-json", str(out_json),
                                    "--allow-missing"])
    assert res.exit_code == 0, res.output
    assert res.stderr == (f"warning: {pred_dir}: no prediction file for 1 of 13 frames: {car_frame} "
                          "(evaluated as frames without detections)\n")
    assert f"missing prediction files (counted as no detections): 1 [{car_frame}]" in res.stdout
    doc = json.loads(out_json.read_text())
    assert doc["missing_predictions"] == [car_frame] and doc["n_missing_predictions"] == 1
    full = load_frames(gt_dir, pred_dir, allow_missing=True)
    assert full.missing_predictions == (car_frame,) and len(full.pred[full.ids.index(car_frame)]) == 0
    # that frame's cars are false negatives now: the hard Car curve stops below recall 1
    hard = doc["classes"]["Car"]["overlap_sets"]["strict"]["results"]["bbox"]["hard"]
    assert 0 < max(hard["recall"]) < 1 and hard["n_thresholds"] < _valid_counts(gt_dir, "Car")[2]


def test_long_missing_lists_show_20_ids_and_a_count(tmp_path):
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    line = "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57"
    ids = [f"{i:06d}" for i in range(30)]
    for fid in ids:
        (gt_dir / f"{fid}.txt").write_text(line + "\n")
    (pred_dir / f"{ids[0]}.txt").write_text(line + " 0.9\n")
    listed = ", ".join(ids[1:21]) + ", ... 9 more"
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir)])
    assert f"no prediction file for 29 of 30 frames: {listed} (" in _assert_input_error(res, pred_dir)
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir), "--allow-missing"])
    assert res.exit_code == 0 and f"29 of 30 frames: {listed} (evaluated" in res.stderr
    assert f"missing prediction files (counted as no detections): 29 [{listed}]" in res.stdout


@pytest.mark.parametrize("flags", [[], ["--allow-missing"]])
@pytest.mark.parametrize("content", ["empty", "other ids", "gt dir"])
def test_no_prediction_file_at_all_is_an_error_whatever_the_flags(sample, flags, content):
    gt_dir, pred_dir, tmp = sample
    if content == "gt dir":
        pred_dir = tmp / "gt_copy"
        pred_dir.mkdir()
    for path in sorted(pred_dir.glob("*.txt")):
        if content == "empty":
            path.unlink()
        else:
            path.rename(path.with_name(f"pred_{path.name}"))
    before = _snapshot(tmp)
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir), "--out-json", str(tmp / "e.json"),
                                    *flags])
    n_txt = 0 if content != "other ids" else 13
    assert (f"no prediction file for any of the 13 frames (looked for 000000.txt, ...); the directory holds "
            f"{n_txt} *.txt files") in _assert_input_error(res, pred_dir)
    assert _snapshot(tmp) == before


@pytest.mark.parametrize("option", ["--out-json", "--pr-png"])
@pytest.mark.parametrize("where", ["parent is a file", "ancestor is a file", "dangling symlink parent"])
def test_unwritable_output_path_fails_before_evaluating(sample, option, where):
    gt_dir, pred_dir, tmp = sample
    blocker = tmp / "blocker"
    if where == "dangling symlink parent":
        blocker.symlink_to(tmp / "nowhere")
    else:
        blocker.write_text("a file\n")
    target = blocker / "out" if where == "parent is a file" else blocker / "a" / "b" / "out"
    before = _snapshot(tmp)
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir), option, str(target)])
    last = _assert_input_error(res, target)
    assert f"cannot be created: {blocker} is not a directory" in last
    assert _snapshot(tmp) == before


def test_output_path_that_is_a_directory_is_refused(sample):
    from btc_prep.runtime import check_writable_dir, check_writable_file

    gt_dir, pred_dir, tmp = sample
    (tmp / "dir.json").mkdir()
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir), "--out-json", str(tmp / "dir.json")])
    assert res.exit_code == 2 and res.stdout == "" and str(tmp / "dir.json") in res.stderr  # click's own check
    with pytest.raises(InputError, match="is a directory; a file path is needed"):
        check_writable_file(tmp / "dir.json")
    (tmp / "file").write_text("")
    with pytest.raises(InputError, match="exists and is not a directory"):
        check_writable_dir(tmp / "file")
    assert check_writable_file(tmp / "new" / "deeper" / "x.json") == tmp / "new" / "deeper" / "x.json"
    assert check_writable_dir(tmp / "new" / "deeper") == tmp / "new" / "deeper"
    assert check_writable_file(pred_dir / "000000.txt") and check_writable_dir(pred_dir)
    assert not (tmp / "new").exists()


def test_repeated_spaces_and_blank_lines_are_tolerated(sample):
    gt_dir, pred_dir, tmp = sample
    base = load_frames(gt_dir, pred_dir)
    for path in pred_dir.glob("*.txt"):
        text = path.read_text()
        path.write_text("\n" + text.replace(" ", "   ").replace("\n", "  \n") + "\n\n")
    spaced = load_frames(gt_dir, pred_dir)
    a, b = evaluate(base.gt, base.pred), evaluate(spaced.gt, spaced.pred)
    np.testing.assert_array_equal(a.ap_r40, b.ap_r40)


def test_wrong_field_count_names_file_and_line(sample):
    gt_dir, pred_dir, tmp = sample
    victim = sorted(pred_dir.glob("*.txt"))[2]
    lines = victim.read_text().splitlines()
    lines[1] = " ".join(lines[1].split()[:15])  # a ground-truth line (no score) among predictions
    victim.write_text("\n".join(lines) + "\n")
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir)])
    assert res.exit_code == 1
    assert f"{victim}:2: 15 fields, expected 16" in res.output
    with pytest.raises(InputError, match=":2: 15 fields"):
        load_frames(gt_dir, pred_dir)


def test_ground_truth_with_scores_is_rejected(tmp_path):
    gt_dir, pred_dir = tmp_path / "gt", tmp_path / "pred"
    gt_dir.mkdir()
    pred_dir.mkdir()
    line = "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57"
    (gt_dir / "000000.txt").write_text(line + " 0.9\n")
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir)])
    assert res.exit_code == 1 and f"{gt_dir / '000000.txt'}:1: 16 fields, expected 15" in res.output


def test_ids_file_and_usage_errors(sample):
    gt_dir, pred_dir, tmp = sample
    ids = tmp / "ids.txt"
    ids.write_text("000000\n000001\n")
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir), "--ids", str(ids),
                                    "--classes", "Car"])
    assert res.exit_code == 0 and res.output.startswith("frames: 2\n") and "Pedestrian" not in res.output
    ids.write_text("000000\n999999\n")
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir), "--ids", str(ids)])
    assert res.exit_code == 1 and "999999.txt: label file not found" in res.output
    res = CliRunner().invoke(main, ["--gt", str(gt_dir), "--pred", str(pred_dir), "--classes", "Car,Van"])
    assert res.exit_code == 2 and "Van" in res.output
    res = CliRunner().invoke(main, ["--gt", str(tmp / "nope"), "--pred", str(pred_dir)])
    assert res.exit_code == 1 and "ground-truth label directory not found" in res.output


def test_console_script_exit_codes_and_no_torch(sample):
    gt_dir, pred_dir, tmp = sample
    code = ("import sys; import btc_model.evaluation, btc_model.evaluation.pr_plot, cli.eval; "
            "sys.exit(1 if 'torch' in sys.modules else 0)")
    assert subprocess.run([sys.executable, "-c", code], cwd=REPO).returncode == 0
    ok = subprocess.run([sys.executable, "-m", "cli.eval", "--gt", str(gt_dir), "--pred", str(pred_dir)],
                        cwd=REPO, capture_output=True, text=True)
    assert ok.returncode == 0 and "Cyclist AP_R40@0.50, 0.50, 0.50:" in ok.stdout
    bad = subprocess.run([sys.executable, "-m", "cli.eval", "--gt", str(gt_dir)], cwd=REPO,
                         capture_output=True, text=True)
    assert bad.returncode == 2


def test_extra_metric_groups_reach_table_and_json(sample, tmp_path):
    from btc_model.evaluation import format_table, to_json_dict

    gt_dir, pred_dir, _ = sample
    frames = load_frames(gt_dir, pred_dir)
    base = evaluate(frames.gt, frames.pred)
    result = base.with_extra("occupancy", {"precision": 0.75, "recall": 0.5, "f1": 0.6})
    assert base.extra == {} and result.extra == {"occupancy": {"precision": 0.75, "recall": 0.5, "f1": 0.6}}
    assert "occupancy: precision 0.7500, recall 0.5000, f1 0.6000\n" in format_table(result)
    assert to_json_dict(result)["extra"] == {"occupancy": {"precision": 0.75, "recall": 0.5, "f1": 0.6}}
    undefined = result.with_extra("x", {"precision": float("nan")})  # 0 / 0: nothing predicted
    assert to_json_dict(undefined)["extra"]["x"] == {"precision": None}
    assert "x: precision n/a\n" in format_table(undefined) and "nan" not in format_table(undefined)
    with pytest.raises(ValueError, match="already present"):
        result.with_extra("occupancy", {"f1": 0.1})
