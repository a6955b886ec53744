"""Detection with a trained model on scans without labels or a GT database: btc-detect's KITTI result files
and Parquet table, and btc-viz's per-frame figures (whose occlusion view does need a GT database).

Frames come from a KITTI layout (ROOT/ImageSets/SPLIT.txt, ROOT/testing/...) or from a folder of .bin scans
sharing one calib. Every input file is checked (calib parsed, scan present) before the model runs; a scan
that turns out unreadable while detecting stops the run before anything is committed to the output.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch
from tqdm import tqdm

from btc_prep.errors import InputError
from btc_prep.geometry import camera_to_lidar_boxes
from btc_prep.kitti import (DEFAULT_IMAGE_SIZE, OBJECT_CLASSES, Calib, KittiLayout, Labels, fov_mask, png_size,
                            read_calib, read_image_set, read_label, read_velodyne, write_label)
from btc_prep.occupancy_metrics import dense_probability
from btc_prep.parquet_io import with_metadata, write_table
from btc_prep.runtime import OutputStage, atomic_path, check_output_files

from .config import BtcDetConfig
from .data.collate import collate
from .data.dataset import BtcDataset, DataSources
from .data.scene import Scene
from .detector import BtcDet
from .evaluation.pr_plot import PrCurves, write_curves_png
from .infer import detections_to_labels, sample_batches
from .occupancy_sources import SphericalOmega
from .precision import autocast, float_outputs
from .train import dataset_from_config, dataset_settings, model_from_checkpoint
from .viz import bev_figure, camera_figure, read_image, save_png
from .viz_occlusion import object_occlusions, occlusion_figure

DETECTIONS_SCHEMA = "btcdet.detections/1"


@dataclass(frozen=True)
class ScanFrame:
    """One scan to detect on, with the files around it."""

    frame_id: str
    scan: Path
    calib_path: Path
    calib: Calib
    image_size: tuple[int, int]  # (width, height) of image_2, or DEFAULT_IMAGE_SIZE without an image
    image: Path | None = None  # image_2 file, when present
    label: Path | None = None  # label_2 file, when present (btc-viz draws the ground truth)


def kitti_frames(root: str | Path, split: str, subset: str = "testing") -> list[ScanFrame]:
    """The frames ROOT/ImageSets/SPLIT.txt lists, from ROOT/SUBSET/{velodyne,calib,image_2[,label_2]}."""
    layout = KittiLayout(Path(root), subset)
    image_set = layout.image_set(split)
    ids = read_image_set(image_set)
    if not ids:
        raise InputError(image_set, "lists no frames")
    frames = []
    for fid in ids:
        scan = layout.velodyne(fid)
        if not scan.is_file():
            raise InputError(scan, f"velodyne file not found (listed in {image_set})")
        image, label = layout.image(fid), layout.label(fid)
        has_image = image.is_file()
        frames.append(ScanFrame(fid, scan, layout.calib(fid), read_calib(layout.calib(fid)),
                                png_size(image) if has_image else DEFAULT_IMAGE_SIZE, image if has_image else None,
                                label if label.is_file() else None))
    return frames


def scan_folder_frames(scans_dir: str | Path, calib_path: str | Path) -> list[ScanFrame]:
    """Every DIR/*.bin (frame id = file name without .bin), all with the one calib; no image, no labels."""
    scans_dir, calib_path = Path(scans_dir), Path(calib_path)
    if not scans_dir.is_dir():
        raise InputError(scans_dir, "scan folder not found")
    files = sorted(scans_dir.glob("*.bin"))
    if not files:
        raise InputError(scans_dir, "holds no .bin scans")
    calib = read_calib(calib_path)
    return [ScanFrame(f.stem, f, calib_path, calib, DEFAULT_IMAGE_SIZE) for f in files]


def frame_inputs(frames: Sequence[ScanFrame]) -> list[Path]:
    """The folders and files the frames are read from (outputs must stay apart from them)."""
    paths = {p.parent for f in frames for p in (f.scan, f.calib_path, f.image, f.label) if p is not None}
    return sorted(paths)


class ScanDataset(BtcDataset):
    """BtcDataset's test-time sample (FOV crop when data.fov_only, spherical voxels, R_OC / R_SM from the
    points, Cartesian voxels) for scans that have no GT database entry: only where a frame's points and calib
    come from is overridden, so the preprocessing is the very code btc-eval --checkpoint runs."""

    # BtcDataset.__init__ is not called: it opens a GT database, which unlabelled scans do not have.
    def __init__(self, frames: Sequence[ScanFrame], config: BtcDetConfig):
        self._set_transforms(**{**dataset_settings(config, training=False), "with_labels": False})
        self.bank = None
        self.scans = list(frames)
        self.frames = [{"frame_id": f.frame_id, "image_width": f.image_size[0], "image_height": f.image_size[1]}
                       for f in self.scans]

    def calib(self, index: int) -> Calib:
        return self.scans[index].calib

    def scene(self, index: int) -> Scene:
        f = self.scans[index]
        points = read_velodyne(f.scan)
        if self.fov_only:
            points = points[fov_mask(points, f.calib, f.image_size)]
        return Scene(f.frame_id, points, np.zeros((0, 7)), [])


@dataclass
class OccupancyBev:
    """The fused P(O_S) seen from above: per (y, x) cell of the detection grid the largest probability of its
    column, NaN where Omega fused no site."""

    probability: np.ndarray  # (Y, X) float32
    extent: tuple[float, float, float, float]  # x_min, x_max, y_min, y_max in metres (LiDAR frame)


@dataclass
class FrameDetections:
    frame: ScanFrame
    points: np.ndarray  # (N, 4) the points the model saw (after the FOV crop)
    boxes: np.ndarray  # (M, 7) LiDAR boxes
    names: list[str]
    scores: np.ndarray  # (M,)
    labels: Labels  # the KITTI result lines
    occupancy: OccupancyBev | None  # None for models without an occupancy source

    def ground_truth(self) -> np.ndarray | None:
        """LiDAR boxes of the frame's label_2 objects (DontCare left out), None without a label file."""
        if self.frame.label is None:
            return None
        gt = read_label(self.frame.label, with_score=False)
        gt = gt.select(np.array([n in OBJECT_CLASSES for n in gt.names], bool))
        return camera_to_lidar_boxes(gt.location, gt.dimensions, gt.rotation_y, self.frame.calib)


def _occupancy_bev(cartesian, b: int, point_range: Sequence[float]) -> OccupancyBev:
    _, n_y, n_x = cartesian.spatial_shape
    mine = cartesian.indices[:, 0] == b
    prob = cartesian.features[mine, 0].detach().float().cpu().numpy()
    idx = cartesian.indices[mine].long().cpu().numpy()
    flat = np.full(n_y * n_x, -1.0, np.float32)
    np.maximum.at(flat, idx[:, 2] * n_x + idx[:, 3], prob)
    bev = flat.reshape(n_y, n_x)
    bev[bev < 0] = np.nan
    return OccupancyBev(bev, (point_range[0], point_range[3], point_range[1], point_range[4]))


@torch.no_grad()
def detect_frames(model: BtcDet, frames: Sequence[ScanFrame], device: str = "cpu", batch_size: int = 1,
                  progress: bool = False, workers: int = 0) -> Iterator[FrameDetections]:
    """Detections per frame, in order, batched like run_inference (`workers`: sample_batches)."""
    model.eval()
    config = model.config
    classes = tuple(config.data.classes)
    dataset = ScanDataset(frames, config)
    # a with-block: an error inside the loop must end the bar's line before the CLI prints its one line
    with tqdm(sample_batches(dataset, batch_size, device, workers), total=math.ceil(len(dataset) / batch_size),
              desc="detect", unit="batch", disable=not progress) as bar:
        for start, samples, batch in bar:
            with autocast(config.precision, device):
                output = float_outputs(model(batch))
            for k, (sample, det) in enumerate(zip(samples, model.detect(output))):
                frame = dataset.scans[start + k]
                occupancy = None if output.occupancy_cartesian is None else \
                    _occupancy_bev(output.occupancy_cartesian, k, config.data.point_cloud_range)
                yield FrameDetections(
                    frame, sample.points, det.boxes.detach().cpu().double().numpy(),
                    [classes[int(c) - 1] for c in det.labels.cpu()], det.scores.detach().cpu().double().numpy(),
                    detections_to_labels(det, classes, frame.calib, frame.image_size), occupancy)


_BOX_FIELDS = ("x", "y", "z", "l", "w", "h", "yaw")
_CAMERA_FIELDS = ("alpha", "bbox_left", "bbox_top", "bbox_right", "bbox_bottom", "height", "width", "length",
                  "cam_x", "cam_y", "cam_z", "rotation_y")


def detections_table(results: Sequence[FrameDetections], checkpoint: str | Path) -> pa.Table:
    """One row per detection: frame_id, class, score, the LiDAR box and the KITTI camera fields. The metadata
    lists every frame, so frames without detections are told apart from frames never processed."""
    cols: dict[str, list] = {"frame_id": [], "class": [], "score": []}
    cols.update({name: [] for name in _BOX_FIELDS + _CAMERA_FIELDS})
    for r in results:
        lab = r.labels
        camera = np.column_stack([lab.alpha, lab.bbox, lab.dimensions, lab.location, lab.rotation_y]) \
            if len(lab) else np.zeros((0, len(_CAMERA_FIELDS)))
        cols["frame_id"] += [r.frame.frame_id] * len(r.names)
        cols["class"] += r.names
        cols["score"] += r.scores.tolist()
        for j, name in enumerate(_BOX_FIELDS):
            cols[name] += r.boxes[:, j].tolist()
        for j, name in enumerate(_CAMERA_FIELDS):
            cols[name] += camera[:, j].tolist()
    arrays = {k: pa.array(v, pa.string() if k in ("frame_id", "class") else pa.float64()) for k, v in cols.items()}
    return with_metadata(pa.table(arrays), {
        "schema": DETECTIONS_SCHEMA, "checkpoint": str(checkpoint),
        "frame_ids": [r.frame.frame_id for r in results],
        "box_frame": "LiDAR centre (x, y, z, l, w, h, yaw); camera fields as in KITTI label_2 (docs/conventions.md)"})


@dataclass
class DetectSummary:
    frames: int
    detections: int
    out_dir: Path | None
    parquet: Path | None

    def format(self) -> str:
        where = [str(p) for p in (self.out_dir, self.parquet) if p is not None]
        return f"{self.detections} detections in {self.frames} frames -> {', '.join(where)}\n"


def run_detect(checkpoint: str | Path, frames: Sequence[ScanFrame], out_dir: str | Path | None = None,
               parquet: str | Path | None = None, device: str = "cpu", batch_size: int = 1,
               progress: bool = False, workers: int = 0) -> DetectSummary:
    """btc-detect: OUT/<frame>.txt for every frame (empty when nothing was found), committed together, and
    optionally all detections as one Parquet table."""
    if out_dir is None and parquet is None:
        raise ValueError("run_detect needs out_dir or parquet")
    inputs = [Path(checkpoint), *frame_inputs(frames)]
    check_output_files([parquet], inputs)
    model = model_from_checkpoint(checkpoint, device)
    results = []
    with contextlib.ExitStack() as stack:
        stage = stack.enter_context(OutputStage(out_dir, inputs=inputs)) if out_dir is not None else None
        for det in detect_frames(model, frames, device, batch_size, progress, workers):
            if stage is not None:
                write_label(stage.file(Path(out_dir) / f"{det.frame.frame_id}.txt"), det.labels)
            # The table needs the boxes only; holding every scan until the end would cost gigabytes.
            results.append(dataclasses.replace(det, points=det.points[:0], occupancy=None))
        if parquet is not None:
            write_table(detections_table(results, checkpoint), stack.enter_context(atomic_path(parquet)))
    return DetectSummary(len(results), sum(len(r.names) for r in results),
                         Path(out_dir) if out_dir is not None else None, Path(parquet) if parquet is not None else None)


VIEWS = ("bev", "camera", "occlusion")


@dataclass(frozen=True)
class OcclusionView:
    """btc-viz's occlusion figure: the frames' split in a GT database (objects, their shapes from
    `sources.shapes_dir`, an assemble-shapes output, or own + mirrored points without one), how many objects per
    frame, and the P(O_S) at which Omega's voxel counts as occupied."""

    sources: DataSources
    objects: int = 3
    threshold: float = 0.5


@torch.no_grad()
def _draw_occlusion(model: BtcDet, dataset: BtcDataset, index: int, view: OcclusionView, device: str, path: Path):
    """The occlusion figure of the dataset's frame `index`: the test-time sample's R_OC / R_SM and Omega's
    P(O_S) on it (models without Omega on spherical voxels draw no prediction)."""
    sample, scene = dataset[index], dataset.scene(index)
    grid = dataset.spherical_grid
    probability = None
    if isinstance(model.occupancy_source, SphericalOmega):
        with autocast(model.config.precision, device):
            logits = model.occupancy(collate([sample]).to(device)).logits
        prob = torch.sigmoid(logits.features[:, 0].float()).cpu().numpy()
        idx = logits.indices.long().cpu().numpy()  # (b, i_theta, i_phi, i_r)
        probability = dense_probability(idx[:, [3, 2, 1]], prob, grid)
    objects = object_occlusions(scene.points, scene.boxes, scene.names, scene.shapes, scene.shape_num_own,
                                sample.regions, probability, view.threshold, view.objects)
    classes = ", ".join(dataset.classes)
    which = "the object" if len(objects) == 1 else f"the {len(objects)} objects"
    return occlusion_figure(path, objects, grid, view.threshold, missing=f"no {classes} objects in this frame",
                            title=f"frame {scene.frame_id}: occlusion of {which} with most points\n"
                                  "bird's-eye view, LiDAR frame")


def visualize_frames(model: BtcDet | None, frames: Sequence[ScanFrame], out_dir: str | Path,
                     pr_curves: PrCurves | None = None, device: str = "cpu", batch_size: int = 1,
                     progress: bool = False, inputs: Sequence[str | Path] = (), views: Sequence[str] = VIEWS[:2],
                     min_score: float | None = None, occlusion: OcclusionView | None = None) -> list[Path]:
    """btc-viz: per frame, of `views`, OUT/<frame>_bev.png, OUT/<frame>_camera.png where image_2 exists and
    OUT/<frame>_occlusion.png (which needs `occlusion`); OUT/pr_curves.png with `pr_curves`; committed together.
    The bird's-eye and camera views leave out boxes scoring below `min_score` (None: the model's
    model.roi.score_threshold). `model` may be None when there are no frames. Returns the files written."""
    out_dir = Path(out_dir)
    unknown = set(views) - set(VIEWS)
    if unknown or ("occlusion" in views and occlusion is None):
        raise ValueError(f"views must be of {VIEWS}, the occlusion view with an OcclusionView; got {views}")
    written = []
    tables = [p for p in (occlusion.sources.gtdb_dir, occlusion.sources.shapes_dir) if p is not None] \
        if occlusion is not None else []
    with OutputStage(out_dir, inputs=[*inputs, *frame_inputs(frames), *tables]) as stage:
        if pr_curves is not None:
            written.append(out_dir / "pr_curves.png")
            write_curves_png(stage.file(written[-1]), pr_curves)
        if {"bev", "camera"} & set(views) and frames:
            threshold = model.config.model.roi.score_threshold if min_score is None else min_score
            for det in detect_frames(model, frames, device, batch_size, progress):
                fid, gt = det.frame.frame_id, det.ground_truth()
                shown = det.scores >= threshold
                boxes, scores = det.boxes[shown], det.scores[shown]
                if "bev" in views:
                    written.append(out_dir / f"{fid}_bev.png")
                    occ = det.occupancy
                    fig, _ = bev_figure(written[-1], det.points, model.config.data.point_cloud_range, boxes, scores,
                                        gt, None if occ is None else occ.probability,
                                        None if occ is None else occ.extent, title=f"frame {fid}: bird's-eye view")
                    save_png(fig, stage.file(written[-1]))
                if "camera" in views and det.frame.image is not None:
                    written.append(out_dir / f"{fid}_camera.png")
                    fig, _ = camera_figure(written[-1], read_image(det.frame.image), det.frame.calib, boxes, scores,
                                           gt, title=f"frame {fid}: camera 2")
                    save_png(fig, stage.file(written[-1]))
        if occlusion is not None and "occlusion" in views and frames:
            dataset = dataset_from_config(model.config, occlusion.sources, training=False)
            index = {fid: i for i, fid in enumerate(dataset.frame_ids())}
            for frame in frames:
                if frame.frame_id not in index:
                    raise InputError(occlusion.sources.gtdb_dir, f"holds no frame {frame.frame_id} in split "
                                                                 f"{occlusion.sources.split} (from {frame.scan})")
                written.append(out_dir / f"{frame.frame_id}_occlusion.png")
                fig, _ = _draw_occlusion(model, dataset, index[frame.frame_id], occlusion, device, written[-1])
                save_png(fig, stage.file(written[-1]))
    return written
