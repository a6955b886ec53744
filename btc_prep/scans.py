"""Where a gtdb's scans are read from, one class per dataset, and the points store Waymo scans are kept in.

A frames table records per frame where its scan is (relative to the source's root), its size and its SHA-256
(`provenance.ScanRecord`); the source checks those before a scan is used:
- `VelodyneScans`: KITTI velodyne files under the data root; the record is the file's size and hash.
- `PointsStore`: Waymo scans, which exist in the v2 dataset only as range images, written once by build-gtdb
  beside its tables: DIR/scans_{split}[.shard-K-of-N]/{segment}.parquet, one row (and row group) per kept
  frame, `points` = float32 x, y, z, intensity flattened, in the sensor frame. The record is the byte size and
  hash of the frame's points; each file's metadata lists its frames and their hashes, so a store of another
  build is refused from the footers alone, and every read checks the frame's hash again.

`scan_source(gtdb, data_root)` picks the class from the gtdb's metadata `dataset`. docs/data_formats.md.
"""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from collections.abc import Sequence
from pathlib import Path
from typing import ClassVar

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from .errors import InputError
from .gtdb import GtdbSplit
from .kitti import read_velodyne
from .parquet_io import list_column, table_metadata, table_writer, with_metadata
from .provenance import ScanRecord, check_scan_sizes, verify_scan

SCANS_SCHEMA = "btcdet.scans/1"
_STORE_SCHEMA = pa.schema([("frame_id", pa.string()), ("points", pa.list_(pa.float32()))])


class ScanSource(ABC):
    """The scans of one gtdb split: checked against its frames table's records, then read.

    Holds only paths (tasks sent to worker processes carry it); the records stay with the caller.
    """

    path_column: ClassVar[str]  # the frames-table column with each scan's path relative to `root`
    row_column: ClassVar[str | None] = None  # the column with the frame's row in that file, if it has several

    def __init__(self, root: Path, frames_path: Path, built_root: str):
        self.root = root
        self.frames_path = frames_path
        self.built_root = built_root  # the data root at build time, for messages

    def records(self, gtdb: GtdbSplit) -> list[ScanRecord]:
        frames = gtdb.frames
        columns = [frames.column(c).to_pylist() for c in ("frame_id", self.path_column, "scan_bytes", "scan_sha256")]
        rows = frames.column(self.row_column).to_pylist() if self.row_column else [0] * frames.num_rows
        return [ScanRecord(f, p, b, h, r) for f, p, b, h, r in zip(*columns, rows)]

    def file(self, record: ScanRecord) -> Path:
        """The file the frame's scan is in."""
        return self.root / record.path

    def input_paths(self, records: Sequence[ScanRecord]) -> list[Path]:
        """The folders the scans are in (outputs must stay apart from them)."""
        return sorted({self.file(rec).parent for rec in records})

    @abstractmethod
    def check(self, records: Sequence[ScanRecord]) -> None:
        """Cheap check before any work: every scan is where the records say, from the same build."""

    @abstractmethod
    def verify_all(self, records: Sequence[ScanRecord]) -> None:
        """The check a consumer that reads scans later, unverified, makes once at its start."""

    @abstractmethod
    def read(self, record: ScanRecord, verify: bool = True) -> np.ndarray:
        """(N, 4) float32 x, y, z, intensity in the sensor frame; with `verify`, refused unless it has the
        recorded content."""


class VelodyneScans(ScanSource):
    """KITTI velodyne files under the data root (`velodyne_path` relative to it)."""

    path_column = "velodyne_path"

    def check(self, records: Sequence[ScanRecord]) -> None:
        check_scan_sizes(self.root, list(records), self.frames_path, self.built_root)

    def verify_all(self, records: Sequence[ScanRecord]) -> None:
        """Sizes first: a wrong data root fails at once, before any scan is hashed."""
        self.check(records)
        for rec in records:
            verify_scan(self.file(rec), rec, self.frames_path, self.built_root)

    def read(self, record: ScanRecord, verify: bool = True) -> np.ndarray:
        path = self.file(record)
        if verify:
            verify_scan(path, record, self.frames_path, self.built_root)
        return read_velodyne(path, allow_empty=True)


def points_digest(points: np.ndarray) -> tuple[int, str]:
    """(bytes, SHA-256) of a frame's points as stored: little-endian float32, row-major (N, 4)."""
    data = np.ascontiguousarray(points, dtype="<f4").tobytes()
    return len(data), hashlib.sha256(data).hexdigest()


