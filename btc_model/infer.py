"""Inference over a split: detections as KITTI label files, proposal recall, occupancy metrics, KITTI AP; on a
Waymo gtdb, the detections table in the vehicle frame that the Waymo metric reads (waymo_detections)."""

from __future__ import annotations

import math
import pickle
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch
from tqdm import tqdm

from btc_prep.errors import InputError
from btc_prep.geometry import alpha_from_box, lidar_to_camera_boxes, project_boxes_to_image
from btc_prep.kitti import Calib, KittiLayout, Labels, read_label, write_label
from btc_prep.occupancy_metrics import OccupancyEvaluator, OccupancyMetrics
from btc_prep.parquet_io import with_metadata, write_table
from btc_prep.runtime import OutputStage, atomic_path, check_output_files, check_writable_dir
from btc_prep.waymo.frame import WAYMO_CLASSES

from .boxes import Boxes, iou3d
from .config import BtcDetConfig, load_config
from .data.collate import Batch, collate
from .data.dataset import BtcDataset, DataSources, FrameSample
from .detector import BtcDet
from .evaluation import EvalResult, evaluate
from .evaluation.waymo import WaymoReport, evaluate_waymo, load_waymo
from .precision import autocast, float_outputs
from .train import (checkpoint_config, dataset_from_config, load_checkpoint, model_from_checkpoint, require_frames,
                    usable_cpus)

RECALL_THRESHOLDS = (0.3, 0.5, 0.7)


def detections_to_labels(detections: Boxes, classes: tuple[str, ...], calib: Calib,
                         image_size: tuple[int, int]) -> Labels:
    """KITTI prediction lines (btc-eval's files and btc-detect's submissions): camera box from the LiDAR box,
    alpha from the box's viewing angle, and a 2D box from projecting the 3D corners into the image (clipped).
    Truncation and occlusion are written as 0, what the benchmark's submission format asks for; the devkit
    reads and discards both for detections."""
    boxes = detections.boxes.detach().cpu().double().numpy()
    n = len(boxes)
    if n == 0:
        return Labels.empty(with_score=True)
    location, dims, rotation_y = lidar_to_camera_boxes(boxes, calib)
    return Labels(
        names=[classes[int(c) - 1] for c in detections.labels.cpu()],
        truncated=np.zeros(n), occluded=np.zeros(n, np.int64), alpha=alpha_from_box(boxes, calib),
        bbox=project_boxes_to_image(boxes, calib, image_size), dimensions=dims, location=location,
        rotation_y=rotation_y, score=detections.scores.detach().cpu().double().numpy())


@dataclass
class FrameBoxes:
    """A frame's final detections in the dataset's sensor frame."""

    boxes: np.ndarray  # (M, 7) float64 x, y, z, l, w, h, yaw
    names: list[str]
    scores: np.ndarray  # (M,) float64


@dataclass
class InferenceResult:
    frame_ids: list[str]
    predictions: list[Labels]  # KITTI result lines per frame; empty for frames without a calib (Waymo)
    detections: list[FrameBoxes]
    recall: dict[float, float]  # IoU threshold -> share of GT boxes matched by a final detection (3D IoU)
    proposal_recall: dict[float, float]  # the same for the RPN's proposals (after NMS)
    num_gt: int
    occupancy: list[OccupancyMetrics] = field(default_factory=list)


def _image_size(dataset: BtcDataset, index: int) -> tuple[int, int]:
    f = dataset.frames[index]
    return f["image_width"], f["image_height"]


def default_workers() -> int:
    """Sample-building processes for btc-eval and btc-detect: the CPUs this process may use less the main
    process's own (it drives the model), at most 8, so that a many-core machine does not fork a process per
    core to feed one model."""
    return min(8, usable_cpus() - 1)


