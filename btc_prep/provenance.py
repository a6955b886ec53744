"""Provenance: every table records what it was made from, and every consumer checks it before using it.

A gtdb's frames table records, per frame, the scan's path, size and SHA-256; both gtdb tables carry the
build's fingerprint; shapes and labels tables carry the fingerprints of the gtdb (and shapes) they were made
from. docs/reliability.md lists the checks and what each refusal means.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa

from .errors import InputError
from .parquet_io import read_table, table_metadata

SHAPES_SCHEMA = "btcdet.shapes/1"


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 22), b""):
            h.update(block)
    return h.hexdigest()


def table_fingerprint(path: Path, meta: dict, key: str = "fingerprint") -> str:
    fingerprint = meta.get(key)
    if not isinstance(fingerprint, str):
        raise InputError(path, f"has no provenance {key} (written by an older btc-prep); rebuild it")
    return fingerprint


@dataclass(frozen=True)
class ScanRecord:
    """A frame's scan as the gtdb saw it: where it is (relative to its scan source's root: the KITTI data root,
    or the gtdb folder for a points store, btc_prep/scans.py), its size and its hash (of the file, or of the
    frame's stored points)."""

    frame_id: str
    path: str
    scan_bytes: int
    scan_sha256: str
    row: int = 0  # the frame's row in its file: a points store holds a segment's frames, a velodyne file one


def _mismatch(path: Path, record: ScanRecord, frames_path: Path, data_root: str, what: str) -> InputError:
    return InputError(path, f"{what} the scan {frames_path} was built from ({record.scan_bytes} bytes, sha256 "
                            f"{record.scan_sha256[:12]}..., data root {data_root}): pass that data root, or rebuild "
                            "the gtdb")


def check_scan_sizes(data_root: Path, records: list[ScanRecord], frames_path: Path, built_root: str) -> None:
    """Cheap first check of a data root against a frames table: every scan exists and has its recorded size."""
    for rec in records:
        path = data_root / rec.path
        if not path.is_file():
            raise InputError(path, f"missing: {frames_path} lists frame {rec.frame_id} (data root at build time: "
                                   f"{built_root})")
        if path.stat().st_size != rec.scan_bytes:
            raise _mismatch(path, rec, frames_path, built_root, "differs in size from")


def verify_scan(path: Path, record: ScanRecord, frames_path: Path, built_root: str) -> None:
    """The scan at `path` has the content the frames table recorded."""
    if path.stat().st_size != record.scan_bytes or file_sha256(path) != record.scan_sha256:
        raise _mismatch(path, record, frames_path, built_root, "differs in content from")


def read_shapes(path: Path, gtdb_fingerprint: str, objects_path: Path) -> pa.Table:
    """A shapes table, refused unless it was assembled from the objects table (fingerprint) it is used with."""
    table = read_table(path, SHAPES_SCHEMA)
    made_from = table_fingerprint(path, table_metadata(path), "gtdb_fingerprint")
    if made_from != gtdb_fingerprint:
        raise InputError(path, f"was assembled from another gtdb than {objects_path}; rerun assemble-shapes on it")
    return table
