"""A torch Dataset over the Parquet tables and the scans (KITTI velodyne files or a Waymo gtdb's points store,
btc_prep/scans.py): scenes, augmentation, labels, voxels.

Order of the training transforms, and why:
1. load the scan, keep field-of-view points (the camera image bounds KITTI's labels; Waymo is labelled all
   around, so its scenes are read 360 degrees and have no calib);
2. GT sampling: database objects pasted where they were observed, hiding and hidden correctly;
3. random flip about the x axis and random scaling (both keep the sensor at the origin);
4. occupancy labels and spherical voxels computed now, in the sensor's frame before rotation, so the
   spherical grid's azimuth range stays aligned with the camera's field of view (reference notes sec. 2.1,
   ../shared/reference/original_implementation_notes.md);
5. random rotation about the sensor; the angle is returned so spherical voxel centres can be rotated into
   the detection frame (the R_OC / R_SM of a rotated scan are the rotated regions);
6. boxes whose centre left the detection range are dropped; Cartesian voxelization.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import torch

from btc_prep.errors import InputError
from btc_prep.gtdb import GtdbSplit, lidar_boxes, object_mirrored, object_points, open_split
from btc_prep.kitti import CALIB_KEYS, Calib, calib_from_values, fov_mask
from btc_prep.labels import LabelConfig, OccupancyLabels, compute_labels
from btc_prep.parquet_io import flat_list_column
from btc_prep.provenance import read_shapes
from btc_prep.scans import scan_source
from btc_prep.spherical import Regions, SphericalGrid, SphericalVoxels, compute_regions
from btc_prep.spherical import voxelize as spherical_voxelize

from .augment import (GlobalAugConfig, ObjectBank, SamplerConfig, random_flip_and_scale, random_rotation,
                      sample_ground_truth)
from .scene import Scene
from .voxelize import VoxelGrid, Voxels, voxelize


@dataclass(frozen=True)
class DataSources:
    """Where a split's files are: the KITTI-layout root, the GT database and (optionally) the shapes.

    data_root: the KITTI root the velodyne scans are under; a Waymo gtdb holds its scans, so None there (or
    the gtdb folder itself, btc_prep.scans.scan_source).
    """

    data_root: Path | None
    gtdb_dir: Path
    split: str
    shapes_dir: Path | None = None


@dataclass
class FrameSample:
    """One prepared frame. Spherical voxels and occupancy labels are in the pre-rotation sensor frame."""

    frame_id: str
    points: np.ndarray  # (N, 4) float32, detection frame
    voxels: Voxels  # Cartesian voxels of `points`
    boxes: np.ndarray  # (M, 7) float32, detection frame
    labels: np.ndarray  # (M,) int64, 1-based index into the detector's classes
    spherical: SphericalVoxels
    regions: Regions  # R_OC and R_SM, computed from the points alone (valid at test time)
    occupancy: OccupancyLabels | None  # None when labels are not requested (inference)
    rotation: float  # radians; detection frame = rotate(pre-rotation frame, rotation)
    calib: Calib | None  # None for datasets without a camera calib (Waymo)


def _shape_lookup(tables: list[pa.Table]) -> dict[tuple[str, int], tuple[np.ndarray, int]]:
    out = {}
    for table in tables:
        values, offsets = flat_list_column(table, "points", 3)
        frames = table.column("frame_id").to_pylist()
        indices = table.column("object_index").to_pylist()
        num_own = table.column("num_own").to_numpy()
        for i, key in enumerate(zip(frames, indices)):
            out[key] = (values[offsets[i]:offsets[i + 1]], int(num_own[i]))
    return out


class _ObjectTable:
    """An objects table with S-bar per object (from the shapes table, or own + mirrored points)."""

    def __init__(self, objects: pa.Table, shapes: dict[tuple[str, int], tuple[np.ndarray, int]]):
        self.table = objects
        self.frame_ids = objects.column("frame_id").to_pylist()
        self.object_index = objects.column("object_index").to_pylist()
        self.names = objects.column("class").to_pylist()
        self.boxes = lidar_boxes(objects)
        self.num_points = objects.column("num_points").to_numpy()
        self.difficulty = objects.column("difficulty").to_numpy()
        self.shapes = shapes

    def shape(self, i: int) -> tuple[np.ndarray, int]:
        key = (self.frame_ids[i], self.object_index[i])
        if key in self.shapes:
            return self.shapes[key]
        own = np.concatenate([object_points(self.table, i), object_mirrored(self.table, i)])[:, :3]
        return own, len(own)

    def rows_of_frame(self) -> dict[str, list[int]]:
        out: dict[str, list[int]] = {}
        for i, fid in enumerate(self.frame_ids):
            out.setdefault(fid, []).append(i)
        return out


def _read_objects(sources: DataSources, gtdb: GtdbSplit) -> _ObjectTable:
    """The objects of a split with their shapes; the shapes table must come from this very objects table."""
    shapes_path = Path(sources.shapes_dir) / f"shapes_{gtdb.split}.parquet" if sources.shapes_dir else None
    shapes = _shape_lookup([read_shapes(shapes_path, gtdb.fingerprint, gtdb.objects_path)]) if shapes_path else {}
    return _ObjectTable(gtdb.objects, shapes)


def build_object_bank(sources: DataSources, classes: tuple[str, ...], sampler: SamplerConfig,
                      train_split: str = "train") -> ObjectBank:
    """The GT-sampling database: objects of the training split only (never the split being evaluated)."""
    table = _read_objects(sources, open_split(sources.gtdb_dir, train_split))
    rows = [i for i, n in enumerate(table.names) if n in classes and table.num_points[i] >= sampler.min_points]
    shapes = [table.shape(i) for i in rows]
    return ObjectBank(
        names=[table.names[i] for i in rows], boxes=table.boxes[rows],
        points=[object_points(table.table, i) for i in rows],
        shapes=[s for s, _ in shapes], shape_num_own=np.array([n for _, n in shapes], np.int64),
        num_points=table.num_points[rows], difficulty=table.difficulty[rows])


class BtcDataset(torch.utils.data.Dataset):
    """Frames of one split. With `training`, GT sampling and global augmentations are applied.

    Randomness: sample i of epoch e uses numpy Generator([seed, e, i]), so results do not depend on the
    number of DataLoader workers or on the order in which they run.
    """

    def __init__(self, sources: DataSources, classes: tuple[str, ...], grid: VoxelGrid,
                 spherical_grid: SphericalGrid = SphericalGrid(), label_config: LabelConfig = LabelConfig(),
                 training: bool = False, sampler: SamplerConfig | None = SamplerConfig(),
                 global_aug: GlobalAugConfig | None = GlobalAugConfig(), with_labels: bool = True, seed: int = 0,
                 fov_only: bool = True, dataset: str = "kitti"):
        self.sources = sources
        self._set_transforms(classes, grid, spherical_grid, label_config, training, sampler, global_aug, with_labels,
                             seed, fov_only, dataset)
        gtdb = open_split(sources.gtdb_dir, sources.split)
        if gtdb.dataset != dataset:
            raise InputError(gtdb.frames_path, f"holds {gtdb.dataset} frames, but the config is for {dataset} "
                                               f"(data.dataset); use a {gtdb.dataset} config")
        self.scan_source = scan_source(gtdb, sources.data_root)
        self.scan_records = self.scan_source.records(gtdb)
        # Checked once here, not per read: an error raised inside a DataLoader worker reaches the user as a
        # traceback, and every scan is read in the first epoch anyway.
        self.scan_source.verify_all(self.scan_records)
        self.frames = gtdb.frames.to_pylist()
        # Checked here for the reason the scans are: an error inside a DataLoader worker is a traceback.
        self._calibs = [calib_from_values(gtdb.frames_path, {k: f[k] for k in CALIB_KEYS if k in f}, frame=f["frame_id"])
                        if "P2" in f else None for f in self.frames]
        self.objects = _read_objects(sources, gtdb)
        self._rows = self.objects.rows_of_frame()
        self.bank = build_object_bank(sources, self.classes, self.sampler, gtdb.train_split) if self.sampler \
            else None

    def _set_transforms(self, classes: tuple[str, ...], grid: VoxelGrid, spherical_grid: SphericalGrid,
                        label_config: LabelConfig, training: bool, sampler: SamplerConfig | None,
                        global_aug: GlobalAugConfig | None, with_labels: bool, seed: int, fov_only: bool,
                        dataset: str = "kitti") -> None:
        """What __getitem__ applies to a frame; apart from where frames come from (detect.ScanDataset)."""
        self.dataset = dataset
        self.classes = tuple(classes)
        self.grid = grid
        self.spherical_grid = spherical_grid
        self.label_config = label_config
        self.training = training
        self.sampler = sampler if training else None
        self.global_aug = global_aug if training else None
        self.with_labels = with_labels
        self.seed = seed
        self.fov_only = fov_only
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.frames)

    def frame_ids(self) -> list[str]:
        return [f["frame_id"] for f in self.frames]

    def calib(self, index: int) -> Calib | None:
        return self._calibs[index]

    def scene(self, index: int) -> Scene:
        """The stored frame as a Scene: its points (with fov_only, those in the camera image) and the objects
        of the detector's classes."""
        f = self.frames[index]
        calib = self.calib(index)
        points = self.scan_source.read(self.scan_records[index], verify=False)
        if self.fov_only:
            points = points[fov_mask(points, calib, (f["image_width"], f["image_height"]))]
        rows = [i for i in self._rows.get(f["frame_id"], []) if self.objects.names[i] in self.classes]
        shapes = [self.objects.shape(i) for i in rows]
        return Scene(f["frame_id"], points, self.objects.boxes[rows], [self.objects.names[i] for i in rows],
                     [s.astype(np.float32) for s, _ in shapes], np.array([n for _, n in shapes], np.int64))

    def __getitem__(self, index: int) -> FrameSample:
        rng = np.random.default_rng([self.seed, self.epoch, index])
        f = self.frames[index]
        calib = self.calib(index)
        scene = self.scene(index)
        if self.sampler is not None and self.bank is not None:
            scene = sample_ground_truth(scene, self.bank, self.sampler, rng)
            if self.fov_only:  # pasted objects come from other frames: keep only what this camera sees
                scene.points = scene.points[fov_mask(scene.points, calib, (f["image_width"], f["image_height"]))]
        if self.global_aug is not None:
            scene = random_flip_and_scale(scene, self.global_aug, rng)
        spherical = spherical_voxelize(scene.points, self.spherical_grid)
        if self.with_labels:
            occupancy = compute_labels(scene.points, scene.boxes, scene.shapes, scene.shape_num_own,
                                       self.spherical_grid, self.label_config)
            regions = occupancy.region()
        else:
            occupancy = None
            regions = compute_regions(scene.points, self.spherical_grid, self.label_config.region)
        if self.global_aug is not None:
            scene = random_rotation(scene, self.global_aug, rng)

        lo, hi = np.array(self.grid.point_range[:3]), np.array(self.grid.point_range[3:])
        inside = ((scene.boxes[:, :3] >= lo) & (scene.boxes[:, :3] < hi)).all(axis=1) if len(scene.boxes) else \
            np.zeros(0, bool)
        labels = np.array([self.classes.index(n) + 1 for n in scene.names], np.int64)
        return FrameSample(
            frame_id=scene.frame_id, points=scene.points, voxels=voxelize(scene.points, self.grid),
            boxes=scene.boxes[inside].astype(np.float32), labels=labels[inside], spherical=spherical,
            regions=regions, occupancy=occupancy, rotation=scene.rotation, calib=calib)
