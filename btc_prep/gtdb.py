"""build-gtdb: the frames table and the ground-truth objects table (canonical points, mirrors).

Schema and units: docs/data_formats.md. One row per frame in frames_{split}.parquet, one row per
non-DontCare object in objects_{split}.parquet, both sorted by frame id (then object index).
"""

from __future__ import annotations

import hashlib
import json
from collections import Counter
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa

from . import __version__
from .errors import InputError
from .geometry import camera_to_lidar_boxes, mirror_canonical, points_in_boxes, to_canonical
from .kitti import OBJECT_CLASSES, Calib, KittiLayout, Labels, difficulty, fov_mask, read_calib, \
    read_image_set, read_label, read_text_lines, read_velodyne, require_object_classes
from .parquet_io import list_column, read_table, row_list, table_metadata, with_metadata, write_table
from .provenance import ScanRecord, check_scan_sizes, file_sha256, table_fingerprint, verify_scan
from .runtime import OutputStage, map_frames

GTDB_SCHEMA = "btcdet.gtdb/1"


@dataclass(frozen=True)
class GtdbConfig:
    """What goes into the objects table.

    classes: label classes kept (DontCare is never kept).
    mirror_classes: classes whose points are reflected across the box's longitudinal vertical mid-plane
        (cars and cyclists are left-right symmetric; pedestrians are not, paper Sec. 3.1).
    mirror_tolerance: a reflected point closer than this (m) to an observed point is a duplicate and dropped;
        0.05 m is about half the spacing of neighbouring returns on a car at 10 m.
    velodyne_dir: "velodyne" or "velodyne_reduced".
    """

    classes: tuple[str, ...] = OBJECT_CLASSES
    mirror_classes: tuple[str, ...] = ("Car", "Cyclist")
    mirror_tolerance: float = 0.05
    velodyne_dir: str = "velodyne"

    def __post_init__(self):
        # Named after the settings, as `btc-prep build-gtdb --classes/--mirror-classes` spells them.
        require_object_classes(self.classes, "classes")
        require_object_classes(self.mirror_classes, "mirror-classes")
        if not self.classes:
            raise InputError("classes", "no classes to keep")
        if not 0 <= self.mirror_tolerance < 1:
            raise InputError("mirror-tolerance", f"must be in [0, 1) m, got {self.mirror_tolerance}")


@dataclass
class GtdbSummary:
    split: str
    frames: int
    objects_per_class: dict[str, int]
    objects_without_points: int
    total_points: int
    frames_path: Path
    objects_path: Path
    per_class_points: dict[str, int] = field(default_factory=dict)

    def format(self) -> str:
        lines = [f"split {self.split}: {self.frames} frames, {self.total_points} points",
                 f"{'class':<16}{'objects':>8}{'points in boxes':>18}"]
        for name in sorted(self.objects_per_class):
            lines.append(f"{name:<16}{self.objects_per_class[name]:>8}{self.per_class_points.get(name, 0):>18}")
        lines.append(f"objects with 0 points: {self.objects_without_points}")
        lines.append(f"wrote {self.frames_path} and {self.objects_path}")
        return "\n".join(lines)


@dataclass
class _FrameResult:
    frame: dict
    objects: dict  # column name -> list of per-object values
    points: list[np.ndarray]
    mirrored: list[np.ndarray]
    inputs_digest: str  # label and calib file contents: a change there must change the gtdb's fingerprint


_OBJECT_SCALARS = ("frame_id", "object_index", "class", "truncated", "occluded", "alpha",
                   "bbox_left", "bbox_top", "bbox_right", "bbox_bottom", "dim_h", "dim_w", "dim_l",
                   "loc_x", "loc_y", "loc_z", "rotation_y",
                   "box_x", "box_y", "box_z", "box_l", "box_w", "box_h", "box_yaw",
                   "difficulty", "num_points", "num_mirrored")


@dataclass
class FrameObjects:
    """A frame's scan and its labelled objects, as build-gtdb sees them."""

    calib: Calib
    points: np.ndarray  # (N, 4) the whole scan
    labels: Labels  # the kept objects (config.classes)
    object_index: np.ndarray  # (M,) line index of each kept object in the label file
    boxes: np.ndarray  # (M, 7) LiDAR boxes
    own: list[np.ndarray]  # per object, its points in the canonical box frame (n_i, 4) float32
    mirrored: list[np.ndarray]  # per object, de-duplicated mirrored points (empty unless mirrored class)

    def shapes(self) -> list[np.ndarray]:
        """Per object, own + mirrored x, y, z: the shape S-bar stands in for when there is no shapes table."""
        return [np.concatenate([o, m])[:, :3] for o, m in zip(self.own, self.mirrored)]


