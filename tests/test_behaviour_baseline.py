"""Refactors must not change behaviour: a small prep run on the real sample gives the recorded tables, and a
fixed-seed tiny training gives the recorded losses.

The record (tests/data/behaviour_baseline.json) is made with `python tests/test_behaviour_baseline.py --record`.
It holds summaries, not bytes, so that it holds on any x86 CPU and library version: another CPU's SIMD paths
(oneDNN's, ATen's, numpy's, numba's FMA contraction) move float results in their last bits, never more.
- Prep: every column of every table, exactly for strings, and for numbers (list lengths included) their count
  and three sums (plain, absolute, position-weighted) to a relative 1e-5. Last-bit differences move a sum by
  about 1e-7; a changed formula, filter or order moves it by far more. A few values flipped across a cell
  boundary by a last bit would pass; one changed object or point set would not.
- Training: the learning rate of every step to 1e-9, and the losses of the first two steps to 1e-4. Later
  steps are not compared: RoI sampling draws by IoU thresholds, so a last-bit difference at step 2 can pick
  other RoIs at step 3 and move its losses by 10 % (measured with ATEN_CPU_CAPABILITY=default and
  ONEDNN_MAX_CPU_ISA=SSE41, which make this CPU compute like another one).
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
RECORD = Path(__file__).resolve().parent / "data" / "behaviour_baseline.json"
TRAIN_STEPS = 2
SUM_RTOL = 1e-5
LOSS_RTOL, LOSS_ATOL = 1e-4, 1e-6


# The gtdb records its data root's absolute path, so the run reads the sample from a fixed place: the bytes
# then depend on the inputs only, not on where the checkout is.
FIXED_ROOT = Path(tempfile.gettempdir()) / "btcdet-behaviour-record" / "kitti"


def column_summary(column: pa.ChunkedArray | pa.Array) -> dict:
    """Strings by hash; numbers by count and sums; lists as the summary of their lengths and of their values."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks()
    if pa.types.is_list(column.type) or pa.types.is_large_list(column.type):
        return {"lengths": column_summary(pc.list_value_length(column)), "values": column_summary(column.flatten())}
    if pa.types.is_string(column.type):
        return {"sha256": hashlib.sha256("\0".join(column.to_pylist()).encode()).hexdigest()}
    values = np.asarray(column.to_numpy(zero_copy_only=False), dtype=np.float64)
    weights = np.arange(values.size) % 97 + 1.0
    return {"count": int(values.size), "sum": float(values.sum()), "abs": float(np.abs(values).sum()),
            "weighted": float((values * weights).sum())}


def prep_summaries(kitti_root: Path, work: Path) -> dict[str, dict]:
    """build-gtdb (train, val), assemble-shapes (paper heuristic) and bake-labels (val) on the sample: each
    table's row count, metadata keys and column summaries."""
    from btc_prep.gtdb import build_gtdb
    from btc_prep.labels import bake_labels
    from btc_prep.shapes import PaperHeuristic, ShapeConfig, assemble_shapes

    shutil.rmtree(FIXED_ROOT, ignore_errors=True)
    shutil.copytree(kitti_root, FIXED_ROOT)
    kitti_root = FIXED_ROOT
    gtdb, shapes, labels = work / "gtdb", work / "shapes", work / "labels"
    for split in ("train", "val"):
        build_gtdb(kitti_root, split, gtdb)
    assemble_shapes(gtdb, shapes, PaperHeuristic(ShapeConfig()))
    bake_labels(kitti_root, gtdb, "val", labels, shapes_dir=shapes)
    summaries = {}
    for p in sorted(p for d in (gtdb, shapes, labels) for p in d.glob("*.parquet")):
        table = pq.read_table(p)
        summaries[f"{p.parent.name}/{p.name}"] = {
            "rows": table.num_rows, "metadata": sorted(k.decode() for k in (table.schema.metadata or {})),
            "columns": {name: column_summary(table.column(name)) for name in table.column_names}}
    return summaries


