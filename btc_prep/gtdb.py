"""build-gtdb: the frames table and the ground-truth objects table (canonical points, mirrors).

Schema and units: docs/data_formats.md. One row per frame in frames_{split}.parquet, one row per
non-DontCare object in objects_{split}.parquet, both sorted by frame id (then object index).
"""

from __future__ import annotations

import hashlib
import json
import re
from collections import Counter
from dataclasses import asdict, dataclass, field
from glob import escape as glob_escape
from pathlib import Path

import numpy as np
import pyarrow as pa

from . import __version__
from .errors import InputError
from .geometry import camera_to_lidar_boxes, mirror_canonical, points_in_boxes, to_canonical
from .kitti import OBJECT_CLASSES, Calib, KittiLayout, Labels, difficulty, fov_mask, read_calib, \
    read_image_set_lines, read_label, read_velodyne, require_object_classes
from .parquet_io import list_column, read_table, row_list, table_metadata, with_metadata, write_table
from .provenance import file_sha256, table_fingerprint
from .runtime import OutputStage, map_frames
from .waymo.v2 import is_v2_root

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
        check_object_settings(self.classes, self.mirror_classes, self.mirror_tolerance, "kitti")


def check_object_settings(classes: tuple[str, ...], mirror_classes: tuple[str, ...], mirror_tolerance: float,
                          dataset: str) -> None:
    """The objects-table settings every dataset's build-gtdb shares. Errors are named after the settings, as
    `btc-prep build-gtdb --classes/--mirror-classes/--mirror-tolerance` spells them."""
    require_object_classes(classes, "classes", dataset)
    require_object_classes(mirror_classes, "mirror-classes", dataset)
    if not classes:
        raise InputError("classes", "no classes to keep")
    if not 0 <= mirror_tolerance < 1:
        raise InputError("mirror-tolerance", f"must be in [0, 1) m, got {mirror_tolerance}")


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
    own, mirrored = cut_objects(points, boxes, labels.names, config.mirror_classes, config.mirror_tolerance)
    return FrameObjects(calib, points, labels, np.flatnonzero(keep), boxes, own, mirrored)