class _Batches(torch.utils.data.Dataset):
    """Item k: the samples of dataset frames [k * batch_size, (k + 1) * batch_size) and their Batch, built in
    whichever process the loader gives it to."""

    def __init__(self, dataset: BtcDataset, batch_size: int):
        self.dataset = dataset
        self.batch_size = batch_size

    def __len__(self) -> int:
        return math.ceil(len(self.dataset) / self.batch_size)

    def __getitem__(self, k: int) -> tuple[list[FrameSample], Batch] | Exception:
        indices = range(k * self.batch_size, min((k + 1) * self.batch_size, len(self.dataset)))
        try:
            samples = [self.dataset[i] for i in indices]
            return samples, collate(samples)
        except Exception as err:
            if torch.utils.data.get_worker_info() is None:
                raise
            # Returned, not raised: the DataLoader would re-raise it in the main process as a RuntimeError
            # holding the worker's traceback, where the commands print one line for an InputError or OSError.
            try:
                pickle.dumps(err)
            except Exception:  # noqa: BLE001 - it must reach the main process in some form
                return RuntimeError(f"{type(err).__name__}: {err}")
            return err


def _as_is(item):
    return item


def sample_batches(dataset: BtcDataset, batch_size: int, device: str | torch.device, workers: int = 0,
                   ) -> Iterator[tuple[int, list[FrameSample], Batch]]:
    """(index of the first frame, samples, their Batch on `device`) for consecutive runs of batch_size frames,
    in order. With workers > 0, DataLoader processes build the samples while the model runs; they are the same
    samples, since a test-time sample depends on its frame alone, and an error raised while building one
    reaches the caller as the same exception as with workers = 0. On CUDA the batches are pinned, so the copy
    to the device does not wait for a staging copy."""
    batches = _Batches(dataset, batch_size)
    loader = torch.utils.data.DataLoader(batches, batch_size=None, num_workers=min(workers, len(batches)),
                                         collate_fn=_as_is, pin_memory=torch.device(device).type == "cuda")
    for k, item in enumerate(loader):
        if isinstance(item, Exception):
            raise item
        samples, batch = item
        yield k * batch_size, samples, batch.to(device)


@torch.no_grad()
def run_inference(model: BtcDet, dataset: BtcDataset, device: str = "cpu", batch_size: int = 1,
                  out_dir: str | Path | None = None, progress: bool = False, workers: int = 0) -> InferenceResult:
    """Detect on every frame of the dataset (which must not augment); optionally write OUT/<frame>.txt.
    `workers`: sample-building processes (sample_batches)."""
    if dataset.training:
        raise ValueError("run_inference needs a dataset built with training=False (no augmentation)")
    model.eval()
    classes = tuple(model.config.data.classes)
    evaluator = OccupancyEvaluator(dataset.spherical_grid) if model.occupancy_net is not None and \
        dataset.with_labels else None
    predictions, found, ids, num_gt = [], [], [], 0
    hits = {kind: {t: 0 for t in RECALL_THRESHOLDS} for kind in ("detections", "proposals")}
    # a with-block: an error inside the loop must end the bar's line before the CLI prints its one line
    with tqdm(sample_batches(dataset, batch_size, device, workers), total=math.ceil(len(dataset) / batch_size),
              desc="inference", unit="batch", disable=not progress) as bar:
        for start, samples, batch in bar:
            with autocast(model.config.precision, device):
                output = float_outputs(model(batch))
            detections = model.detect(output)
            for k, (sample, det) in enumerate(zip(samples, detections)):
                index = start + k
                found.append(FrameBoxes(det.boxes.detach().cpu().double().numpy(),
                                        [classes[int(c) - 1] for c in det.labels.cpu()],
                                        det.scores.detach().cpu().double().numpy()))
                ids.append(sample.frame_id)
                if sample.calib is not None:
                    labels = detections_to_labels(det, classes, sample.calib, _image_size(dataset, index))
                    predictions.append(labels)
                    if out_dir is not None:
                        write_label(Path(out_dir) / f"{sample.frame_id}.txt", labels)
                gt = batch.gt_boxes[k]
                num_gt += len(gt)
                for kind, boxes in (("detections", det), ("proposals", output.proposals[k])):
                    if len(gt) and len(boxes):
                        best = iou3d(gt.double(), boxes.boxes.double()).max(dim=1).values
                        for t in RECALL_THRESHOLDS:
                            hits[kind][t] += int((best >= t).sum())
            if evaluator is not None:
                _add_occupancy(evaluator, output, batch, samples)
    recall = {kind: {t: h / num_gt if num_gt else float("nan") for t, h in counts.items()}
              for kind, counts in hits.items()}
    return InferenceResult(ids, predictions, found, recall["detections"], recall["proposals"], num_gt,
                           evaluator.result() if evaluator else [])


