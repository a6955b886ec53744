"""The assemble-shapes stage: run a shape heuristic (btc_prep/heuristic.py, or the released-code variant in
btc_prep/shapes_released.py) for every target object of a gtdb and write out_dir/shapes_{split}.parquet.

Sources come from the training split only (objects_train; Waymo's objects_training). The work is cut into chunks of targets, each committed to its own file
under a key of the inputs and parameters, so a killed run resumes where it stopped and still gives the bytes
of an uninterrupted run. Chunks run in forked workers, which share the parent's source pools copy-on-write.
docs/shapes.md describes the table and the options.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from tqdm import tqdm

from . import __version__
from .errors import InputError
from .gtdb import DEFAULT_TARGETS, GtdbObjects, open_objects, train_split_of
# PaperHeuristic and ShapeConfig are re-exported: with assemble_shapes they are what a caller of the stage needs.
from .heuristic import Assembly, ObjectSet, PaperHeuristic, Selection, ShapeConfig, SourcePool
from .kitti import DETECTION_CLASSES, require_object_classes
from .parquet_io import flat_list_column, list_column, read_verified, table_writer, with_metadata, write_table_atomic
from .provenance import SHAPES_SCHEMA
from .runtime import OutputStage, process_pool, write_bytes_atomic

__all__ = ["SHAPES_ARROW_SCHEMA", "SHAPES_SCHEMA", "Heuristic", "PaperHeuristic", "ShapeConfig", "SplitSummary",
           "assemble_shapes", "objects_from_table", "resolve_classes"]

_ABORT_ENV = "BTCDET_SHAPES_ABORT_AFTER"       # test hook: hard-exit after this many chunks (simulates a kill)
SHAPES_ARROW_SCHEMA = pa.schema([
    ("frame_id", pa.string()), ("object_index", pa.int32()), ("class", pa.string()),
    ("num_own", pa.int32()), ("num_borrowed", pa.int32()), ("points", pa.list_(pa.float32())),
    ("source_frame_ids", pa.list_(pa.string())), ("source_object_indices", pa.list_(pa.int32())),
    ("borrowed_counts", pa.list_(pa.int32())), ("h_chamfer", pa.list_(pa.float64())),
    ("h_iou", pa.list_(pa.float64())), ("h_extra", pa.list_(pa.float64())), ("h_total", pa.list_(pa.float64())),
])


class Heuristic(Protocol):
    """What the runner needs of a heuristic (PaperHeuristic, shapes_released.ReleasedHeuristic)."""

    name: str

    def params(self) -> dict:
        """Everything that changes the result, for the run's key and the table's metadata (JSON-serialisable)."""

    def build_pool(self, cls: str, objects: ObjectSet) -> SourcePool: ...

    def process(self, cls: str, own: np.ndarray, mirrored: np.ndarray, dims: np.ndarray, pool: SourcePool,
                exclude: int) -> tuple[Selection, Assembly]: ...


def objects_from_table(table: pa.Table, classes: tuple[str, ...] | None = None) -> ObjectSet:
    """The rows of a gtdb objects table (of the given classes, table order) as an ObjectSet."""
    if classes is not None:
        table = table.filter(pc.is_in(table.column("class"), value_set=pa.array(list(classes), pa.string())))
    own_v, own_o = flat_list_column(table, "points", 4)
    mir_v, mir_o = flat_list_column(table, "mirrored", 4)
    dims = np.stack([table.column(c).to_numpy() for c in ("box_l", "box_w", "box_h")], axis=1) \
        if table.num_rows else np.zeros((0, 3))
    return ObjectSet(np.array(table.column("frame_id").to_pylist(), dtype=object),
                     table.column("object_index").to_numpy().astype(np.int32),
                     np.array(table.column("class").to_pylist(), dtype=object), dims.astype(np.float64),
                     table.column("num_points").to_numpy().astype(np.int32),
                     np.ascontiguousarray(own_v[:, :3]), own_o, np.ascontiguousarray(mir_v[:, :3]), mir_o)


def _read_objects(gtdb_dir: Path, split: str) -> GtdbObjects:
    """The split's objects (the right table of the right split, with provenance) with the columns needed here."""
    gtdb = open_objects(gtdb_dir, split)
    missing = {"frame_id", "object_index", "class", "box_l", "box_w", "box_h", "num_points", "points",
               "mirrored"} - set(gtdb.objects.column_names)
    if missing:
        raise InputError(gtdb.objects_path, f"objects table lacks columns {sorted(missing)}")
    return gtdb