def assert_summaries_close(got, want, where: str = "") -> None:
    """Equal structure and exact entries; the sums of a number summary within SUM_RTOL of its absolute sum."""
    if isinstance(want, dict) and "abs" in want:
        assert got["count"] == want["count"], f"{where}: {got['count']} values, recorded {want['count']}"
        scale = max(want["abs"], 1e-300)
        for key, weight in (("sum", 1.0), ("abs", 1.0), ("weighted", 97.0)):
            assert abs(got[key] - want[key]) <= SUM_RTOL * weight * scale, \
                f"{where}: {key} {got[key]!r}, recorded {want[key]!r}"
    elif isinstance(want, dict):
        assert isinstance(got, dict) and sorted(got) == sorted(want), f"{where}: {sorted(got)} != {sorted(want)}"
        for key in want:
            assert_summaries_close(got[key], want[key], f"{where}/{key}" if where else key)
    else:
        assert got == want, f"{where}: {got!r}, recorded {want!r}"


def train_losses(work: Path) -> list[dict[str, float]]:
    """TRAIN_STEPS steps of btc_model/configs/synth_tiny.toml (batch 1) on two synthetic frames, at one thread."""
    from btc_model.config import config_from_dict
    from btc_model.train import train
    from conftest import synth_sources, tiny_config_tables

    sources = synth_sources(work / "synth")
    # synth_tiny as it was recorded: the demo's tuning of it (no global rotation, lr 0.006) leaves the record as it
    # is, and the record keeps covering the paper's rotation.
    config = config_from_dict(tiny_config_tables({"optim": {"batch_size": 1, "epochs": 3, "lr": 0.003}},
                                                 **{"data.augment.rotation_range": [-math.pi / 4, math.pi / 4]}))
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        train(config, sources, work / "run", max_steps=TRAIN_STEPS, progress=False)
    finally:
        torch.set_num_threads(threads)
    records = [json.loads(line) for line in (work / "run" / "log.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if k not in ("seconds", "epoch")} for r in records]


def _recorded() -> dict:
    if not RECORD.is_file():
        pytest.skip(f"no behaviour record at {RECORD}")
    return json.loads(RECORD.read_text())


def test_prep_tables_unchanged(kitti_root, tmp_path):
    assert_summaries_close(prep_summaries(kitti_root, tmp_path), _recorded()["prep"])


@pytest.mark.slow
def test_training_losses_unchanged(tmp_path):
    record = _recorded()["train"]
    losses = train_losses(tmp_path)
    assert [r["step"] for r in losses] == [r["step"] for r in record] == list(range(1, TRAIN_STEPS + 1))
    for got, want in zip(losses, record):
        assert sorted(got) == sorted(want), f"step {want['step']}: logged {sorted(got)}, recorded {sorted(want)}"
        for lr, want_lr in zip(got["lr"], want["lr"], strict=True):
            assert math.isclose(lr, want_lr, rel_tol=1e-9), f"step {want['step']}: lr {lr} != {want_lr}"
        for key in sorted(set(want) - {"lr", "step"}):
            assert math.isclose(got[key], want[key], rel_tol=LOSS_RTOL, abs_tol=LOSS_ATOL), \
                f"step {want['step']}: {key} {got[key]!r}, recorded {want[key]!r}"


def test_the_comparison_catches_a_changed_value():
    """Positive control: the tolerances pass last-bit noise and fail a real change."""
    values = np.random.default_rng(0).normal(size=10_000).astype(np.float32)
    want = column_summary(pa.array(values))
    assert_summaries_close(column_summary(pa.array(np.nextafter(values, np.float32(np.inf)))), want)
    changed = values.copy()
    changed[123] += 0.5
    with pytest.raises(AssertionError, match="sum"):
        assert_summaries_close(column_summary(pa.array(changed)), want)
    with pytest.raises(AssertionError, match="weighted"):
        assert_summaries_close(column_summary(pa.array(np.roll(values, 1))), want)


if __name__ == "__main__" and "--record" in sys.argv:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from conftest import kitti_sample_root

    with tempfile.TemporaryDirectory() as tmp:
        doc = {"prep": prep_summaries(kitti_sample_root(), Path(tmp) / "prep"),
               "train": train_losses(Path(tmp) / "train")}
    RECORD.parent.mkdir(exist_ok=True)
    RECORD.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    print(f"wrote {RECORD}")