def frame_objects(layout: KittiLayout, frame_id: str, config: GtdbConfig = GtdbConfig()) -> FrameObjects:
    """Read one frame and cut each kept object's points out of the scan (canonical frame, with mirror)."""
    calib = read_calib(layout.calib(frame_id))
    points = read_velodyne(layout.velodyne(frame_id))
    labels = read_label(layout.label(frame_id), with_score=False)
    keep = np.array([name in config.classes for name in labels.names], dtype=bool)
    labels = labels.select(keep)
    boxes = camera_to_lidar_boxes(labels.location, labels.dimensions, labels.rotation_y, calib)
    inside = points_in_boxes(points, boxes)
    # One pass over the mask for all boxes: member point indices of each box, in scan order.
    box_of, point_of = np.nonzero(inside.T)
    members = np.split(point_of, np.searchsorted(box_of, np.arange(1, len(labels))))
    own, mirrored = [], []
    for k in range(len(labels)):
        canonical = to_canonical(points[members[k]], boxes[k]).astype(np.float32)
        own.append(canonical)
        mirrored.append(mirror_canonical(canonical, config.mirror_tolerance)
                        if labels.names[k] in config.mirror_classes else np.zeros((0, 4), np.float32))
    return FrameObjects(calib, points, labels, np.flatnonzero(keep), boxes, own, mirrored)


def _process_frame(layout: KittiLayout, frame_id: str, config: GtdbConfig) -> _FrameResult:
    objects = frame_objects(layout, frame_id, config)
    calib, points, labels, boxes = objects.calib, objects.points, objects.labels, objects.boxes
    object_index = objects.object_index
    image_size = layout.image_size(frame_id)
    level = difficulty(labels.bbox, labels.occluded, labels.truncated)

    cols: dict[str, list] = {name: [] for name in _OBJECT_SCALARS}
    own, mirrored = objects.own, objects.mirrored
    for k in range(len(labels)):
        canonical, extra = own[k], mirrored[k]
        row = dict(frame_id=frame_id, object_index=int(object_index[k]), truncated=labels.truncated[k],
                   occluded=int(labels.occluded[k]), alpha=labels.alpha[k], rotation_y=labels.rotation_y[k],
                   difficulty=int(level[k]), num_points=len(canonical), num_mirrored=len(extra))
        row["class"] = labels.names[k]
        for name, value in zip(("bbox_left", "bbox_top", "bbox_right", "bbox_bottom"), labels.bbox[k]):
            row[name] = value
        for name, value in zip(("dim_h", "dim_w", "dim_l"), labels.dimensions[k]):
            row[name] = value
        for name, value in zip(("loc_x", "loc_y", "loc_z"), labels.location[k]):
            row[name] = value
        for name, value in zip(("box_x", "box_y", "box_z", "box_l", "box_w", "box_h", "box_yaw"), boxes[k]):
            row[name] = value
        for name in _OBJECT_SCALARS:
            cols[name].append(row[name])

    root = layout.root
    frame = dict(
        frame_id=frame_id,
        velodyne_path=str(layout.velodyne(frame_id).relative_to(root)),
        label_path=str(layout.label(frame_id).relative_to(root)),
        calib_path=str(layout.calib(frame_id).relative_to(root)),
        P2=calib.P2.ravel().tolist(), R0_rect=calib.R0_rect.ravel().tolist(),
        Tr_velo_to_cam=calib.Tr_velo_to_cam.ravel().tolist(),
        image_width=image_size[0], image_height=image_size[1],
        num_points=len(points), num_points_fov=int(fov_mask(points, calib, image_size).sum()),
        scan_bytes=layout.velodyne(frame_id).stat().st_size, scan_sha256=file_sha256(layout.velodyne(frame_id)),
    )
    inputs_digest = hashlib.sha256((file_sha256(layout.label(frame_id)) + file_sha256(layout.calib(frame_id))
                                    ).encode()).hexdigest()
    return _FrameResult(frame, cols, own, mirrored, inputs_digest)


def _worker(args: tuple[KittiLayout, str, GtdbConfig]) -> _FrameResult:
    return _process_frame(*args)