def resolve_classes(classes: tuple[str, ...] | None, source_path: Path, source_table: pa.Table,
                    dataset: str = "kitti") -> tuple[str, ...]:
    """The classes to assemble: the given ones, each a class of `dataset` and present among the sources, or by
    default those of the dataset's DETECTION_CLASSES that the source table holds. A class without sources would
    give an empty table."""
    present = set(source_table.column("class").to_pylist())
    if classes is None:
        defaults = DETECTION_CLASSES[dataset]
        chosen = tuple(c for c in defaults if c in present)
        if not chosen:
            raise InputError(source_path, f"holds none of the default classes {', '.join(defaults)}")
        return chosen
    if not classes:
        raise InputError(source_path, "no classes given")
    require_object_classes(classes, source_path, dataset)
    for c in classes:
        if c not in present:
            raise InputError(source_path, f"holds no {c} objects (it holds {', '.join(sorted(present)) or 'none'})")
    return tuple(classes)


@dataclass(frozen=True)
class SplitSummary:
    split: str
    path: Path
    targets: int
    chunks: int
    chunks_reused: int
    with_sources: int             # targets that got at least one source
    borrowed_points: int


@dataclass
class _Job:
    """What every chunk needs; set before forking so workers share the pools (copy-on-write)."""

    heuristic: Heuristic
    pools: dict[str, SourcePool]
    targets: ObjectSet
    exclude_self: bool
    work_dir: Path
    chunk_size: int


_JOB: _Job | None = None


def _chunk_path(work_dir: Path, index: int) -> Path:
    return work_dir / f"chunk_{index:05d}.parquet"


def _run_chunk(index: int) -> int:
    job = _JOB
    if job is None:
        raise RuntimeError("a chunk runs only inside assemble_shapes")
    lo = index * job.chunk_size
    hi = min(len(job.targets), lo + job.chunk_size)
    t = job.targets
    rows: dict[str, list] = {name: [] for name in SHAPES_ARROW_SCHEMA.names}
    for i in range(lo, hi):
        cls = str(t.cls[i])
        pool = job.pools[cls]
        exclude = pool.index_of(t.frame_id[i], t.object_index[i]) if job.exclude_self else -1
        selection, shape = job.heuristic.process(cls, t.own(i), t.mirrored(i), t.dims[i], pool, exclude)
        src = selection.sources
        rows["frame_id"].append(str(t.frame_id[i]))
        rows["object_index"].append(int(t.object_index[i]))
        rows["class"].append(cls)
        rows["num_own"].append(shape.num_own)
        rows["num_borrowed"].append(len(shape.points) - shape.num_own)
        rows["points"].append(shape.points.ravel())
        rows["source_frame_ids"].append([str(f) for f in pool.objects.frame_id[src]])
        rows["source_object_indices"].append([int(o) for o in pool.objects.object_index[src]])
        rows["borrowed_counts"].append(shape.borrowed_counts.tolist())
        for name, values in (("h_chamfer", selection.chamfer), ("h_iou", selection.iou),
                             ("h_extra", selection.extra), ("h_total", selection.total)):
            rows[name].append([float(v) for v in values])
    arrays = {name: pa.array(rows[name], type=SHAPES_ARROW_SCHEMA.field(name).type)
              for name in SHAPES_ARROW_SCHEMA.names if name != "points"}
    arrays["points"] = list_column(rows["points"]) if rows["points"] else pa.array([], pa.list_(pa.float32()))
    table = pa.table({name: arrays[name] for name in SHAPES_ARROW_SCHEMA.names}, schema=SHAPES_ARROW_SCHEMA)
    write_table_atomic(table, _chunk_path(job.work_dir, index))
    return index


