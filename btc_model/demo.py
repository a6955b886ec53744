"""The end-to-end job on generated data: synth -> build-gtdb -> assemble-shapes -> bake-labels -> train ->
evaluate -> figures. `./run.sh demo [--dataset kitti|waymo]` runs it; every stage is the same library call the
CLI commands make.

A dataset is a class (`KittiDemo`, `WaymoDemo`, both `DemoDataset`s): it generates its data, builds its GT
database, evaluates and draws; `run_demo` owns what they share: stage timing, shapes, labels, training (and
its resume) and the result's text."""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from tqdm import tqdm

from btc_prep.gtdb import build_gtdb
from btc_prep.labels import LabelConfig, bake_labels
from btc_prep.runtime import OutputStage, process_pool
from btc_prep.shapes import PaperHeuristic, ShapeConfig, assemble_shapes
from btc_prep.spherical import SphericalGrid
from btc_prep.synth import RIGS, write_dataset
from btc_prep.synth_scene import SynthConfig
from btc_prep.waymo.gtdb import build_waymo_gtdb
from btc_prep.waymo.synth import WaymoSynthConfig, write_waymo_root

from .config import BtcDetConfig, load_config, with_variant
from .data.collate import collate
from .data.dataset import DataSources
from .detector import BtcDet
from .detect import VIEWS, OcclusionView, kitti_frames, visualize_frames
from .evaluation import format_table
from .evaluation.pr_plot import curves_from_result
from .infer import evaluate_model, evaluate_waymo_checkpoint
from .precision import float_outputs
from .train import TrainResult, dataset_from_config, epoch_steps, model_from_checkpoint, train, usable_cpus
from .viz import bev_figure, save_png

DEFAULT_CONFIG = "synth_tiny"  # packaged: btc_model/configs/synth_tiny.toml
# 64 train frames x 8 epochs = 256 steps: BtcDet about 6 minutes of training at one thread, BtcDet_1 beside it
# about 3 (docs/results.md#demo-kitti has what the three seeds score).
DEMO_FRAMES = 128
DEMO_EPOCHS = 8
DEMO_FIGURES = 3  # val frames drawn by btc-viz at the end (bird's-eye, camera and occlusion views)

WAYMO_CONFIG = "waymo_tiny"  # packaged: btc_model/configs/waymo_tiny.toml
# A Waymo frame carries ~275k points all around, so a step costs several times a synth_tiny one (Omega on a
# 360 deg grid dominates); fewer steps than the KITTI demo. A segment is one static scene, so segments of 2
# frames give 20 distinct training scenes for the synthesis time of 40 frames.
WAYMO_SEGMENTS = (20, 4)  # training, validation
WAYMO_SEGMENT_FRAMES = 2
WAYMO_EPOCHS = 5  # 40 training frames x 5 epochs = 100 steps at batch 2
WAYMO_FIGURES = 2


Stage = Callable[[str, Callable[[], Any]], Any]  # run_demo's timer: stage(name, fn) logs, times and returns fn()


class DemoDataset(Protocol):
    """What differs between the demos: the data, its GT database, the evaluation and the figures."""

    config_name: str  # the packaged config trained when none is given
    train_split: str
    eval_split: str
    shape_config: ShapeConfig  # assemble-shapes' heuristic settings
    shape_workers: int
    compare_with: tuple[str, ...]  # ablation variants trained beside the main model, on the same data and schedule

    def generate(self, data: Path, config: BtcDetConfig, seed: int, progress: bool) -> Any:
        """Write the synthetic dataset under `data`; returns its summary (with .format())."""

    def build(self, data: Path, gtdb: Path, stage: Stage, log: Callable[[str], Any], progress: bool) -> None:
        """build-gtdb of the train and eval splits, each as its own stage."""

    def sources(self, data: Path, gtdb: Path, shapes: Path) -> DataSources:
        """Where the train split's files are."""

    def evaluate(self, run: TrainResult, config: BtcDetConfig, sources: DataSources, out_dir: Path,
                 progress: bool) -> Any:
        """The eval split's metric (an object with .format() or format_table's input)."""

    def format_result(self, result: Any) -> str:
        """The metric's table."""

    def compare(self, runs: list[VariantRun]) -> str:
        """The main model (runs[0]) against the compare_with variants, as text ("" without any)."""

    def figures(self, model: BtcDet, config: BtcDetConfig, sources: DataSources, result: Any, out_dir: Path,
                progress: bool) -> list[Path]:
        """The main model's figures, written under out_dir."""


