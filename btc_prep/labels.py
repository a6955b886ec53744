"""Occupancy labels O_S-bar and loss weights w_v (paper Sec. 3.1, Eq. 7-8), on the fly and baked.

`compute_labels` is the one function for both uses: `btc-prep bake-labels` calls it on the stored scans, the
detector's data pipeline calls it on augmented scenes. It takes the scan (LiDAR frame), the boxes and each
object's assembled shape S-bar in its canonical box frame, and returns a sparse `OccupancyLabels`. The exact
definitions (which voxels are listed, positive, delta-weighted) are in docs/occupancy.md.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from . import __version__
from .errors import InputError
from .geometry import from_canonical
from .gtdb import open_split
from .jit import njit
from .kitti import DETECTION_CLASSES, require_object_classes
from .parquet_io import METADATA_KEY, flat_list_column, list_column, read_table, table_metadata, table_writer
from .provenance import ScanRecord, read_shapes, table_fingerprint
from .scans import ScanSource, scan_source
from .runtime import OutputStage, map_frames
from .spherical import (OCCLUDED, OCCUPIED, SIGNAL_MISS, RegionConfig, Regions, SphericalGrid, mark_box_voxels,
                        regions_from_indices, voxel_indices, voxel_of)

# Flag bits of a labelled voxel, on top of the region bits OCCLUDED (1), SIGNAL_MISS (2), OCCUPIED (4).
IN_BOX = np.uint8(8)      # voxel centre inside a GT box (faces inclusive)
OWN = np.uint8(16)        # holds a point of an object's own (+ mirrored) part of S-bar (index < num_own)
BORROWED = np.uint8(32)   # holds a borrowed point of S-bar (index >= num_own)
OBSERVED = np.uint8(64)   # holds a scan point that lies inside a GT box: the object's observed surface
REGION = OCCLUDED | SIGNAL_MISS

DELTA_MODES = ("shape_miss", "borrowed", "code")


@dataclass(frozen=True)
class LabelConfig:
    """Labelling parameters.

    delta: the weight w_v of Eq. 8 in the regions of shape miss (paper: 0.2).
    delta_mode: which region voxels get delta (all others in R_OC u R_SM get 1):
        "shape_miss" (default, the paper's reading): voxels whose centre is inside a GT box or that hold S-bar
            points, minus the voxels holding the object's observed scan points; i.e. the part of an object's
            extent that the scan does not show, where both O=1 (borrowed / mirrored points) and O=0 (gaps of
            the template) are guesses.
        "borrowed": only the positives that come from borrowed points alone (no own / mirrored point, not
            observed).
        "code": the released code: negatives whose voxel centre is inside a GT box.
    region: how R_OC and R_SM are formed (spherical.RegionConfig).
    """

    delta: float = 0.2
    delta_mode: str = "shape_miss"
    region: RegionConfig = field(default_factory=RegionConfig)

    def __post_init__(self) -> None:
        if self.delta_mode not in DELTA_MODES:
            raise ValueError(f"delta_mode {self.delta_mode!r}; expected one of {DELTA_MODES}")
        if not 0.0 <= self.delta <= 1.0:
            raise ValueError(f"delta must be in [0, 1], got {self.delta}")

    def to_json(self) -> dict:
        return {"delta": self.delta, "delta_mode": self.delta_mode, "region": self.region.to_json()}

    @staticmethod
    def from_json(d: dict) -> LabelConfig:
        return LabelConfig(delta=float(d["delta"]), delta_mode=d["delta_mode"],
                           region=RegionConfig.from_json(d["region"]))


@dataclass
class OccupancyLabels:
    """Sparse occupancy targets of one scene.

    Listed voxels (sorted by linear key): every occupied voxel, and every voxel of R_OC u R_SM that is inside
    a box, holds S-bar points or holds observed object points. Every other voxel of R_OC u R_SM has label 0
    and weight 1. Occupied voxels that the optional region filters removed are listed with weight 0 (they are
    kept so that the region can be rebuilt from the records).
    """

    grid: SphericalGrid
    config: LabelConfig
    coords: np.ndarray   # (K, 3) int16 (i_r, i_phi, i_theta)
    flags: np.ndarray    # (K,) uint8 bit set: OCCLUDED, SIGNAL_MISS, OCCUPIED, IN_BOX, OWN, BORROWED, OBSERVED
    label: np.ndarray    # (K,) uint8 O_S-bar (1: in R_OC u R_SM and holds S-bar points)
    weight: np.ndarray   # (K,) float32 w_v
    regions: Regions | None = field(default=None, compare=False, repr=False)

    def region(self) -> Regions:
        """R_OC and R_SM (rebuilt from the occupied voxels when not kept from the computation)."""
        if self.regions is None:
            occ = self.coords[(self.flags & OCCUPIED) != 0].astype(np.int32)
            self.regions = regions_from_indices(occ, self.grid, self.config.region)
        return self.regions

    def dense(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Dense (n_r, n_phi, n_theta) (region bool, label uint8, weight float32) for the loss of Eq. 7."""
        mask = self.region().mask
        label = np.zeros(self.grid.shape, dtype=np.uint8)
        weight = mask.astype(np.float32)
        c = self.coords.astype(np.intp)
        label[c[:, 0], c[:, 1], c[:, 2]] = self.label
        weight[c[:, 0], c[:, 1], c[:, 2]] = self.weight
        return mask, label, weight


def label_and_weight(flags: np.ndarray, config: LabelConfig) -> tuple[np.ndarray, np.ndarray]:
    """(label uint8, weight float32) of listed voxels from their flags (the rules of LabelConfig)."""
    flags = np.asarray(flags, dtype=np.uint8)
    in_region = (flags & REGION) != 0
    positive = in_region & ((flags & (OWN | BORROWED)) != 0)
    if config.delta_mode == "shape_miss":
        soft = ((flags & (IN_BOX | OWN | BORROWED)) != 0) & ((flags & OBSERVED) == 0)
    elif config.delta_mode == "borrowed":
        soft = ((flags & BORROWED) != 0) & ((flags & (OWN | OBSERVED)) == 0)
    else:
        soft = ~positive & ((flags & IN_BOX) != 0)
    weight = np.where(in_region, np.where(soft, np.float32(config.delta), np.float32(1.0)), np.float32(0.0))
    return positive.astype(np.uint8), weight.astype(np.float32)


# ----------------------------------------------------------------------------------------------
# the numba path
@njit()
def _mark_objects(points: np.ndarray, idx: np.ndarray, boxes: np.ndarray, shape_pts: np.ndarray,
                  offsets: np.ndarray, num_own: np.ndarray, params, flags: np.ndarray) -> None:
    n_boxes = boxes.shape[0]
    cos_yaw = np.cos(boxes[:, 6])
    sin_yaw = np.sin(boxes[:, 6])
    radius_sq = (boxes[:, 3] ** 2 + boxes[:, 4] ** 2) / 4.0
    # observed object surfaces: grid points that lie in a box (same face-inclusive test as geometry.points_in_boxes)
    for i in range(points.shape[0]):
        if idx[i, 0] < 0:
            continue
        px, py, pz = float(points[i, 0]), float(points[i, 1]), float(points[i, 2])
        for j in range(n_boxes):
            dx = px - boxes[j, 0]
            dy = py - boxes[j, 1]
            if dx * dx + dy * dy > radius_sq[j]:
                continue
            if abs(pz - boxes[j, 2]) > boxes[j, 5] / 2.0:
                continue
            lx = dx * cos_yaw[j] + dy * sin_yaw[j]
            ly = -dx * sin_yaw[j] + dy * cos_yaw[j]
            if abs(lx) <= boxes[j, 3] / 2.0 and abs(ly) <= boxes[j, 4] / 2.0:
                flags[idx[i, 0], idx[i, 1], idx[i, 2]] |= 64
                break
    # S-bar placed at each box: canonical -> LiDAR (rotate by yaw, translate to the centre)
    for j in range(n_boxes):
        c, s = cos_yaw[j], sin_yaw[j]
        for k in range(offsets[j], offsets[j + 1]):
            lx, ly, lz = shape_pts[k, 0], shape_pts[k, 1], shape_pts[k, 2]
            x = lx * c - ly * s + boxes[j, 0]
            y = lx * s + ly * c + boxes[j, 1]
            z = lz + boxes[j, 2]
            ir, ip, it = voxel_of(x, y, z, params)
            if ir < 0:
                continue
            flags[ir, ip, it] |= 16 if k - offsets[j] < num_own[j] else 32
@njit()
def _collect(flags: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Listed voxels in linear-key order: occupied, or in the region with any of IN_BOX..OBSERVED."""
    _, n_phi, n_theta = flags.shape
    flat = flags.reshape(-1)
    found = np.empty(flat.size, dtype=np.int32)  # uninitialised scratch; only the first k entries are used
    k = 0
    for i in range(flat.size):
        f = flat[i]
        if (f & 4) or ((f & 3) and f >= 8):
            found[k] = i
            k += 1
    coords = np.empty((k, 3), dtype=np.int16)
    out = np.empty(k, dtype=np.uint8)
    for j in range(k):
        i = found[j]
        coords[j, 0] = i // (n_phi * n_theta)
        coords[j, 1] = (i // n_theta) % n_phi
        coords[j, 2] = i % n_theta
        out[j] = flat[i]
    return coords, out


def pack_shapes(shapes: Sequence[np.ndarray], num_own: Sequence[int] | np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """List of (K_i, >=3) canonical shapes -> (points (sum K_i, 3) float64, offsets (M+1,) int64, num_own int64)."""
    num_own = np.asarray(num_own, dtype=np.int64).reshape(-1)
    if len(shapes) != len(num_own):
        raise ValueError(f"{len(shapes)} shapes but {len(num_own)} num_own values")
    sizes = np.array([len(s) for s in shapes], dtype=np.int64)
    if np.any(num_own < 0) or np.any(num_own > sizes):
        raise ValueError("num_own must be in [0, len(shape)] for every object")
    offsets = np.zeros(len(shapes) + 1, dtype=np.int64)
    np.cumsum(sizes, out=offsets[1:])
    parts = [np.zeros((0, 3)) if np.asarray(s).size == 0 else np.asarray(s, dtype=np.float64)[:, :3] for s in shapes]
    pts = np.concatenate(parts) if parts else np.zeros((0, 3))
    return np.ascontiguousarray(pts, dtype=np.float64), offsets, num_own


def _check_inputs(points: np.ndarray, boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] < 3:
        raise ValueError(f"points must be (N, >=3), got {points.shape}")
    boxes = np.ascontiguousarray(np.asarray(boxes, dtype=np.float64).reshape(-1, 7))
    return points, boxes


def compute_labels(points: np.ndarray, boxes: np.ndarray, shapes: Sequence[np.ndarray],
                   num_own: Sequence[int] | np.ndarray, grid: SphericalGrid = SphericalGrid(),
                   config: LabelConfig = LabelConfig()) -> OccupancyLabels:
    """Occupancy labels of one scene.

    points: (N, >=3) scan in the LiDAR frame (sensor at the origin); points outside the grid are ignored.
    boxes: (M, 7) LiDAR boxes (x, y, z centre, l, w, h, yaw) of the labelled objects.
    shapes: M arrays (K_i, >=3) of S-bar in each object's canonical box frame; its first num_own[i] points are
        the object's own (+ mirrored) points, the rest borrowed. After augmenting a scene, transform the
        canonical shapes with it (a world flip negates canonical y, a world scaling scales them).
    """
    points, boxes = _check_inputs(points, boxes)
    if len(shapes) != len(boxes):
        raise ValueError(f"{len(shapes)} shapes for {len(boxes)} boxes")
    shape_pts, offsets, own = pack_shapes(shapes, num_own)
    if points.dtype not in (np.float32, np.float64):
        points = points.astype(np.float64)
    idx = voxel_indices(points, grid)
    regions = regions_from_indices(idx, grid, config.region)
    flags = regions.flags.copy()
    if len(boxes):
        _mark_objects(points, idx, boxes, shape_pts, offsets, own, grid.params, flags)
        mark_box_voxels(boxes, grid, flags, IN_BOX)
    coords, vflags = _collect(flags)
    label, weight = label_and_weight(vflags, config)
    return OccupancyLabels(grid=grid, config=config, coords=coords, flags=vflags, label=label, weight=weight,
                           regions=regions)


# ----------------------------------------------------------------------------------------------
# scene inputs from the GT database (+ shapes table) and baking to Parquet
LABELS_SCHEMA = "btcdet.labels/1"


@dataclass
class SceneTask:
    """What one frame's labels need, apart from the scan itself."""

    frame_id: str
    velodyne_path: Path        # the file the scan is in (a velodyne file, or a Waymo segment's points store)
    scan: ScanRecord           # what the gtdb recorded of the scan, checked before it is used
    scans: ScanSource          # where it is read from (named when the scan does not match)
    boxes: np.ndarray          # (M, 7)
    names: list[str]
    object_index: np.ndarray   # (M,) int32
    shapes: list[np.ndarray]   # M canonical (K_i, 3)
    num_own: np.ndarray        # (M,) int64
    from_shapes_table: np.ndarray  # (M,) bool: S-bar from the shapes table, else the own + mirrored fallback

    def read_scan(self) -> np.ndarray:
        return self.scans.read(self.scan)


class SceneSource:
    """Frames, objects and (optionally) assembled shapes of one split, read by the Parquet schemas.

    Objects of `classes` (default: the dataset's DETECTION_CLASSES) are labelled; an object without a shapes-table row (or with no shapes table) uses its
    own points plus its mirrored points from the objects table as S-bar.
    """

    def __init__(self, data_root: str | Path | None, gtdb_dir: str | Path, split: str,
                 shapes_dir: str | Path | None = None, classes: tuple[str, ...] | None = None):
        self.gtdb = open_split(gtdb_dir, split)
        self.scan_source = scan_source(self.gtdb, data_root)
        frames, objects = self.gtdb.frames, self.gtdb.objects
        _require_columns(self.gtdb.objects_path, objects, ("frame_id", "object_index", "class", "points", "mirrored",
                                                           "box_x", "box_y", "box_z", "box_l", "box_w", "box_h",
                                                           "box_yaw"))
        self.frame_ids = frames.column("frame_id").to_pylist()
        self.scans = {rec.frame_id: rec for rec in self.scan_source.records(self.gtdb)}
        self.scan_source.check(list(self.scans.values()))
        # label / calib paths (relative to the data root) for commands that copy a split
        self.frame_files = {name: dict(zip(self.frame_ids, frames.column(f"{name}_path").to_pylist()))
                            for name in ("label", "calib") if f"{name}_path" in frames.column_names}
        classes = DETECTION_CLASSES[self.gtdb.dataset] if classes is None else classes
        require_object_classes(classes, self.gtdb.objects_path, self.gtdb.dataset)
        names = objects.column("class").to_pylist()
        keep = np.array([n in classes for n in names], dtype=bool)
        self.classes = classes
        obj_frames = np.array(objects.column("frame_id").to_pylist(), dtype=object)
        self._rows: dict[str, list[int]] = {}
        for i in np.flatnonzero(keep):
            self._rows.setdefault(obj_frames[i], []).append(int(i))
        self._names = names
        self._index = objects.column("object_index").to_numpy().astype(np.int32)
        self._boxes = np.stack([objects.column(c).to_numpy() for c in
                                ("box_x", "box_y", "box_z", "box_l", "box_w", "box_h", "box_yaw")], axis=1) \
            if objects.num_rows else np.zeros((0, 7))
        self._own, self._own_off = flat_list_column(objects, "points", 4)
        self._mir, self._mir_off = flat_list_column(objects, "mirrored", 4)
        self._shapes: dict[tuple[str, int], tuple[np.ndarray, int]] = {}
        self.shapes_path: Path | None = None
        self.shapes_fingerprint: str | None = None
        if shapes_dir is not None:
            self.shapes_path = Path(shapes_dir) / f"shapes_{split}.parquet"
            self._read_shapes(self.shapes_path)

    def input_paths(self) -> list[Path]:
        """What commands reading this source must not write into: the scan folders and the tables."""
        tables = list(self.gtdb.paths) + ([self.shapes_path] if self.shapes_path else [])
        return self.scan_source.input_paths(list(self.scans.values())) + tables

    def _read_shapes(self, path: Path) -> None:
        table = read_shapes(path, self.gtdb.fingerprint, self.gtdb.objects_path)
        self.shapes_fingerprint = table_fingerprint(path, table_metadata(path))
        _require_columns(path, table, ("frame_id", "object_index", "num_own", "points"))
        values, offsets = flat_list_column(table, "points", 3) if table.num_rows else (np.zeros((0, 3)), [0])
        lengths = pc.list_value_length(table.column("points")).to_numpy(zero_copy_only=False) \
            if table.num_rows else np.zeros(0, int)
        own = table.column("num_own").to_numpy()
        for i, (fid, oi) in enumerate(zip(table.column("frame_id").to_pylist(),
                                          table.column("object_index").to_pylist())):
            if lengths[i] % 3:
                raise InputError(path, f"row {i} ({fid}, {oi}): {lengths[i]} point values, not a multiple of 3")
            pts = values[offsets[i]:offsets[i + 1]]
            if not 0 <= own[i] <= len(pts):
                raise InputError(path, f"row {i} ({fid}, {oi}): num_own {own[i]} outside [0, {len(pts)}]")
            self._shapes[(fid, int(oi))] = (pts, int(own[i]))

    def __len__(self) -> int:
        return len(self.frame_ids)

    def task(self, i: int) -> SceneTask:
        fid = self.frame_ids[i]
        rows = np.asarray(self._rows.get(fid, []), dtype=np.int64)
        shapes, num_own, from_table = [], [], []
        for r in rows:
            hit = self._shapes.get((fid, int(self._index[r])))
            if hit is None:
                own = self._own[self._own_off[r]:self._own_off[r + 1], :3]
                mir = self._mir[self._mir_off[r]:self._mir_off[r + 1], :3]
                hit = (np.concatenate([own, mir]), len(own) + len(mir))
            shapes.append(hit[0])
            num_own.append(hit[1])
            from_table.append((fid, int(self._index[r])) in self._shapes)
        scan = self.scans[fid]
        return SceneTask(frame_id=fid, velodyne_path=self.scan_source.file(scan), scan=scan, scans=self.scan_source,
                         boxes=self._boxes[rows].reshape(-1, 7), names=[self._names[r] for r in rows],
                         object_index=self._index[rows], shapes=shapes, num_own=np.asarray(num_own, dtype=np.int64),
                         from_shapes_table=np.asarray(from_table, dtype=bool))


def _require_columns(path: Path, table: pa.Table, columns: tuple[str, ...]) -> None:
    missing = [c for c in columns if c not in table.column_names]
    if missing:
        raise InputError(path, f"missing column(s) {missing}")


def task_labels(task: SceneTask, grid: SphericalGrid, config: LabelConfig) -> OccupancyLabels:
    points = task.read_scan()
    return compute_labels(points, task.boxes, task.shapes, task.num_own, grid, config)


_LABELS_ARROW_SCHEMA = pa.schema([
    ("frame_id", pa.string()), ("num_objects", pa.int32()), ("num_occluded", pa.int64()),
    ("num_signal_miss", pa.int64()), ("num_positive", pa.int32()), ("num_delta", pa.int32()),
    ("r", pa.list_(pa.int16())), ("phi", pa.list_(pa.int16())), ("theta", pa.list_(pa.int16())),
    ("flags", pa.list_(pa.uint8())), ("label", pa.list_(pa.uint8())), ("weight", pa.list_(pa.float32())),
])
_FRAMES_PER_ROW_GROUP = 64


def _record(frame_id: str, num_objects: int, labels: OccupancyLabels) -> dict:
    regions = labels.region()
    return {"frame_id": frame_id, "num_objects": num_objects, "num_occluded": regions.num_occluded,
            "num_signal_miss": regions.num_signal_miss, "num_positive": int(labels.label.sum()),
            "num_delta": int(np.count_nonzero((labels.weight != 1.0) & (labels.weight != 0.0))),
            "r": labels.coords[:, 0], "phi": labels.coords[:, 1], "theta": labels.coords[:, 2],
            "flags": labels.flags, "label": labels.label, "weight": labels.weight}


def _records_table(records: list[dict]) -> pa.Table:
    arrays = []
    for f in _LABELS_ARROW_SCHEMA:
        if pa.types.is_list(f.type):
            dtype = f.type.value_type.to_pandas_dtype()
            arrays.append(list_column([np.asarray(r[f.name], dtype=dtype) for r in records], dtype=dtype))
        else:
            arrays.append(pa.array([r[f.name] for r in records], type=f.type))
    return pa.Table.from_arrays(arrays, schema=_LABELS_ARROW_SCHEMA)


@dataclass
class BakeSummary:
    split: str
    frames: int
    path: Path
    listed_voxels: int
    positives: int
    mean_occluded: float
    mean_signal_miss: float
    objects: int
    objects_without_positives: int

    def format(self) -> str:
        return (f"bake-labels {self.split}: {self.frames} frames -> {self.path}\n"
                f"  listed voxels {self.listed_voxels}, positives {self.positives}; per frame |R_OC| "
                f"{self.mean_occluded:.0f}, |R_SM| {self.mean_signal_miss:.0f}\n"
                f"  objects {self.objects}, without positive voxels {self.objects_without_positives}")


def _bake_worker(args: tuple[SceneTask, SphericalGrid, LabelConfig]) -> tuple[dict, int]:
    task, grid, config = args
    labels = task_labels(task, grid, config)
    return _record(task.frame_id, len(task.boxes), labels), _objects_without_positives(task, labels)


def _objects_without_positives(task: SceneTask, labels: OccupancyLabels) -> int:
    """Objects with S-bar points in the grid but no positive voxel holding one of them."""
    positive = np.zeros(labels.grid.shape, dtype=bool)
    c = labels.coords[labels.label == 1].astype(np.intp)
    positive[c[:, 0], c[:, 1], c[:, 2]] = True
    missing = 0
    for box, shape in zip(task.boxes, task.shapes):
        if not len(shape):
            continue
        world = from_canonical(shape, box)
        idx = voxel_indices(world, labels.grid)
        idx = idx[idx[:, 0] >= 0]
        if len(idx) and not positive[idx[:, 0], idx[:, 1], idx[:, 2]].any():
            missing += 1
    return missing


def bake_labels(data_root: str | Path | None, gtdb_dir: str | Path, split: str, out_dir: str | Path,
                shapes_dir: str | Path | None = None, grid: SphericalGrid = SphericalGrid(),
                config: LabelConfig = LabelConfig(), classes: tuple[str, ...] | None = None,
                workers: int = 1, progress: bool = False) -> BakeSummary:
    """Write out_dir/labels_{split}.parquet: one row per frame of the gtdb frames table (same order)."""
    source = SceneSource(data_root, gtdb_dir, split, shapes_dir, classes)
    out_path = Path(out_dir) / f"labels_{split}.parquet"
    meta = {"schema": LABELS_SCHEMA, "table": "labels", "split": split, "grid": grid.to_json(),
            "config": config.to_json(), "classes": list(source.classes),
            "version": __version__,
            # What the labels were made from, by content: paths would make the bytes depend on where the
            # run happened.
            "gtdb_fingerprint": source.gtdb.fingerprint, "shapes_fingerprint": source.shapes_fingerprint}
    schema = _LABELS_ARROW_SCHEMA.with_metadata({METADATA_KEY: json.dumps(meta, sort_keys=True).encode()})
    totals = dict(listed=0, positives=0, occluded=0, sm=0, objects=0, missing=0)
    tasks = [(source.task(i), grid, config) for i in range(len(source))]
    with OutputStage(out_dir, inputs=source.input_paths(), outputs=[out_path]) as stage, \
            table_writer(stage.file(out_path), schema) as writer:
        pending: list[dict] = []
        for record, missing in map_frames(_bake_worker, tasks, workers, desc=f"bake-labels {split}",
                                          progress=progress, chunksize=4):
            pending.append(record)
            totals["listed"] += len(record["r"])
            totals["positives"] += record["num_positive"]
            totals["occluded"] += record["num_occluded"]
            totals["sm"] += record["num_signal_miss"]
            totals["objects"] += record["num_objects"]
            totals["missing"] += missing
            if len(pending) == _FRAMES_PER_ROW_GROUP:
                writer.write_table(_records_table(pending))
                pending.clear()
        if pending or len(source) == 0:
            writer.write_table(_records_table(pending))
    n = max(len(source), 1)
    return BakeSummary(split=split, frames=len(source), path=out_path, listed_voxels=totals["listed"],
                       positives=totals["positives"], mean_occluded=totals["occluded"] / n,
                       mean_signal_miss=totals["sm"] / n, objects=totals["objects"],
                       objects_without_positives=totals["missing"])


def read_labels(path: str | Path) -> pa.Table:
    """A labels table written by bake_labels (schema-checked)."""
    return read_table(path, LABELS_SCHEMA)


def table_config(table: pa.Table) -> tuple[SphericalGrid, LabelConfig]:
    meta = json.loads(table.schema.metadata[METADATA_KEY])
    return SphericalGrid.from_json(meta["grid"]), LabelConfig.from_json(meta["config"])


def table_labels(table: pa.Table, index: int) -> OccupancyLabels:
    """Row `index` of a labels table as OccupancyLabels (regions are rebuilt on first use)."""
    grid, config = table_config(table)
    row = {name: np.asarray(table.column(name)[index].values) for name in ("r", "phi", "theta", "flags",
                                                                            "label", "weight")}
    coords = np.stack([row["r"], row["phi"], row["theta"]], axis=1).astype(np.int16).reshape(-1, 3)
    return OccupancyLabels(grid=grid, config=config, coords=coords, flags=row["flags"].astype(np.uint8),
                           label=row["label"].astype(np.uint8), weight=row["weight"].astype(np.float32))