def _add_occupancy(evaluator: OccupancyEvaluator, output, batch, samples) -> None:
    """Per frame: dense P(O_S) (0 where Omega has no site), region and labels, for App. E's metrics."""
    logits = output.occupancy_logits
    prob = torch.sigmoid(logits.features[:, 0]).cpu().numpy()
    idx = logits.indices.long().cpu().numpy()
    targets = batch.occupancy_targets
    for b, sample in enumerate(samples):
        dense = np.zeros(evaluator.grid.shape, np.float32)
        mine = idx[:, 0] == b
        dense[idx[mine, 3], idx[mine, 2], idx[mine, 1]] = prob[mine]
        evaluator.add(dense, targets.region[b].cpu().numpy(), targets.label[b].cpu().numpy(), sample.boxes)


def ground_truth_labels(dataset: BtcDataset, frame_ids: list[str]) -> list[Labels]:
    """The label_2 files of the frames (all classes, DontCare included), as the evaluator wants them."""
    layout = KittiLayout(dataset.sources.data_root)
    return [read_label(layout.label(fid), with_score=False) for fid in frame_ids]


def evaluate_model(model: BtcDet, dataset: BtcDataset, device: str = "cpu", out_dir: str | Path | None = None,
                   classes: tuple[str, ...] | None = None, overlap_sets: tuple[str, ...] = ("strict",),
                   progress: bool = False, workers: int = 0) -> tuple[EvalResult, InferenceResult]:
    """Run inference, then the KITTI protocol on the model's classes; recall and occupancy metrics ride along."""
    inference = run_inference(model, dataset, device=device, out_dir=out_dir, progress=progress, workers=workers)
    gt = ground_truth_labels(dataset, inference.frame_ids)
    if classes is None:
        classes = tuple(model.config.data.classes)
    classes = tuple(c for c in classes if c in model.config.data.classes and c in ("Car", "Pedestrian", "Cyclist"))
    result = evaluate(gt, inference.predictions, classes=classes, overlap_sets=overlap_sets,
                      frame_ids=inference.frame_ids)
    result = result.with_extra("proposal recall (3D IoU)",
                               {f"recall@{t}": v for t, v in inference.proposal_recall.items()})
    result = result.with_extra("detection recall (3D IoU)", {f"recall@{t}": v for t, v in inference.recall.items()})
    for m in inference.occupancy:
        result = result.with_extra(f"occupancy t={m.threshold}", {
            "precision": m.precision, "recall": m.recall, "f1": m.f1, "accuracy": m.accuracy,
            "object_coverage": m.object_coverage})
    return result, inference


def require_model_classes(checkpoint: str | Path, config: BtcDetConfig, classes: tuple[str, ...] | None) -> None:
    """Refuse, before any inference or write, a class asked for that the checkpoint's model does not detect
    (None: the model's own classes)."""
    missing = [c for c in classes or () if c not in config.data.classes]
    if missing:
        raise InputError(checkpoint, f"the model detects no {', '.join(missing)}; its classes: "
                                     f"{', '.join(config.data.classes)}")


def evaluate_checkpoint(checkpoint: str | Path, data_root: str | Path, gtdb_dir: str | Path, split: str,
                        shapes_dir: str | Path | None = None, config_path: str | Path | None = None,
                        out_dir: str | Path | None = None, device: str = "cpu",
                        classes: tuple[str, ...] | None = None, overlap_sets: tuple[str, ...] = ("strict",),
                        progress: bool = False, workers: int = 0) -> EvalResult:
    """btc-eval --checkpoint: the checkpoint's model over a split, predictions to out_dir (default
    <checkpoint dir>/predictions_<split>), then evaluate_model."""
    model = model_from_checkpoint(checkpoint, device, load_config(config_path) if config_path else None)
    require_model_classes(checkpoint, model.config, classes)
    out_dir = check_writable_dir(out_dir if out_dir else Path(checkpoint).parent / f"predictions_{split}")
    sources = DataSources(Path(data_root), Path(gtdb_dir), split, Path(shapes_dir) if shapes_dir else None)
    inputs = [Path(checkpoint), Path(data_root) / "training", *Path(gtdb_dir).glob(f"*_{split}.parquet")]
    with OutputStage(out_dir, inputs=inputs):
        dataset = dataset_from_config(model.config, sources, training=False)
        require_frames(dataset)
        result, _ = evaluate_model(model, dataset, device=device, out_dir=out_dir, classes=classes,
                                   overlap_sets=overlap_sets, progress=progress, workers=workers)
    return result