def _check_frames(layout: KittiLayout, split: str) -> list[str]:
    image_set = layout.image_set(split)
    ids = read_image_set(image_set)
    if not ids:
        raise InputError(image_set, "lists no frames: an empty split would give empty tables")
    lines = {fid: i for i, fid in enumerate(read_text_lines(image_set), start=1)}
    for fid in ids:
        for path in (layout.velodyne(fid), layout.label(fid), layout.calib(fid)):
            if not path.is_file():
                raise InputError(image_set, f"frame {fid}: missing {path}", lines.get(fid))
    if len(set(ids)) != len(ids):
        dup = next(fid for fid, n in Counter(ids).items() if n > 1)
        raise InputError(image_set, f"frame {dup} listed twice", lines.get(dup))
    return sorted(ids)


_FRAME_SCHEMA = pa.schema([
    ("frame_id", pa.string()), ("velodyne_path", pa.string()), ("label_path", pa.string()),
    ("calib_path", pa.string()), ("P2", pa.list_(pa.float64())), ("R0_rect", pa.list_(pa.float64())),
    ("Tr_velo_to_cam", pa.list_(pa.float64())), ("image_width", pa.int32()), ("image_height", pa.int32()),
    ("num_points", pa.int64()), ("num_points_fov", pa.int64()), ("scan_bytes", pa.int64()),
    ("scan_sha256", pa.string()),
])
_OBJECT_TYPES = {"frame_id": pa.string(), "object_index": pa.int32(), "class": pa.string(),
                 "occluded": pa.int8(), "difficulty": pa.int8(), "num_points": pa.int32(),
                 "num_mirrored": pa.int32()}


def build_gtdb(data_root: str | Path, split: str, out_dir: str | Path, config: GtdbConfig = GtdbConfig(),
               workers: int = 1, progress: bool = False) -> GtdbSummary:
    """Read every frame of ImageSets/{split}.txt and write frames_{split}.parquet and objects_{split}.parquet.

    The two tables appear together or not at all, and carry the same fingerprint of what they were made from.
    """
    layout = KittiLayout(Path(data_root).resolve(), velodyne_dir=config.velodyne_dir)
    out_dir = Path(out_dir)
    frames_path = out_dir / f"frames_{split}.parquet"
    objects_path = out_dir / f"objects_{split}.parquet"
    subset = layout.root / layout.subset
    inputs = [layout.image_set(split)] + [subset / d for d in (config.velodyne_dir, "label_2", "calib", "image_2")]
    with OutputStage(out_dir, inputs=inputs, outputs=[frames_path, objects_path]) as stage:
        ids = _check_frames(layout, split)
        results = list(map_frames(_worker, [(layout, fid, config) for fid in ids], workers,
                                  desc=f"build-gtdb {split}", progress=progress))

        frames = pa.Table.from_pylist([r.frame for r in results], schema=_FRAME_SCHEMA)
        columns = {name: [v for r in results for v in r.objects[name]] for name in _OBJECT_SCALARS}
        arrays = {name: pa.array(values, type=_OBJECT_TYPES.get(name, pa.float64()))
                  for name, values in columns.items()}
        arrays["points"] = list_column([p for r in results for p in r.points])
        arrays["mirrored"] = list_column([m for r in results for m in r.mirrored])
        order = ["frame_id", "object_index", "class", "truncated", "occluded", "alpha", "bbox_left", "bbox_top",
                 "bbox_right", "bbox_bottom", "dim_h", "dim_w", "dim_l", "loc_x", "loc_y", "loc_z", "rotation_y",
                 "box_x", "box_y", "box_z", "box_l", "box_w", "box_h", "box_yaw", "difficulty", "num_points",
                 "points", "num_mirrored", "mirrored"]
        objects = pa.table({name: arrays[name] for name in order})

        config_meta = _config_meta(config)
        fingerprint = _fingerprint(split, config_meta, results)
        meta = dict(schema=GTDB_SCHEMA, split=split, data_root=str(layout.root), fingerprint=fingerprint,
                    **config_meta)
        write_table(with_metadata(objects, {**meta, "table": "objects"}), stage.file(objects_path))
        write_table(with_metadata(frames, {**meta, "table": "frames"}), stage.file(frames_path))

    names = columns["class"]
    per_class_points: Counter = Counter()
    for name, n in zip(names, columns["num_points"]):
        per_class_points[name] += n
    return GtdbSummary(split=split, frames=len(ids), objects_per_class=dict(Counter(names)),
                       objects_without_points=sum(1 for n in columns["num_points"] if n == 0),
                       total_points=int(sum(r.frame["num_points"] for r in results)),
                       frames_path=frames_path, objects_path=objects_path, per_class_points=dict(per_class_points))


