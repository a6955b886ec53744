"""`python -m cli.demo --dataset waymo`: the end-to-end Waymo job at its smallest size, through the CLI."""

from __future__ import annotations

import re

import pytest
from click.testing import CliRunner

from btc_prep.parquet_io import table_metadata
from cli.demo import main as demo


@pytest.mark.slow
def test_waymo_demo_prints_the_waymo_table(tmp_path, torch_one_thread):
    out = tmp_path / "demo"
    result = CliRunner().invoke(demo, ["--dataset", "waymo", "--out", str(out), "--segments", "1,1", "--frames", "1",
                                       "--epochs", "1"])
    assert result.exit_code == 0, result.output
    text = result.output
    assert "Waymo 3D detection (official metric), AP / APH in %; IoU Vehicle 0.7" in text
    assert re.search(r"^class\s+level\s+GT\s+AP\s+APH \|\s+0-30m AP\s+APH", text, re.MULTILINE)
    rows = re.findall(r"^Vehicle\s+(LEVEL_[12])\s+(\d+)\s+(\d+\.\d\d)\s+(\d+\.\d\d) \|", text, re.MULTILINE)
    assert [r[0] for r in rows] == ["LEVEL_1", "LEVEL_2"]
    assert int(rows[1][1]) > 0 and all(0.0 <= float(aph) <= float(ap) <= 100.0 for _, _, ap, aph in rows)
    assert re.search(r"^stage times: synth \d+ s, build-gtdb training \d+ s, build-gtdb validation \d+ s, "
                     r"assemble-shapes \d+ s, bake-labels \d+ s, train and evaluate \d+ s, figures \d+ s$", text,
                     re.MULTILINE)
    # the detections btc-eval --dataset waymo scored: the one validation frame, in the vehicle frame
    meta = table_metadata(out / "detections_validation.parquet")
    assert len(meta["frame_ids"]) == 1 and meta["split"] == "validation" and (out / "run" / "latest.pt").is_file()
    figures = sorted((out / "figures").glob("*_bev.png"))
    assert len(figures) == 1 and "1 figures (btc-viz)" in text


@pytest.mark.parametrize("args,message", [
    (["--segments", "2,1"], "--segments is for --dataset waymo"),
    (["--dataset", "waymo", "--segments", "2"], "expected TRAIN,VAL segment counts"),
    (["--dataset", "waymo", "--segments", "0,1"], "both counts must be >= 1"),
    (["--frames", "3"], "smaller than the minimum 4"),
])
def test_bad_demo_options_are_usage_errors(tmp_path, args, message):
    result = CliRunner().invoke(demo, ["--out", str(tmp_path / "demo"), *args])
    assert result.exit_code == 2 and message in result.output, result.output
    assert not (tmp_path / "demo").exists()