def _prepare_work_dir(work_dir: Path, key: str, n_chunks: int) -> set[int]:
    """Reuse the finished chunks of a run with the same key; otherwise start the work dir afresh."""
    manifest = work_dir / "manifest.json"
    if manifest.is_file():
        try:
            same = json.loads(manifest.read_text()).get("key") == key
        except (json.JSONDecodeError, OSError):
            same = False
        if same:
            for stale in work_dir.glob(".*.tmp*"):
                stale.unlink()
            return {i for i in range(n_chunks) if _chunk_path(work_dir, i).is_file()}
    if work_dir.exists():
        shutil.rmtree(work_dir)
    work_dir.mkdir(parents=True)
    write_bytes_atomic(manifest, json.dumps({"key": key, "chunks": n_chunks}, sort_keys=True).encode())
    return set()


def assemble_shapes(gtdb_dir: str | Path, out_dir: str | Path, heuristic: Heuristic,
                    targets: tuple[str, ...] | None = None, classes: tuple[str, ...] | None = None,
                    workers: int = 1, chunk_size: int = 64, progress: bool = False,
                    stop_after_chunks: int | None = None) -> list[SplitSummary]:
    """Write out_dir/shapes_{split}.parquet for each target split (default: the dataset's DEFAULT_TARGETS);
    sources come from the training split only (objects_train, Waymo's objects_training).

    Resumable: chunks of `chunk_size` targets are committed to out_dir/.shapes_work/{split}/ under a key of the
    inputs and parameters; a rerun skips finished chunks, and the final table has the same bytes as an
    uninterrupted run's. The tables of all target splits appear together, at the end. stop_after_chunks
    (tests) returns early after that many new chunks, leaving the work and writing no table.
    classes: None = the default classes the gtdb holds (see resolve_classes).
    """
    global _JOB
    gtdb_dir, out_dir = Path(gtdb_dir), Path(out_dir)
    if chunk_size < 1 or workers < 1:
        raise ValueError("chunk_size and workers must be >= 1")
    source_split = train_split_of(gtdb_dir)
    source_gtdb = _read_objects(gtdb_dir, source_split)
    if source_gtdb.train_split != source_split:
        raise InputError(source_gtdb.objects_path, f"holds {source_gtdb.dataset} objects, whose training split is "
                                                   f"{source_gtdb.train_split!r}")
    targets = DEFAULT_TARGETS[source_gtdb.dataset] if targets is None else targets
    target_gtdbs = {split: source_gtdb if split == source_split else _read_objects(gtdb_dir, split)
                    for split in targets}
    finals = {split: out_dir / f"shapes_{split}.parquet" for split in targets}
    work_root = out_dir / ".shapes_work"
    inputs = sorted({p for g in (source_gtdb, *target_gtdbs.values()) for p in g.paths})
    with OutputStage(out_dir, inputs=inputs, outputs=[*finals.values(), work_root]) as stage:
        source_table = source_gtdb.objects
        classes = resolve_classes(classes, source_gtdb.objects_path, source_table, source_gtdb.dataset)
        train_fingerprint = source_gtdb.fingerprint
        target_tables = {split: g.objects for split, g in target_gtdbs.items()}
        sources = objects_from_table(source_table, classes)
        pools: dict[str, SourcePool] = {}
        for cls in classes:
            pools[cls] = heuristic.build_pool(cls, sources.take(np.flatnonzero(sources.cls == cls)))
        abort_after = int(os.environ.get(_ABORT_ENV, "0")) or None
        committed = 0
        summaries: list[SplitSummary] = []
        work_dirs = []
        for split in targets:
            target_set = objects_from_table(target_tables[split], classes)
            n_chunks = (len(target_set) + chunk_size - 1) // chunk_size
            params = {"schema": SHAPES_SCHEMA, "split": split, "source_split": source_split,
                      "classes": list(classes), "chunk_size": chunk_size, **heuristic.params()}
            fingerprints = {"gtdb_fingerprint": target_gtdbs[split].fingerprint,
                            "source_fingerprint": train_fingerprint}
            key_src = {**params, "version": __version__, **fingerprints}
            key = hashlib.sha256(json.dumps(key_src, sort_keys=True).encode()).hexdigest()
            work_dir = work_root / split
            done = _prepare_work_dir(work_dir, key, n_chunks)
            todo = [i for i in range(n_chunks) if i not in done]
            _JOB = _Job(heuristic, pools, target_set, split == source_split, work_dir, chunk_size)
            stop = False
            if stop_after_chunks is not None and committed + len(todo) > stop_after_chunks:
                stop = True
                todo = todo[:max(0, stop_after_chunks - committed)]
            try:
                with tqdm(total=n_chunks, initial=len(done), desc=f"assemble-shapes {split}", unit="chunk",
                          disable=not progress) as bar:
                    for _ in _map_chunks(todo, workers):
                        bar.update()
                        committed += 1
                        if abort_after is not None and committed >= abort_after:
                            os._exit(75)
            finally:
                _JOB = None
            if stop:
                stage.discard()
                return summaries
            meta = {**params, "table": "shapes", "fingerprint": key, **fingerprints}
            with_sources, borrowed = _write_final(work_dir, n_chunks, stage.file(finals[split]), meta)
            work_dirs.append(work_dir)
            summaries.append(SplitSummary(split, finals[split], len(target_set), n_chunks, len(done), with_sources,
                                          borrowed))
    for work_dir in work_dirs:
        shutil.rmtree(work_dir)
    if work_root.is_dir() and not any(work_root.iterdir()):
        work_root.rmdir()
    return summaries


