"""The cache warm-up that ./run.sh runs after installing compiles every evaluator kernel a real btc-eval needs:
afterwards, a first btc-eval on the real sample compiles (and saves) nothing of btc_model.evaluation. A positive
control shows that the measurement sees compilation: with one kernel's cache entries deleted, the same btc-eval
reports saving that kernel."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_first_eval_after_warmup_compiles_no_evaluator_kernel(kitti_root, tmp_path):
    cache = tmp_path / "cache"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "NUMBA_DEBUG_CACHE": "1"}
    subprocess.run([sys.executable, "-m", "btc_model.evaluation.warmup"], cwd=REPO, env=env, check=True,
                   capture_output=True)
    pred = tmp_path / "pred"
    pred.mkdir()
    ids = (kitti_root / "ImageSets" / "val.txt").read_text().split()
    for fid in ids:
        lines = [ln for ln in (kitti_root / "training" / "label_2" / f"{fid}.txt").read_text().splitlines()
                 if ln.strip() and not ln.startswith("DontCare")]
        (pred / f"{fid}.txt").write_text("".join(f"{ln} 0.5\n" for ln in lines))

    def saved_evaluator_kernels() -> list[str]:
        res = subprocess.run([sys.executable, "-m", "cli.eval", "--gt", str(kitti_root / "training" / "label_2"),
                              "--pred", str(pred), "--ids", str(kitti_root / "ImageSets" / "val.txt"), "--loose"],
                             cwd=REPO, env=env, capture_output=True, text=True, check=True)
        return [ln for ln in (res.stdout + res.stderr).splitlines() if "data saved" in ln and "evaluation" in ln]

    saved = saved_evaluator_kernels()
    assert not saved, saved
    # positive control: the box-overlap kernel's entries gone (as if the warm-up had missed it), the same run
    # compiles it and says so
    entries = sorted(cache.glob("evaluation_*/iou.frame_overlaps-*"))
    assert entries, sorted(p.name for p in cache.rglob("*"))
    for path in entries:
        path.unlink()
    saved = saved_evaluator_kernels()
    assert saved and all("iou.frame_overlaps-" in ln for ln in saved), saved