def cut_objects(points: np.ndarray, boxes: np.ndarray, names: list[str] | tuple[str, ...],
                mirror_classes: tuple[str, ...], mirror_tolerance: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Per box, its points in the canonical box frame (float32 (n_i, 4), scan order) and, for mirror_classes,
    their de-duplicated reflection (empty otherwise). Points and boxes in the sensor frame."""
    inside = points_in_boxes(points, boxes)
    # One pass over the mask for all boxes: member point indices of each box, in scan order.
    box_of, point_of = np.nonzero(inside.T)
    members = np.split(point_of, np.searchsorted(box_of, np.arange(1, len(boxes))))
    own, mirrored = [], []
    for k in range(len(boxes)):
        canonical = to_canonical(points[members[k]], boxes[k]).astype(np.float32)
        own.append(canonical)
        mirrored.append(mirror_canonical(canonical, mirror_tolerance)
                        if names[k] in mirror_classes else np.zeros((0, 4), np.float32))
    return own, mirrored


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
    if not image_set.is_file() and is_v2_root(layout.root):
        raise InputError(image_set, "not found: the data root is a Waymo v2 root (SPLIT/lidar/*.parquet); build "
                                    "it with --dataset waymo")
    lines = read_image_set_lines(image_set)
    if not lines:
        raise InputError(image_set, "lists no frames: an empty split would give empty tables")
    for fid, line in lines.items():
        for path in (layout.velodyne(fid), layout.label(fid), layout.calib(fid)):
            if not path.is_file():
                raise InputError(image_set, f"frame {fid}: missing {path}", line)
    return sorted(lines)


_FRAME_SCHEMA = pa.schema([
    ("frame_id", pa.string()), ("velodyne_path", pa.string()), ("label_path", pa.string()),
    ("calib_path", pa.string()), ("P2", pa.list_(pa.float64())), ("R0_rect", pa.list_(pa.float64())),
    ("Tr_velo_to_cam", pa.list_(pa.float64())), ("image_width", pa.int32()), ("image_height", pa.int32()),
    ("num_points", pa.int64()), ("num_points_fov", pa.int64()), ("scan_bytes", pa.int64()),
    ("scan_sha256", pa.string()),
])
_OBJECT_TYPES = {"frame_id": pa.string(), "object_index": pa.int32(), "class": pa.string(),
                 "occluded": pa.int8(), "difficulty": pa.int8(), "num_points": pa.int32(),
                 "num_mirrored": pa.int32(),
                 # Waymo's own columns (btc_prep/waymo/gtdb.py)
                 "object_id": pa.string(), "num_lidar_points_in_box": pa.int32(), "stated_difficulty": pa.int8()}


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
        objects = objects_table(columns, [p for r in results for p in r.points],
                                [m for r in results for m in r.mirrored])

        config_meta = _config_meta(config)
        fingerprint = _fingerprint(split, config_meta, results)
        meta = dict(schema=GTDB_SCHEMA, split=split, data_root=str(layout.root), fingerprint=fingerprint,
                    **config_meta)
        write_table(with_metadata(objects, {**meta, "table": "objects"}), stage.file(objects_path))
        write_table(with_metadata(frames, {**meta, "table": "frames"}), stage.file(frames_path))
    return gtdb_summary(split, len(ids), columns, int(sum(r.frame["num_points"] for r in results)), frames_path,
                        objects_path)


OBJECT_COLUMNS = ("frame_id", "object_index", "class", "truncated", "occluded", "alpha", "bbox_left", "bbox_top",
                  "bbox_right", "bbox_bottom", "dim_h", "dim_w", "dim_l", "loc_x", "loc_y", "loc_z", "rotation_y",
                  "box_x", "box_y", "box_z", "box_l", "box_w", "box_h", "box_yaw", "difficulty", "num_points",
                  "points", "num_mirrored", "mirrored")


def objects_table(columns: dict[str, list], points: list[np.ndarray], mirrored: list[np.ndarray]) -> pa.Table:
    """The objects table: OBJECT_COLUMNS in order (a scalar column `columns` lacks is all null: KITTI label
    fields of another dataset's objects), then the dataset's own scalar columns in the order given."""
    n = len(points)
    arrays = {}
    for name in OBJECT_COLUMNS:
        if name in ("points", "mirrored"):
            arrays[name] = list_column(points if name == "points" else mirrored)
        else:
            arrays[name] = pa.array(columns.get(name, [None] * n), type=_OBJECT_TYPES.get(name, pa.float64()))
    for name, values in columns.items():
        if name not in arrays:
            arrays[name] = pa.array(values, type=_OBJECT_TYPES.get(name, pa.float64()))
    return pa.table(arrays)


def gtdb_summary(split: str, frames: int, columns: dict[str, list], total_points: int, frames_path: Path,
                 objects_path: Path) -> GtdbSummary:
    names = columns["class"]
    per_class_points: Counter = Counter()
    for name, n in zip(names, columns["num_points"]):
        per_class_points[name] += n
    return GtdbSummary(split=split, frames=frames, objects_per_class=dict(Counter(names)),
                       objects_without_points=sum(1 for n in columns["num_points"] if n == 0),
                       total_points=total_points, frames_path=frames_path, objects_path=objects_path,
                       per_class_points=dict(per_class_points))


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


# ------------------------------------------------------------------------------------------------ splits
DATASETS = ("kitti", "waymo")
# The split whose objects are the shape donors and the GT-sampling bank, and the splits assemble-shapes gives
# shapes by default.
TRAIN_SPLIT = {"kitti": "train", "waymo": "training"}
DEFAULT_TARGETS = {"kitti": ("train", "val"), "waymo": ("training", "validation")}


def table_dataset(meta: dict) -> str:
    """The dataset a gtdb table holds, from its metadata; KITTI tables have no `dataset` key."""
    return str(meta.get("dataset", "kitti"))


def train_split_of(gtdb_dir: str | Path) -> str:
    """The training split of the gtdb in `gtdb_dir`: the first of TRAIN_SPLIT's whose objects are there (KITTI's
    when none is, so that the missing table is what open_split reports)."""
    for dataset in DATASETS:
        split = TRAIN_SPLIT[dataset]
        if table_path(gtdb_dir, "objects", split).exists() or _shard_files(Path(gtdb_dir), split):
            return split
    return TRAIN_SPLIT["kitti"]


@dataclass(frozen=True)
class Shard:
    """Shard `index` (1-based) of `count`: every count-th item of a sorted list, starting at item index - 1."""

    index: int
    count: int

    def __post_init__(self) -> None:
        if not 1 <= self.index <= self.count:
            raise InputError("shard", f"shard {self.index}/{self.count}: need 1 <= K <= N")

    @staticmethod
    def parse(text: str) -> Shard:
        """'2/4' -> Shard(2, 4)."""
        match = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", text)
        if not match:
            raise InputError("shard", f"{text!r} is not K/N (e.g. 1/4)")
        return Shard(int(match.group(1)), int(match.group(2)))

    @property
    def suffix(self) -> str:
        """What the shard's file names carry after the split: `.shard-K-of-N`."""
        return f".shard-{self.index}-of-{self.count}"

    def take(self, items: list) -> list:
        return items[self.index - 1::self.count]


def table_path(gtdb_dir: str | Path, table: str, split: str, shard: Shard | None = None) -> Path:
    """DIR/{table}_{split}.parquet, or DIR/{table}_{split}.shard-K-of-N.parquet for a shard."""
    return Path(gtdb_dir) / f"{table}_{split}{shard.suffix if shard else ''}.parquet"


@dataclass
class GtdbSplit:
    """The frames and objects tables of one split, checked to come from the same build (or from the shards of
    one build, merged)."""

    frames_path: Path  # the frames table (of a sharded split: shard 1's), named in messages
    objects_path: Path
    frames: pa.Table
    objects: pa.Table
    fingerprint: str
    data_root: str  # where the build read its inputs (for messages; a moved dataset is fine)
    split: str
    dataset: str  # DATASETS
    paths: tuple[Path, ...]  # every table file read (two, or two per shard)

    @property
    def gtdb_dir(self) -> Path:
        return self.frames_path.parent

    @property
    def train_split(self) -> str:
        return TRAIN_SPLIT[self.dataset]


def _checked_meta(path: Path, table: str, split: str) -> dict:
    meta = table_metadata(path)
    if meta.get("schema") != GTDB_SCHEMA or meta.get("table") != table or meta.get("split") != split:
        raise InputError(path, f"expected the gtdb {table} table of split {split!r}, found {meta.get('schema')!r} "
                               f"table {meta.get('table')!r} of split {meta.get('split')!r}")
    table_fingerprint(path, meta)
    return meta


@dataclass
class GtdbObjects:
    """The objects table of one split alone (what assemble-shapes needs), with its build's fingerprint."""

    objects_path: Path  # of a sharded split: shard 1's, named in messages
    objects: pa.Table
    fingerprint: str
    split: str
    dataset: str
    paths: tuple[Path, ...]

    @property
    def train_split(self) -> str:
        return TRAIN_SPLIT[self.dataset]


_TABLES = ("frames", "objects")


def _open_set(gtdb_dir: Path, split: str, tables: tuple[str, ...]
              ) -> tuple[dict[str, Path], dict, dict[str, pa.Table], str, tuple[Path, ...]]:
    """(first file of each table, the first's metadata, each table, fingerprint, every file read) of the split:
    the unsharded files, or without them the shards merged (`_open_shards`)."""
    paths = {t: table_path(gtdb_dir, t, split) for t in tables}
    if not any(p.exists() for p in paths.values()) and _shard_files(gtdb_dir, split):
        return _open_shards(gtdb_dir, split, tables)
    return _open_set_files(paths, split)


def objects_fingerprint(path: Path, split: str) -> str:
    """The fingerprint of an objects table of `split` (what shapes tables record they were made from)."""
    return _checked_meta(path, "objects", split)["fingerprint"]


def open_split(gtdb_dir: str | Path, split: str) -> GtdbSplit:
    """Read frames_{split} and objects_{split}; refuse a pair that did not come from one build-gtdb run.

    Without the unsharded pair, the shards frames_{split}.shard-K-of-N / objects_... are read as one split."""
    paths, meta, tables, fingerprint, files = _open_set(Path(gtdb_dir), split, _TABLES)
    return GtdbSplit(paths["frames"], paths["objects"], tables["frames"], tables["objects"], fingerprint,
                     str(meta.get("data_root")), split, table_dataset(meta), files)


def open_objects(gtdb_dir: str | Path, split: str) -> GtdbObjects:
    """The objects table of a split (or its shards, merged) without its frames table."""
    paths, meta, tables, fingerprint, files = _open_set(Path(gtdb_dir), split, ("objects",))
    return GtdbObjects(paths["objects"], tables["objects"], fingerprint, split, table_dataset(meta), files)


_SHARD_RE = re.compile(r"^(frames|objects)_(.+)\.shard-(\d+)-of-(\d+)\.parquet$")
# Metadata that differs between the shards of one build; everything else must be equal.
_PER_SHARD_META = ("fingerprint", "shard", "data_root")
_SORT_KEYS = {"frames": [("frame_id", "ascending")],
              "objects": [("frame_id", "ascending"), ("object_index", "ascending")]}


def _shard_files(gtdb_dir: Path, split: str) -> dict[tuple[str, int, int], Path]:
    """(table, K, N) -> path of every shard file of the split."""
    found = {}
    for path in gtdb_dir.glob(f"*_{glob_escape(split)}.shard-*-of-*.parquet"):
        match = _SHARD_RE.match(path.name)
        if match and match.group(2) == split:
            found[(match.group(1), int(match.group(3)), int(match.group(4)))] = path
    return found


def _open_shards(gtdb_dir: Path, split: str, tables: tuple[str, ...]
                 ) -> tuple[dict[str, Path], dict, dict[str, pa.Table], str, tuple[Path, ...]]:
    """The shards of one sharded build as one split: all N present, from the same settings, no frame in two.
    Rows come sorted as an unsharded build writes them; the fingerprint is a hash of the shards' ones."""
    files = {key: p for key, p in _shard_files(gtdb_dir, split).items() if key[0] in tables}
    counts = sorted({n for _, _, n in files})
    if len(counts) != 1:
        odd = next(p for (_, _, n), p in sorted(files.items()) if n != counts[0]) if counts else \
            table_path(gtdb_dir, tables[0], split)
        raise InputError(odd, f"shards of split {split!r} with different counts ({', '.join(map(str, counts))}) in "
                              f"{gtdb_dir}; remove the shards of the other run" if counts else "Parquet file not found")
    n = counts[0]
    for k in range(1, n + 1):
        for table in tables:
            if (table, k, n) not in files:
                raise InputError(table_path(gtdb_dir, table, split, Shard(k, n)),
                                 f"missing: shard {k} of {n} of split {split!r} (run build-gtdb --shard {k}/{n})")
    metas: list[dict] = []
    parts: dict[str, list[pa.Table]] = {t: [] for t in tables}
    seen: dict[str, Path] = {}
    first_path = files[(tables[0], 1, n)]
    for k in range(1, n + 1):
        shard_paths, meta, read, _, _ = _open_set_files({t: files[(t, k, n)] for t in tables}, split)
        path = shard_paths[tables[0]]
        if meta.get("shard") != f"{k}/{n}":
            raise InputError(path, f"is named shard {k}/{n} but was written as shard {meta.get('shard')!r}")
        same = {key: v for key, v in meta.items() if key not in _PER_SHARD_META}
        first = {key: v for key, v in metas[0].items() if key not in _PER_SHARD_META} if metas else same
        if same != first:
            differ = sorted(key for key in set(same) | set(first) if same.get(key) != first.get(key))
            raise InputError(path, f"was built with other settings than {first_path} ({', '.join(differ)} "
                                   "differ); rebuild the shards with one command line")
        for fid in set(read[tables[0]].column("frame_id").to_pylist()):
            if fid in seen:
                raise InputError(path, f"frame {fid} is also in {seen[fid]}: the shards overlap")
            seen[fid] = path
        metas.append(meta)
        for t in tables:  # the shards' metadata differ (fingerprints); the merged tables carry none
            parts[t].append(read[t].replace_schema_metadata(None))
    fingerprint = hashlib.sha256(json.dumps([m["fingerprint"] for m in metas]).encode()).hexdigest()
    merged = {t: pa.concat_tables(parts[t]).sort_by(_SORT_KEYS[t]) for t in tables}
    every = tuple(files[(t, k, n)] for k in range(1, n + 1) for t in tables)
    return {t: files[(t, 1, n)] for t in tables}, metas[0], merged, fingerprint, every


def _open_set_files(paths: dict[str, Path], split: str) -> tuple[dict[str, Path], dict, dict[str, pa.Table], str,
                                                               tuple[Path, ...]]:
    """The tables at `paths` (one build's), checked as _open_set checks the unsharded files."""
    tables = tuple(paths)
    metas = {t: _checked_meta(paths[t], t, split) for t in tables}
    for t in tables[1:]:
        if metas[t]["fingerprint"] != metas[tables[0]]["fingerprint"]:
            raise InputError(paths[t], f"comes from another build-gtdb run than {paths[tables[0]]}; rebuild the split")
    read = {t: read_table(paths[t], GTDB_SCHEMA) for t in tables}
    return paths, metas[tables[0]], read, metas[tables[0]]["fingerprint"], tuple(paths.values())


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