def _write_final(work_dir: Path, n_chunks: int, path: Path, meta: dict) -> tuple[int, int]:
    """Stream the chunk files, in order, into one Parquet file (one row group per chunk) at `path`, a staged
    temp path. Streaming keeps memory at one chunk; the bytes depend only on the chunk files. Returns the
    number of targets with a source and the number of borrowed points.
    """
    schema = with_metadata(SHAPES_ARROW_SCHEMA.empty_table(), meta).schema
    with_sources = borrowed = 0
    with table_writer(path, schema) as out:
        for i in range(n_chunks):
            table = read_verified(_chunk_path(work_dir, i), schema=SHAPES_ARROW_SCHEMA)
            out.write_table(table.replace_schema_metadata(schema.metadata))
            n_src = pc.list_value_length(table.column("source_frame_ids")).to_numpy(zero_copy_only=False)
            with_sources += int((n_src > 0).sum())
            borrowed += int(table.column("num_borrowed").to_numpy().sum())
    return with_sources, borrowed


def _map_chunks(todo: list[int], workers: int) -> Iterator[int]:
    """Yield finished chunk indices.

    Fork, unlike runtime.map_frames' spawn: the workers share the source pools and their KD-trees built by the
    parent (copy-on-write) instead of each rebuilding or unpickling them. The heuristics run no threaded
    kernels, so the threads a fork does not copy are never needed in a worker; numba is set to one thread
    there as in every other pool (runtime.worker_init).
    """
    if workers == 1 or len(todo) <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        for i in todo:
            yield _run_chunk(i)
        return
    with process_pool(min(workers, len(todo)), "fork") as procs:
        yield from procs.imap_unordered(_run_chunk, todo)
