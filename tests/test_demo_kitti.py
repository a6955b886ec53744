"""`python -m cli.demo` (the KITTI job): every stage at its smallest size through the CLI, its AP table, stage
times and figures. (tests/test_install.py runs the console scripts from a plain install.)"""

from __future__ import annotations

import re

import pytest
from click.testing import CliRunner

from cli.demo import main as demo

pytestmark = pytest.mark.slow


def test_kitti_demo_prints_the_kitti_table(tmp_path, torch_one_thread):
    out = tmp_path / "demo"
    result = CliRunner().invoke(demo, ["--out", str(out), "--frames", "4", "--epochs", "1"])
    assert result.exit_code == 0, result.output
    text = result.output
    for tag in ("Car AP@0.70, 0.70, 0.70:", "Car AP_R40@0.70, 0.70, 0.70:"):
        block = text[text.index(tag):].splitlines()[1:5]
        assert [line.split(":")[0] for line in block] == ["bbox AP", "bev  AP", "3d   AP", "aos  AP"], block
    assert re.search(r"^proposal recall \(3D IoU\): recall@0.3 [\d.]+, recall@0.5 [\d.]+, recall@0.7 [\d.]+$", text,
                     re.MULTILINE)
    assert re.search(r"^occupancy t=0.5: precision (n/a|[\d.]+), recall [\d.]+", text, re.MULTILINE)
    assert re.search(r"^stage times: synth \d+ s, build-gtdb train \d+ s, build-gtdb val \d+ s, assemble-shapes \d+ s, "
                     r"bake-labels \d+ s, train and evaluate \d+ s, figures \d+ s$", text, re.MULTILINE)
    # BtcDet_1 beside BtcDet: both rows, their difference, and the verdict against the seed spread
    rows = re.findall(r"^\| (BtcDet|BtcDet_1|BtcDet - BtcDet_1) \| ([-+\d.]+) \| ([-+\d.]+) \| ([-+\d.]+) \|", text,
                      re.MULTILINE)
    assert [r[0] for r in rows] == ["BtcDet", "BtcDet_1", "BtcDet - BtcDet_1"], text
    values = {name: [float(v) for v in vs] for name, *vs in rows}
    assert values["BtcDet - BtcDet_1"] == pytest.approx(
        [a - b for a, b in zip(values["BtcDet"], values["BtcDet_1"])], abs=0.011)
    assert re.search(r"^BtcDet - BtcDet_1: 3D AP R40 [-+][\d.]+: (within|beyond) the seed spread", text, re.MULTILINE)
    assert (out / "BtcDet_1" / "run" / "latest.pt").is_file()
    assert sorted(p.name for p in (out / "BtcDet_1" / "predictions_val").iterdir()) == ["000002.txt", "000003.txt"]
    # 2 val frames: their predictions, a bird's-eye view and an occlusion view each, and the PR curves
    assert sorted(p.name for p in (out / "predictions_val").iterdir()) == ["000002.txt", "000003.txt"]
    assert sorted(p.name for p in (out / "figures").iterdir()) == [
        "000002_bev.png", "000002_occlusion.png", "000003_bev.png", "000003_occlusion.png", "pr_curves.png"]
    assert (out / "run" / "latest.pt").is_file() and (out / "labels" / "labels_train.parquet").is_file()