def write_points_store(path: Path, split: str, segment: str, frame_ids: Sequence[str],
                       points: Sequence[np.ndarray]) -> None:
    """One segment's scans, one row group per frame (a read decodes only its frame)."""
    digests = [points_digest(p)[1] for p in points]
    meta = {"schema": SCANS_SCHEMA, "table": "scans", "split": split, "segment": segment,
            "frame_ids": list(frame_ids), "scan_sha256": digests}
    schema = with_metadata(_STORE_SCHEMA.empty_table(), meta).schema
    with table_writer(path, schema) as writer:
        for fid, pts in zip(frame_ids, points):
            table = pa.Table.from_arrays([pa.array([fid], pa.string()),
                                          list_column([np.asarray(pts, np.float32)])], schema=schema)
            writer.write_table(table)


class PointsStore(ScanSource):
    """Waymo scans in the gtdb's points store (`scan_path` relative to the gtdb folder, `scan_row` the row)."""

    path_column = "scan_path"
    row_column = "scan_row"

    def check(self, records: Sequence[ScanRecord]) -> None:
        by_file: dict[Path, list[ScanRecord]] = {}
        for rec in records:
            by_file.setdefault(self.file(rec), []).append(rec)
        for path, recs in by_file.items():
            if not path.is_file():
                raise InputError(path, f"missing: {self.frames_path} lists frame {recs[0].frame_id} in this points "
                                       "store; rebuild the gtdb")
            meta = table_metadata(path)
            if meta.get("schema") != SCANS_SCHEMA:
                raise InputError(path, f"schema {meta.get('schema')!r}, expected {SCANS_SCHEMA!r}")
            ids, hashes = meta.get("frame_ids", []), meta.get("scan_sha256", [])
            for rec in recs:
                row = rec.row
                if row >= len(ids) or ids[row] != rec.frame_id or hashes[row] != rec.scan_sha256:
                    raise InputError(path, f"does not hold frame {rec.frame_id} as {self.frames_path} recorded it "
                                           "(a points store of another build-gtdb run); rebuild the gtdb")

    def verify_all(self, records: Sequence[ScanRecord]) -> None:
        """The footers only (every read checks its frame's hash): hashing the whole store up front would read
        hundreds of gigabytes at the start of a full Waymo training."""
        self.check(records)

    def read(self, record: ScanRecord, verify: bool = True) -> np.ndarray:
        """The frame's hash is checked whatever `verify` says: verify_all reads the footers only, so a consumer
        that verified at its start and then reads unverified (the training dataset) is still checked here."""
        path, row = self.file(record), record.row
        try:
            table = pq.ParquetFile(path, page_checksum_verification=True).read_row_group(row)
        except (pa.ArrowInvalid, OSError, IndexError) as err:
            raise InputError(path, f"cannot read row group {row} ({err}); rebuild the gtdb") from None
        if table.num_rows != 1 or table.column("frame_id")[0].as_py() != record.frame_id:
            raise InputError(path, f"row group {row} is not frame {record.frame_id}; rebuild the gtdb")
        # a copy: arrow buffers are read-only, and augmentations move points in place
        points = np.array(table.column("points")[0].values, dtype=np.float32).reshape(-1, 4)
        if points_digest(points) != (record.scan_bytes, record.scan_sha256):
            raise InputError(path, f"frame {record.frame_id} differs in content from what {self.frames_path} "
                                   "recorded; rebuild the gtdb")
        return points


def scan_source(gtdb: GtdbSplit, data_root: str | Path | None) -> ScanSource:
    """The scans of a split. KITTI: `data_root` is the KITTI root the velodyne paths are under (required).
    Waymo: the scans are in the gtdb folder's points store; `data_root` may be omitted or be that folder, and
    anything else is refused (it is most likely the v2 root, which holds no scans btcdet can read)."""
    if gtdb.dataset == "waymo":
        if data_root is not None and Path(data_root).resolve() != gtdb.gtdb_dir.resolve():
            raise InputError(data_root, f"a Waymo gtdb reads its scans from its own folder (the points store "
                                        f"beside {gtdb.frames_path.name}): omit the data root or pass {gtdb.gtdb_dir}")
        return PointsStore(gtdb.gtdb_dir, gtdb.frames_path, gtdb.data_root)
    if data_root is None:
        raise InputError(gtdb.frames_path, "a KITTI gtdb needs the data root its velodyne scans are under "
                                           f"(built from {gtdb.data_root})")
    return VelodyneScans(Path(data_root), gtdb.frames_path, gtdb.data_root)