def _fingerprint(split: str, config_meta: dict, results: list[_FrameResult]) -> str:
    """What a gtdb was made from: the split, the settings, the code version and every frame's scan, label and
    calib contents. The data root's path is left out, so a moved dataset keeps its fingerprint."""
    doc = {"schema": GTDB_SCHEMA, "split": split, "config": config_meta, "version": __version__,
           "frames": [[r.frame["frame_id"], r.frame["scan_bytes"], r.frame["scan_sha256"], r.inputs_digest,
                       r.frame["image_width"], r.frame["image_height"]] for r in results]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _config_meta(config: GtdbConfig) -> dict:
    meta = asdict(config)
    return {k: list(v) if isinstance(v, tuple) else v for k, v in meta.items()}


def read_objects(path: str | Path) -> pa.Table:
    return read_table(path, GTDB_SCHEMA)


@dataclass
class GtdbSplit:
    """The frames and objects tables of one split, checked to come from the same build."""

    frames_path: Path
    objects_path: Path
    frames: pa.Table
    objects: pa.Table
    fingerprint: str
    data_root: str  # where the build read the scans (for messages; a moved dataset is fine)


def _checked_meta(path: Path, table: str, split: str) -> dict:
    meta = table_metadata(path)
    if meta.get("schema") != GTDB_SCHEMA or meta.get("table") != table or meta.get("split") != split:
        raise InputError(path, f"expected the gtdb {table} table of split {split!r}, found {meta.get('schema')!r} "
                               f"table {meta.get('table')!r} of split {meta.get('split')!r}")
    table_fingerprint(path, meta)
    return meta


def objects_fingerprint(path: Path, split: str) -> str:
    """The fingerprint of an objects table of `split` (what shapes tables record they were made from)."""
    return _checked_meta(path, "objects", split)["fingerprint"]


def open_split(gtdb_dir: str | Path, split: str) -> GtdbSplit:
    """Read frames_{split} and objects_{split}; refuse a pair that did not come from one build-gtdb run."""
    gtdb_dir = Path(gtdb_dir)
    frames_path, objects_path = gtdb_dir / f"frames_{split}.parquet", gtdb_dir / f"objects_{split}.parquet"
    frames_meta = _checked_meta(frames_path, "frames", split)
    if objects_fingerprint(objects_path, split) != frames_meta["fingerprint"]:
        raise InputError(objects_path, f"comes from another build-gtdb run than {frames_path}; rebuild the split")
    return GtdbSplit(frames_path, objects_path, read_table(frames_path, GTDB_SCHEMA),
                     read_table(objects_path, GTDB_SCHEMA), frames_meta["fingerprint"],
                     str(frames_meta.get("data_root")))


def scan_records(split: GtdbSplit) -> list[ScanRecord]:
    return [ScanRecord(f, v, b, h) for f, v, b, h in zip(*(split.frames.column(c).to_pylist() for c in (
        "frame_id", "velodyne_path", "scan_bytes", "scan_sha256")))]


def verify_data_root(data_root: Path, split: GtdbSplit) -> None:
    """Every scan the frames table lists is under `data_root` with the recorded size and content (sizes first:
    a wrong data root fails at once, before any scan is hashed)."""
    records = scan_records(split)
    check_scan_sizes(data_root, records, split.frames_path, split.data_root)
    for rec in records:
        verify_scan(data_root / rec.velodyne_path, rec, split.frames_path, split.data_root)


def object_points(table: pa.Table, index: int) -> np.ndarray:
    """An object's observed points, float32 (N, 4) x, y, z, intensity in its canonical box frame."""
    return row_list(table, "points", index, 4)


def object_mirrored(table: pa.Table, index: int) -> np.ndarray:
    """The object's de-duplicated mirrored points (empty for classes that are not mirrored)."""
    return row_list(table, "mirrored", index, 4)


def lidar_boxes(table: pa.Table) -> np.ndarray:
    """(N, 7) LiDAR boxes of an objects table."""
    return np.stack([table.column(c).to_numpy() for c in
                     ("box_x", "box_y", "box_z", "box_l", "box_w", "box_h", "box_yaw")], axis=1)
