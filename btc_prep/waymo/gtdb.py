"""build-gtdb for the Waymo Open Dataset v2: the frames and objects tables and the points store.

Every table stores points and boxes in the **sensor frame**: the vehicle frame minus the TOP lidar's position
(a translation; WaymoFrame.sensor_origin), so the spherical grid (Eq. 5, centred at the sensor), the labels, the
augmentations and the detector run as on KITTI. The frames table keeps `sensor_x, sensor_y, sensor_z` to take
outputs back to the vehicle frame. The objects table has the KITTI gtdb's columns (KITTI label fields null) and
`object_id`, `num_lidar_points_in_box`, `stated_difficulty`; `difficulty` is the metric's detection level
(difficulty.detection_level: 1 = LEVEL_1, 2 = LEVEL_2). The scans, which v2 holds only as range images, are
written once into DIR/scans_{split}[.shard-K-of-N]/{segment}.parquet (btc_prep/scans.py). docs/data_formats.md.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa

from .. import __version__
from ..errors import InputError
from ..gtdb import GTDB_SCHEMA, GtdbSummary, Shard, check_object_settings, cut_objects, gtdb_summary, objects_table, \
    table_path
from ..parquet_io import with_metadata, write_table
from ..provenance import file_sha256
from ..runtime import OutputStage, map_frames
from ..scans import points_digest, write_points_store
from .difficulty import detection_level
from .frame import WAYMO_CLASSES, WaymoFrame
from .reader import ReaderConfig, read_segment, segment_files
from .v2 import WaymoLayout

SPLITS = ("training", "validation")


@dataclass(frozen=True)
class WaymoGtdbConfig:
    """What goes into a Waymo gtdb (GtdbConfig's counterpart; reader settings in ReaderConfig).

    classes: WAYMO_CLASSES kept. mirror_classes: reflected across the box's mid-plane (vehicles and cyclists
    are left-right symmetric, pedestrians are not: as KITTI's Car / Cyclist). mirror_tolerance: as GtdbConfig.
    """

    classes: tuple[str, ...] = WAYMO_CLASSES
    mirror_classes: tuple[str, ...] = ("Vehicle", "Cyclist")
    mirror_tolerance: float = 0.05

    def __post_init__(self) -> None:
        check_object_settings(self.classes, self.mirror_classes, self.mirror_tolerance, "waymo")


@dataclass
class WaymoFrameRows:
    """One frame's rows: its frames-table row, its objects' scalar columns and points, its sensor-frame scan."""

    frame: dict
    objects: dict[str, list]
    own: list[np.ndarray]
    mirrored: list[np.ndarray]
    points: np.ndarray  # (N, 4) float32 sensor frame: what the points store holds


def to_sensor_frame(frame: WaymoFrame) -> tuple[np.ndarray, np.ndarray]:
    """(points float32 (N, 4), boxes float64 (M, 7)) of a frame with the TOP lidar at the origin: x, y, z minus
    sensor_origin (computed in float64), intensity, box sizes and headings as they are."""
    origin = np.asarray(frame.sensor_origin, np.float64).reshape(3)
    points = np.asarray(frame.points)
    moved = np.empty((len(points), 4), np.float32)
    moved[:, :3] = points[:, :3].astype(np.float64) - origin
    moved[:, 3] = points[:, 3]
    boxes = np.array(frame.boxes, np.float64).reshape(-1, 7)
    boxes[:, :3] -= origin
    return moved, boxes


_BOX_COLUMNS = ("box_x", "box_y", "box_z", "box_l", "box_w", "box_h", "box_yaw")
_SCALARS = ("frame_id", "object_index", "class", *_BOX_COLUMNS, "difficulty", "num_points", "num_mirrored",
            "object_id", "num_lidar_points_in_box", "stated_difficulty")


def frame_rows(frame: WaymoFrame, scan_path: str, scan_row: int,
               config: WaymoGtdbConfig = WaymoGtdbConfig()) -> WaymoFrameRows:
    """The gtdb rows of one frame whose scan is row `scan_row` of the points store at `scan_path` (relative to
    the gtdb folder)."""
    points, boxes = to_sensor_frame(frame)
    keep = np.array([n in config.classes for n in frame.names], bool)
    boxes = boxes[keep]
    names = [n for n, k in zip(frame.names, keep) if k]
    object_ids = [o for o, k in zip(frame.object_ids, keep) if k]
    labelled = np.asarray(frame.num_lidar_points, np.int64)[keep]
    stated = np.asarray(frame.stated_difficulty, np.int8)[keep]
    own, mirrored = cut_objects(points, boxes, names, config.mirror_classes, config.mirror_tolerance)
    level = detection_level(stated, labelled)
    fid = frame.frame_id
    cols: dict[str, list] = {name: [] for name in _SCALARS}
    for k in range(len(boxes)):
        row = {"frame_id": fid, "object_index": k, "class": names[k], "difficulty": int(level[k]),
               "num_points": len(own[k]), "num_mirrored": len(mirrored[k]), "object_id": object_ids[k],
               "num_lidar_points_in_box": int(labelled[k]), "stated_difficulty": int(stated[k]),
               **dict(zip(_BOX_COLUMNS, boxes[k].tolist()))}
        for name in _SCALARS:
            cols[name].append(row[name])
    scan_bytes, scan_sha = points_digest(points)
    origin = np.asarray(frame.sensor_origin, np.float64).reshape(3)
    row = dict(frame_id=fid, segment=frame.segment, timestamp=int(frame.timestamp), scan_path=scan_path,
               scan_row=scan_row, num_points=len(points), scan_bytes=scan_bytes, scan_sha256=scan_sha,
               sensor_x=float(origin[0]), sensor_y=float(origin[1]), sensor_z=float(origin[2]),
               world_from_vehicle=np.asarray(frame.world_from_vehicle, np.float64).ravel().tolist())
    return WaymoFrameRows(row, cols, own, mirrored, points)


FRAME_SCHEMA = pa.schema([
    ("frame_id", pa.string()), ("segment", pa.string()), ("timestamp", pa.int64()), ("scan_path", pa.string()),
    ("scan_row", pa.int32()), ("num_points", pa.int64()), ("scan_bytes", pa.int64()), ("scan_sha256", pa.string()),
    ("sensor_x", pa.float64()), ("sensor_y", pa.float64()), ("sensor_z", pa.float64()),
    ("world_from_vehicle", pa.list_(pa.float64())),
])


@dataclass
class _SegmentResult:
    rows: list[WaymoFrameRows]  # points dropped: they are in the store already
    inputs: list[list]  # [file name, size, sha256] of the segment's v2 files


def write_segment(frames: list[WaymoFrame], split: str, segment: str, scan_rel: str, store_path: Path,
                  config: WaymoGtdbConfig) -> list[WaymoFrameRows]:
    """The rows of a segment's frames (timestamp order) and its points store written to `store_path`."""
    rows = [frame_rows(f, scan_rel, i, config) for i, f in enumerate(frames)]
    write_points_store(store_path, split, segment, [r.frame["frame_id"] for r in rows], [r.points for r in rows])
    for r in rows:
        r.points = r.points[:0]
    return rows


def _segment_worker(args: tuple[WaymoLayout, str, str, ReaderConfig, WaymoGtdbConfig, str, Path]) -> _SegmentResult:
    layout, split, segment, reader, config, scan_rel, store_path = args
    frames = list(read_segment(layout, split, segment, reader))
    inputs = [[p.name, p.stat().st_size, file_sha256(p)] for p in segment_files(layout, split, segment)]
    return _SegmentResult(write_segment(frames, split, segment, scan_rel, store_path, config), inputs)


def tables_from_rows(rows: list[WaymoFrameRows]) -> tuple[pa.Table, pa.Table, dict[str, list]]:
    """(frames, objects, the objects' scalar columns) with rows sorted by frame id, as every gtdb is."""
    rows = sorted(rows, key=lambda r: r.frame["frame_id"])
    frames = pa.Table.from_pylist([r.frame for r in rows], schema=FRAME_SCHEMA)
    columns = {name: [v for r in rows for v in r.objects[name]] for name in _SCALARS}
    objects = objects_table(columns, [p for r in rows for p in r.own], [m for r in rows for m in r.mirrored])
    return frames, objects, columns


def build_waymo_gtdb(data_root: str | Path, split: str, out_dir: str | Path,
                     config: WaymoGtdbConfig = WaymoGtdbConfig(), reader: ReaderConfig = ReaderConfig(),
                     shard: Shard | None = None, workers: int = 1, progress: bool = False) -> GtdbSummary:
    """Read the segments of a v2 root's split (with `shard`, every N-th of the sorted list) and write
    frames_{split}[.shard-K-of-N].parquet, objects_... and the points store scans_{split}[...]/SEGMENT.parquet,
    all together or nothing. Several shards may write one folder at the same time: their files differ by name
    and each stage locks only its own (docs/waymo.md)."""
    if split not in SPLITS:
        raise InputError("split", f"{split!r}: a Waymo gtdb is built from {' or '.join(SPLITS)}")
    layout = WaymoLayout(Path(data_root).resolve())
    out_dir = Path(out_dir)
    frames_path, objects_path = (table_path(out_dir, t, split, shard) for t in ("frames", "objects"))
    scans_rel = f"scans_{split}{shard.suffix if shard else ''}"
    segments = layout.segments(split)
    chosen = shard.take(segments) if shard else segments
    if not chosen:
        raise InputError(layout.root / split, f"shard {shard.index}/{shard.count} gets no segment of the "
                                              f"{len(segments)} in split {split!r}" if shard else "no segments")
    with OutputStage(out_dir, inputs=[layout.root / split], outputs=[frames_path, objects_path, out_dir / scans_rel],
                     tag=shard.suffix if shard else "") as stage:
        tasks = [(layout, split, seg, reader, config, f"{scans_rel}/{seg}.parquet",
                  stage.file(out_dir / scans_rel / f"{seg}.parquet")) for seg in chosen]
        results = list(map_frames(_segment_worker, tasks, workers, desc=f"build-gtdb {split}", progress=progress,
                                  chunksize=1))
        frames, objects, columns = tables_from_rows([r for res in results for r in res.rows])
        config_meta = {**_plain(asdict(config)), "reader": _plain(asdict(reader))}
        fingerprint = _fingerprint(split, config_meta, shard, chosen, results, frames)
        meta = dict(schema=GTDB_SCHEMA, dataset="waymo", split=split, data_root=str(layout.root),
                    fingerprint=fingerprint, **config_meta)
        if shard:
            meta["shard"] = f"{shard.index}/{shard.count}"
        write_table(with_metadata(objects, {**meta, "table": "objects"}), stage.file(objects_path))
        write_table(with_metadata(frames, {**meta, "table": "frames"}), stage.file(frames_path))
    return gtdb_summary(split, frames.num_rows, columns, int(sum(frames.column("num_points").to_pylist())),
                        frames_path, objects_path)


def _plain(settings: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in settings.items()}


def _fingerprint(split: str, config_meta: dict, shard: Shard | None, segments: list[str],
                 results: list[_SegmentResult], frames: pa.Table) -> str:
    """The split, the settings, the shard, the code version, every segment's v2 files (names, sizes, SHA-256)
    and every frame's stored scan; not the v2 root's path, so a moved dataset keeps it."""
    doc = {"schema": GTDB_SCHEMA, "dataset": "waymo", "split": split, "config": config_meta, "version": __version__,
           "shard": None if shard is None else [shard.index, shard.count],
           "segments": [[seg, res.inputs] for seg, res in zip(segments, results)],
           "frames": [list(v) for v in zip(*(frames.column(c).to_pylist() for c in
                                               ("frame_id", "scan_bytes", "scan_sha256")))]}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()