@dataclass(frozen=True)
class KittiDemo:
    """`frames` ray-cast frames in the KITTI layout (half train, half val), objects within the config's range."""

    frames: int = DEMO_FRAMES
    config_name: str = DEFAULT_CONFIG
    train_split: str = "train"
    eval_split: str = "val"
    shape_config: ShapeConfig = field(default_factory=ShapeConfig)
    shape_workers: int = 2
    compare_with: tuple[str, ...] = ("BtcDet_1",)  # the base detector: what shape occupancy adds
    rig: str = "kitti"  # btc_prep.synth.RIGS: "kitti" (real calibs, KITTI's ground) or "level" (the old scene)

    def generate(self, data: Path, config: BtcDetConfig, seed: int, progress: bool):
        x_max = config.data.point_cloud_range[3]
        synth = dataclasses.replace(SynthConfig(), frames=self.frames, seed=seed, distance_range=(5.0, 0.95 * x_max))
        return write_dataset(data, synth, progress=progress, workers=2, rig=RIGS[self.rig])

    def build(self, data: Path, gtdb: Path, stage: Stage, log: Callable[[str], Any], progress: bool) -> None:
        for split in (self.train_split, self.eval_split):
            log(stage(f"build-gtdb {split}", lambda split=split: build_gtdb(data, split, gtdb,
                                                                             progress=progress)).format())

    def sources(self, data: Path, gtdb: Path, shapes: Path) -> DataSources:
        return DataSources(data, gtdb, self.train_split, shapes)

    def evaluate(self, run: TrainResult, config: BtcDetConfig, sources: DataSources, out_dir: Path, progress: bool):
        val = dataset_from_config(config, dataclasses.replace(sources, split=self.eval_split), training=False)
        result, _ = evaluate_model(run.model.eval(), val, out_dir=out_dir / f"predictions_{self.eval_split}",
                                   progress=progress)
        return result

    def format_result(self, result) -> str:
        return format_table(result)

    def compare(self, runs: list[VariantRun]) -> str:
        return compare_kitti(runs)

    def figures(self, model: BtcDet, config: BtcDetConfig, sources: DataSources, result, out_dir: Path,
                progress: bool) -> list[Path]:
        assert sources.data_root is not None
        frames = kitti_frames(sources.data_root, self.eval_split, "training")[:DEMO_FIGURES]
        occlusion = OcclusionView(dataclasses.replace(sources, split=self.eval_split))
        return visualize_frames(model, frames, out_dir / "figures", curves_from_result(result),
                                progress=progress, views=VIEWS, occlusion=occlusion)


