"""The end-to-end job on generated data: synth -> build-gtdb -> assemble-shapes -> bake-labels -> train ->
evaluate -> figures. `./run.sh demo` runs it; every stage is the same library call the CLI commands make."""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from pathlib import Path

from btc_prep.gtdb import build_gtdb
from btc_prep.labels import LabelConfig, bake_labels
from btc_prep.shapes import PaperHeuristic, ShapeConfig, assemble_shapes
from btc_prep.spherical import SphericalGrid
from btc_prep.synth import write_dataset
from btc_prep.synth_scene import SynthConfig

from .config import BtcDetConfig, load_config
from .data.dataset import DataSources
from .detect import kitti_frames, visualize_frames
from .evaluation import EvalResult, format_table
from .evaluation.pr_plot import curves_from_result
from .infer import evaluate_model
from .train import dataset_from_config, train

DEFAULT_CONFIG = "synth_tiny"  # packaged: btc_model/configs/synth_tiny.toml
# 64 train frames x 8 epochs = 256 steps: about 5.5 minutes of training on 2 cores, enough for the tiny
# model to score visibly (3D AP ~5, 2D box AP ~35 at IoU 0.7 on the val half); 2 epochs scored ~0.
DEMO_FRAMES = 128
DEMO_EPOCHS = 8
DEMO_FIGURES = 3  # val frames drawn by btc-viz at the end


@dataclass
class DemoResult:
    out_dir: Path
    result: EvalResult
    seconds: dict[str, float]
    figures: list[Path]

    def format(self) -> str:
        stages = ", ".join(f"{k} {v:.0f} s" for k, v in self.seconds.items())
        return (f"{format_table(self.result)}\nstage times: {stages}\noutputs under {self.out_dir}\n"
                f"{len(self.figures)} figures (btc-viz) under {self.out_dir / 'figures'}\n")


def run_demo(out_dir: str | Path, frames: int = DEMO_FRAMES, seed: int = 0, epochs: int | None = DEMO_EPOCHS,
             config: BtcDetConfig | None = None, progress: bool = True, log=print) -> DemoResult:
    """Generate `frames` synthetic frames (half train, half val; objects within the tiny config's range),
    prepare them, train the tiny config for `epochs` (None: the config's own) and evaluate on the val half."""
    out_dir = Path(out_dir)
    config = config or load_config(DEFAULT_CONFIG)
    if epochs is not None:
        config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, epochs=epochs))
    data, gtdb, shapes, labels = out_dir / "data", out_dir / "gtdb", out_dir / "shapes", out_dir / "labels"
    seconds: dict[str, float] = {}

    def stage(name: str, fn):
        log(f"== {name}")
        t0 = time.perf_counter()
        value = fn()
        seconds[name] = time.perf_counter() - t0
        return value

    x_max = config.data.point_cloud_range[3]
    synth = dataclasses.replace(SynthConfig(), frames=frames, seed=seed, distance_range=(5.0, 0.95 * x_max))
    log(stage("synth", lambda: write_dataset(data, synth, progress=progress, workers=2)).format())
    for split in ("train", "val"):
        log(stage(f"build-gtdb {split}", lambda split=split: build_gtdb(data, split, gtdb, progress=progress)).format())
    classes = tuple(config.data.classes)
    stage("assemble-shapes", lambda: assemble_shapes(gtdb, shapes, PaperHeuristic(ShapeConfig()), classes=classes,
                                                     progress=progress))
    grid = SphericalGrid.named(config.model.occupancy.grid)
    baked = stage("bake-labels", lambda: bake_labels(data, gtdb, "train", labels, shapes, grid,
                                                     LabelConfig(delta=config.model.occupancy.delta), classes,
                                                     progress=progress))
    log(baked.format())
    sources = DataSources(data, gtdb, "train", shapes)
    # A rerun on the same --out continues (or, when finished, reuses) the earlier run instead of refusing it.
    resume = (out_dir / "run" / "latest.pt").is_file()
    run = stage("train", lambda: train(config, sources, out_dir / "run", resume=resume, progress=progress))
    val = dataset_from_config(config, dataclasses.replace(sources, split="val"), training=False)
    result, _ = stage("evaluate", lambda: evaluate_model(run.model.eval(), val, out_dir=out_dir / "predictions_val",
                                                         progress=progress))
    figures = stage("figures", lambda: visualize_frames(
        run.model.eval(), kitti_frames(data, "val", "training")[:DEMO_FIGURES], out_dir / "figures",
        curves_from_result(result), progress=progress))
    return DemoResult(out_dir, result, seconds, figures)
