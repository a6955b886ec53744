"""Refactors must not change behaviour: a small prep run on the real sample gives the recorded Parquet bytes,
and a fixed-seed tiny training gives the recorded losses, step by step.

The record (tests/data/behaviour_baseline.json) was made with `python tests/test_behaviour_baseline.py
--record` before a refactor. Bytes and float sums depend on the CPU's BLAS / SIMD paths and on library
versions, so the comparison runs where those equal the recorded ones and is skipped, with the reason,
elsewhere.
"""

from __future__ import annotations

import hashlib
import json
import platform
import shutil
import sys
import tempfile
from pathlib import Path

import numba
import numpy as np
import pyarrow
import pytest
import torch

REPO = Path(__file__).resolve().parents[1]
RECORD = Path(__file__).resolve().parent / "data" / "behaviour_baseline.json"
TRAIN_STEPS = 6


def machine() -> dict:
    cpu = next((line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                if line.startswith("model name")), platform.processor()) if Path("/proc/cpuinfo").exists() else ""
    return {"cpu": cpu, "machine": platform.machine(), "numpy": np.__version__, "numba": numba.__version__,
            "pyarrow": pyarrow.__version__, "torch": torch.__version__}


# The gtdb records its data root's absolute path, so the run reads the sample from a fixed place: the bytes
# then depend on the inputs only, not on where the checkout is.
FIXED_ROOT = Path(tempfile.gettempdir()) / "btcdet-behaviour-record" / "kitti"


def prep_hashes(kitti_root: Path, work: Path) -> dict[str, str]:
    """build-gtdb (train, val), assemble-shapes (paper heuristic) and bake-labels (val) on the sample."""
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
    return {f"{p.parent.name}/{p.name}": hashlib.sha256(p.read_bytes()).hexdigest()
            for d in (gtdb, shapes, labels) for p in sorted(d.glob("*.parquet"))}


def train_losses(work: Path) -> list[dict[str, float]]:
    """TRAIN_STEPS steps of btc_model/configs/synth_tiny.toml (batch 1) on two synthetic frames, at one thread."""
    from btc_model.config import config_from_dict
    from btc_model.train import train
    from conftest import synth_sources, tiny_config_tables

    sources = synth_sources(work / "synth")
    config = config_from_dict(tiny_config_tables({"optim": {"batch_size": 1, "epochs": 3}}))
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
    record = json.loads(RECORD.read_text())
    if record["machine"] != machine():
        pytest.skip(f"recorded on {record['machine']}, this is {machine()}: bytes and float sums may differ")
    return record


def test_prep_bytes_unchanged(kitti_root, tmp_path):
    assert prep_hashes(kitti_root, tmp_path) == _recorded()["prep"]


def test_training_losses_unchanged(tmp_path):
    record = _recorded()["train"]
    losses = train_losses(tmp_path)
    assert len(losses) == TRAIN_STEPS
    for got, want in zip(losses, record):
        assert got == want, f"step {want['step']}: {got} != {want} (exact: same machine, same libraries)"


if __name__ == "__main__" and "--record" in sys.argv:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from conftest import kitti_sample_root

    with tempfile.TemporaryDirectory() as tmp:
        doc = {"machine": machine(), "prep": prep_hashes(kitti_sample_root(), Path(tmp) / "prep"),
               "train": train_losses(Path(tmp) / "train")}
    RECORD.parent.mkdir(exist_ok=True)
    RECORD.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n")
    print(f"wrote {RECORD}")
