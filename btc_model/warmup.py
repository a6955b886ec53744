"""Compile and cache the numba kernels of evaluation, data preparation and the detector's data path once, at
set-up, so a user's first btc-eval, btc-detect or btc-viz does not spend 10-25 s compiling them.

numba caches compiled kernels per argument types next to the code (cache=True); a fresh install has none.
`./run.sh` calls `python -m btc_model.warmup` after installing. What cannot be cached (the sparse engine's
GEMM loop, which embeds a library address) still compiles at first use, in 1.5-3 s.
"""

from __future__ import annotations

import dataclasses
import tempfile
from pathlib import Path

import torch

from btc_prep.gtdb import build_gtdb
from btc_prep.synth import write_dataset
from btc_prep.synth_scene import SynthConfig

from .config import load_config
from .data.collate import collate
from .data.dataset import DataSources
from .detector import BtcDet
from .evaluation.warmup import warm_caches as warm_evaluation
from .train import dataset_from_config


def warm_caches() -> None:
    """The evaluator's kernels, then one synthetic frame through prep (synth, build-gtdb) and the detector's
    training and test-time data paths and forward, on the tiny config."""
    warm_evaluation()
    config = load_config("synth_tiny")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "synth"
        write_dataset(root, dataclasses.replace(SynthConfig(), frames=1, train_fraction=1.0), progress=False)
        build_gtdb(root, "train", root / "gtdb")
        sources = DataSources(root, root / "gtdb", "train")
        model = BtcDet(config)
        for training in (True, False):
            batch = collate([dataset_from_config(config, sources, training=training)[0]])
            model.train(training)
            with torch.no_grad():
                output = model(batch)
                if not training:
                    model.detect(output)


if __name__ == "__main__":
    warm_caches()