_BOX_FIELDS = ("x", "y", "z", "l", "w", "h", "yaw")


def waymo_detections(checkpoint: str | Path, gtdb_dir: str | Path, split: str, out: str | Path | None = None,
                     config_path: str | Path | None = None, device: str = "cpu", batch_size: int = 1,
                     progress: bool = False, workers: int = 0) -> pa.Table:
    """A checkpoint over a Waymo gtdb split: one row per detection (frame_id, class, score, x, y, z, l, w, h,
    yaw) in the **vehicle frame** (the sensor-frame box moved by the frame's sensor_x/y/z; the heading is
    unchanged by a translation). Metadata: `schema` btcdet.detections/1 and `frame_ids`, every frame of the
    split, so frames without detections are told apart from frames never processed. Written to `out` when
    given (atomically), and returned."""
    from .detect import DETECTIONS_SCHEMA  # here, not at the top: detect imports this module

    if out is not None:
        check_output_files([out], [Path(checkpoint), Path(gtdb_dir)])
    model = model_from_checkpoint(checkpoint, device, load_config(config_path) if config_path else None)
    dataset = dataset_from_config(model.config, DataSources(None, Path(gtdb_dir), split), training=False)
    require_frames(dataset)
    inference = run_inference(model, dataset, device=device, batch_size=batch_size, progress=progress,
                              workers=workers)
    origin = {f["frame_id"]: np.array([f["sensor_x"], f["sensor_y"], f["sensor_z"]]) for f in dataset.frames}
    cols: dict[str, list] = {"frame_id": [], "class": [], "score": [], **{name: [] for name in _BOX_FIELDS}}
    for fid, det in zip(inference.frame_ids, inference.detections):
        boxes = det.boxes.copy()
        boxes[:, :3] += origin[fid]
        cols["frame_id"] += [fid] * len(boxes)
        cols["class"] += det.names
        cols["score"] += det.scores.tolist()
        for j, name in enumerate(_BOX_FIELDS):
            cols[name] += boxes[:, j].tolist()
    arrays = {k: pa.array(v, pa.string() if k in ("frame_id", "class") else pa.float64()) for k, v in cols.items()}
    table = with_metadata(pa.table(arrays), {
        "schema": DETECTIONS_SCHEMA, "checkpoint": str(checkpoint), "split": split,
        "frame_ids": list(inference.frame_ids),
        "box_frame": "Waymo vehicle frame, box centre (x, y, z, l, w, h, yaw) (docs/conventions.md)"})
    if out is not None:
        with atomic_path(out) as tmp:
            write_table(table, tmp)
    return table


def evaluate_waymo_checkpoint(checkpoint: str | Path, gtdb_dir: str | Path, split: str,
                              out_dir: str | Path | None = None, config_path: str | Path | None = None,
                              device: str = "cpu", classes: tuple[str, ...] | None = None,
                              progress: bool = False, workers: int = 0) -> tuple[WaymoReport, Path]:
    """btc-eval --dataset waymo --checkpoint: the checkpoint over a Waymo split, its detections table written to
    out_dir/detections_<split>.parquet (default: next to the checkpoint), then the Waymo metric of that table."""
    config = load_config(config_path) if config_path else checkpoint_config(checkpoint, load_checkpoint(checkpoint))
    require_model_classes(checkpoint, config, classes)
    out = Path(out_dir if out_dir else Path(checkpoint).parent) / f"detections_{split}.parquet"
    waymo_detections(checkpoint, gtdb_dir, split, out=out, config_path=config_path, device=device, progress=progress,
                     workers=workers)
    inputs = load_waymo(gtdb_dir, split, out)
    return evaluate_waymo(inputs.gt, inputs.pred, classes=classes or WAYMO_CLASSES), out