@dataclass(frozen=True)
class WaymoDemo:
    """A synthetic Waymo v2 root (`segments` training and validation segments of `segment_frames` frames), its
    objects within the config's 360 deg range; evaluated with the Waymo metric on the validation split."""

    segments: tuple[int, int] = WAYMO_SEGMENTS
    segment_frames: int = WAYMO_SEGMENT_FRAMES
    config_name: str = WAYMO_CONFIG
    train_split: str = "training"
    eval_split: str = "validation"
    # A Waymo object holds many more points than a KITTI one (five lidars, two returns), so each candidate's
    # Chamfer term costs more: 32 candidates by size IoU instead of 256 and two workers keep assemble-shapes
    # under half a minute on the demo's few hundred vehicles (about 5 minutes with the defaults).
    shape_config: ShapeConfig = field(default_factory=lambda: ShapeConfig(topk=32))
    shape_workers: int = 2
    # A Waymo step costs several synth_tiny ones: the demo's budget holds one model.
    compare_with: tuple[str, ...] = ()

    def generate(self, data: Path, config: BtcDetConfig, seed: int, progress: bool):
        x_min, y_min, _, x_max, y_max, _ = config.data.point_cloud_range
        # Boxes beyond the detection range would be misses the model cannot avoid; the vehicle also moves 0.8 m
        # per frame, so a margin keeps the objects inside it for a whole segment.
        reach = 0.9 * min(-x_min, -y_min, x_max, y_max)
        scene = dataclasses.replace(WaymoSynthConfig().scene, distance_range=(5.0, reach))
        synth = WaymoSynthConfig(seed=seed, training_segments=self.segments[0], validation_segments=self.segments[1],
                                 frames=self.segment_frames, scene=scene)
        return write_waymo_root(data, synth, workers=2, progress=progress)

    def build(self, data: Path, gtdb: Path, stage: Stage, log: Callable[[str], Any], progress: bool) -> None:
        for split in (self.train_split, self.eval_split):
            log(stage(f"build-gtdb {split}", lambda split=split: build_waymo_gtdb(
                data, split, gtdb, workers=2, progress=progress)).format())

    def sources(self, data: Path, gtdb: Path, shapes: Path) -> DataSources:
        return DataSources(None, gtdb, self.train_split, shapes)  # a Waymo gtdb holds its scans

    def evaluate(self, run: TrainResult, config: BtcDetConfig, sources: DataSources, out_dir: Path, progress: bool):
        report, _ = evaluate_waymo_checkpoint(run.checkpoint, sources.gtdb_dir, self.eval_split, out_dir=out_dir,
                                              classes=tuple(config.data.classes), progress=progress)
        return report

    def format_result(self, result) -> str:
        return result.format()

    def compare(self, runs: list[VariantRun]) -> str:
        return ""

    def figures(self, model: BtcDet, config: BtcDetConfig, sources: DataSources, result, out_dir: Path,
                progress: bool) -> list[Path]:
        """Bird's-eye views of the first validation frames (sensor frame; no camera to draw)."""
        val = dataset_from_config(config, dataclasses.replace(sources, split=self.eval_split), training=False)
        figures, written = out_dir / "figures", []
        with OutputStage(figures) as stage, torch.no_grad():
            for i in range(min(WAYMO_FIGURES, len(val))):
                sample = val[i]
                det = model.detect(float_outputs(model(collate([sample]))))[0]
                written.append(figures / f"{sample.frame_id}_bev.png")
                fig, _ = bev_figure(written[-1], sample.points, config.data.point_cloud_range,
                                    det.boxes.double().numpy(), det.scores.double().numpy(), np.asarray(sample.boxes),
                                    title=f"frame {sample.frame_id}: bird's-eye view")
                save_png(fig, stage.file(written[-1]))
        return written


# The comparison's metrics: (label, how to read it from an EvalResult), Car moderate at IoU 0.7.
COMPARED = (("3D AP R40", lambda r: r.ap("Car", "3d", "moderate", recall_points=40)),
            ("BEV AP R40", lambda r: r.ap("Car", "bev", "moderate", recall_points=40)),
            ("proposal recall @0.7", lambda r: 100 * r.extra["proposal recall (3D IoU)"]["recall@0.7"]))
# Sample sd over the demo's seeds 0, 1, 2 of each metric's BtcDet - BtcDet_1 difference, measured by
# `benchmarks/bench_ablation.py --demo` at fe5e4d9 (docs/results.md#demo-kitti): a difference within it is not
# told apart from a change of seed.
DEMO_DIFFERENCE_SD = {"3D AP R40": 7.02, "BEV AP R40": 1.87, "proposal recall @0.7": 3.48}


