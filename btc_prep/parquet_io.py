"""Parquet conventions shared by every table btc_prep writes: metadata, flat point lists, fixed writer options
with page checksums, and reads that verify them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from . import __version__
from .errors import InputError
from .runtime import atomic_path

METADATA_KEY = b"btcdet"


def with_metadata(table: pa.Table, meta: dict) -> pa.Table:
    """Attach our JSON metadata (sorted keys, so the bytes do not depend on dict order)."""
    meta = {**meta, "version": __version__}
    return table.replace_schema_metadata({METADATA_KEY: json.dumps(meta, sort_keys=True).encode()})


# Fixed so the same table always gives the same bytes; page CRCs let a reader notice a corrupted data page
# whose footer is intact (it would otherwise decode as garbage values).
WRITE_OPTIONS = dict(compression="zstd", use_dictionary=False, write_statistics=True, write_page_checksum=True)


def write_table(table: pa.Table, path: str | Path) -> None:
    """Write a Parquet file in place (callers stage it: `atomic_path`, `OutputStage.file`)."""
    pq.write_table(table, path, **WRITE_OPTIONS)


def table_writer(path: str | Path, schema: pa.Schema) -> pq.ParquetWriter:
    """A streaming writer with the same options as write_table (one row group per write)."""
    return pq.ParquetWriter(path, schema, **WRITE_OPTIONS)


def write_table_atomic(table: pa.Table, path: str | Path) -> None:
    """Write under a temp name and rename: no partial file is ever visible."""
    with atomic_path(path) as tmp:
        write_table(table, tmp)


def table_metadata(path: str | Path) -> dict:
    """Our metadata dict of a Parquet file; InputError if the file is not one of ours."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "Parquet file not found")
    try:
        meta = pq.read_schema(path).metadata or {}
    except (pa.ArrowInvalid, OSError) as err:
        raise InputError(path, f"not a readable Parquet file ({err})") from None
    if METADATA_KEY not in meta:
        raise InputError(path, "Parquet file has no btcdet metadata (not written by btc-prep)")
    return json.loads(meta[METADATA_KEY])


def read_table(path: str | Path, schema: str | None = None) -> pa.Table:
    """Read one of our tables, checking the schema tag when given (e.g. 'btcdet.gtdb/1')."""
    meta = table_metadata(path)
    if schema is not None and meta.get("schema") != schema:
        raise InputError(path, f"schema {meta.get('schema')!r}, expected {schema!r}")
    return read_verified(path)


def read_verified(path: str | Path, **kwargs) -> pa.Table:
    """pq.read_table with page checksums verified; a damaged file is an InputError naming it."""
    try:
        return pq.read_table(path, page_checksum_verification=True, **kwargs)
    except (pa.ArrowInvalid, OSError) as err:
        raise InputError(path, f"corrupt Parquet file ({err}); rebuild it with the stage that wrote it") from None


def list_column(chunks: list[np.ndarray], dtype=np.float32) -> pa.Array:
    """A list<dtype> column from per-row arrays, each flattened (e.g. N x 4 points -> 4N values)."""
    lengths = np.array([c.size for c in chunks], dtype=np.int64)
    offsets = np.zeros(len(chunks) + 1, dtype=np.int32 if lengths.sum() < 2**31 else np.int64)
    np.cumsum(lengths, out=offsets[1:])
    values = np.concatenate([c.ravel() for c in chunks]).astype(dtype) if chunks else np.zeros(0, dtype)
    list_type = pa.ListArray if offsets.dtype == np.int32 else pa.LargeListArray
    return list_type.from_arrays(pa.array(offsets), pa.array(values))


def flat_list_column(table: pa.Table, column: str, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(values (total, width), row offsets in points (rows + 1,)) of a flattened list column."""
    col = table.column(column).combine_chunks()
    offsets = np.asarray(col.offsets, dtype=np.int64)
    values = np.asarray(col.values, dtype=np.float32)
    start = offsets[0]
    return values[start:offsets[-1]].reshape(-1, width), (offsets - start) // width


def row_list(table: pa.Table, column: str, index: int, width: int) -> np.ndarray:
    """One row of a flattened list column as an (N, width) float32 array."""
    return np.asarray(table.column(column)[index].values, dtype=np.float32).reshape(-1, width)