def compare_kitti(runs: list[VariantRun]) -> str:
    """The main model and each variant: Car moderate metrics, their difference, and whether it is within the seed
    spread the demo's record measured (DEMO_DIFFERENCE_SD)."""
    if len(runs) < 2:
        return ""
    main = runs[0]

    def value(run: VariantRun, read) -> float:
        v = read(run.result)
        return 0.0 if v is None else float(v)

    head = "| detector | " + " | ".join(label for label, _ in COMPARED) + " | train s |"
    lines = ["", "Car moderate, IoU 0.7, on the val frames; the same frames, seed and schedule for every detector:",
             head, "|---" * (len(COMPARED) + 2) + "|"]
    for run in runs:
        lines.append(f"| {run.variant} | " + " | ".join(f"{value(run, read):.2f}" for _, read in COMPARED)
                     + f" | {run.train_seconds:.0f} |")
    for other in runs[1:]:
        diffs = [value(main, read) - value(other, read) for _, read in COMPARED]
        lines.append(f"| {main.variant} - {other.variant} | " + " | ".join(f"{d:+.2f}" for d in diffs) + " | |")
        verdicts = []
        for (label, _), d in zip(COMPARED, diffs):
            sd = DEMO_DIFFERENCE_SD[label]
            verdicts.append(f"{label} {d:+.2f}: " + (f"within the seed spread (sd {sd:.1f}), not told apart from a "
                                                       "change of seed" if abs(d) <= sd else
                                                       f"beyond the seed spread (sd {sd:.1f})"))
        lines.append(f"{main.variant} - {other.variant}: " + "; ".join(verdicts) + ".")
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class VariantTask:
    """One detector of the demo to train and evaluate: its config, the prepared data, where its run and its
    predictions go, its torch threads (None: as they are) and whether it shows progress bars."""

    dataset: DemoDataset
    config: BtcDetConfig
    sources: DataSources
    run_dir: Path
    eval_dir: Path
    threads: int | None = None
    progress: bool = True

    @property
    def variant(self) -> str:
        return self.config.variant or "BtcDet"


@dataclass(frozen=True)
class VariantRun:
    """One trained and evaluated detector of the demo (what a training process hands back)."""

    variant: str
    checkpoint: Path
    steps: int
    result: Any  # the dataset's metric
    train_seconds: float
    evaluate_seconds: float
    threads: int  # torch threads it trained at


def _train_and_evaluate(task: VariantTask) -> VariantRun:
    """Train (or continue, or reuse a finished) run of one variant and evaluate it: the body of a demo process."""
    if task.threads is not None:
        torch.set_num_threads(task.threads)
    resume = (task.run_dir / "latest.pt").is_file()  # a rerun on the same --out continues (or reuses) the run
    t0 = time.perf_counter()
    run = train(task.config, task.sources, task.run_dir, resume=resume, progress=task.progress)
    t1 = time.perf_counter()
    result = task.dataset.evaluate(run, task.config, task.sources, task.eval_dir, task.progress)
    return VariantRun(task.variant, run.checkpoint, run.state.step, result, t1 - t0, time.perf_counter() - t1,
                      torch.get_num_threads())


def _logged_steps(log: Path) -> int:
    try:
        return log.read_bytes().count(b"\n")
    except OSError:
        return 0


def train_variants(tasks: list[VariantTask], progress: bool) -> list[VariantRun]:
    """Every task through _train_and_evaluate: in one process each, at an equal share of the usable CPUs (one
    training process hardly gains from a second thread, two side by side nearly double the work done), with one
    progress bar over all their steps; in this process, one after the other, where there is a single CPU."""
    cpus = usable_cpus()
    if len(tasks) == 1 or cpus < 2:
        return [_train_and_evaluate(task) for task in tasks]
    threads = max(1, cpus // len(tasks))
    tasks = [dataclasses.replace(task, threads=threads, progress=False) for task in tasks]
    logs = [task.run_dir / "log.jsonl" for task in tasks]
    first = tasks[0]
    frames = len(dataset_from_config(first.config, first.sources, training=True))
    steps = first.config.optim.epochs * epoch_steps(frames, first.config.optim.batch_size)
    names = " + ".join(task.variant for task in tasks)
    with process_pool(len(tasks)) as pool, tqdm(total=steps * len(tasks), desc=f"train {names}", unit="step",
                                                 disable=not progress) as bar:
        pending = pool.map_async(_train_and_evaluate, tasks, chunksize=1)
        while not pending.ready():
            pending.wait(1.0)
            bar.update(min(sum(_logged_steps(log) for log in logs), bar.total) - bar.n)
        return pending.get()


@dataclass
class DemoResult:
    out_dir: Path
    result: Any  # the main model's metric: an EvalResult (KITTI) or a WaymoReport
    seconds: dict[str, float]
    figures: list[Path]
    table: str  # the metric as the dataset formats it
    runs: list[VariantRun]  # the main model first, then the dataset's compare_with variants
    comparison: str  # the variants side by side ("" with one variant)

    def format(self) -> str:
        stages = ", ".join(f"{k} {v:.0f} s" for k, v in self.seconds.items())
        return (f"{self.table}{self.comparison}\nstage times: {stages}\noutputs under {self.out_dir}\n"
                f"{len(self.figures)} figures (btc-viz) under {self.out_dir / 'figures'}\n")


def run_demo(out_dir: str | Path, frames: int = DEMO_FRAMES, seed: int = 0, epochs: int | None = DEMO_EPOCHS,
             config: BtcDetConfig | None = None, progress: bool = True, log=print,
             dataset: DemoDataset | None = None) -> DemoResult:
    """Generate the dataset's synthetic data (default: KittiDemo(frames), half train, half val), prepare it, train
    the config (default: the dataset's tiny one) and the dataset's comparison variants for `epochs` (None: the
    config's own) and evaluate them on the dataset's eval split. `seed` fixes the scenes and the training runs
    (initialisation, data order, augmentation)."""
    out_dir = Path(out_dir)
    dataset = dataset or KittiDemo(frames)
    config = config or load_config(dataset.config_name)
    config = dataclasses.replace(config, seed=seed)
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

    log(stage("synth", lambda: dataset.generate(data, config, seed, progress)).format())
    dataset.build(data, gtdb, stage, log, progress)
    classes = tuple(config.data.classes)
    stage("assemble-shapes", lambda: assemble_shapes(gtdb, shapes, PaperHeuristic(dataset.shape_config),
                                                     classes=classes, workers=dataset.shape_workers,
                                                     progress=progress))
    sources = dataset.sources(data, gtdb, shapes)
    grid = SphericalGrid.named(config.model.occupancy.grid)
    baked = stage("bake-labels", lambda: bake_labels(sources.data_root, gtdb, dataset.train_split, labels, shapes,
                                                     grid, LabelConfig(delta=config.model.occupancy.delta), classes,
                                                     progress=progress))
    log(baked.format())
    # The main model in out_dir/run, each comparison variant V in out_dir/V/run (its predictions beside it).
    tasks = [VariantTask(dataset, config, sources, out_dir / "run", out_dir, progress=progress)]
    tasks += [VariantTask(dataset, with_variant(config, v), sources, out_dir / v / "run", out_dir / v,
                          progress=progress) for v in dataset.compare_with]
    runs = stage("train and evaluate", lambda: train_variants(tasks, progress))
    main = runs[0]
    model = model_from_checkpoint(main.checkpoint)
    figures = stage("figures", lambda: dataset.figures(model, config, sources, main.result, out_dir, progress))
    return DemoResult(out_dir, main.result, seconds, figures, dataset.format_result(main.result), runs,
                      dataset.compare(runs))
