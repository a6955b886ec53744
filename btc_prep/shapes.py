"""Approximate complete object shapes (paper Sec. 3.1, Appendix B): pick source objects B for a target A with

    H(A, B) = sum_{x in P_A} min_{y in P_B} |x - y|  -  alpha * IoU(D_A, D_B)  +  beta / |Vox(P_B) \\ Vox(P_A)|

and assemble S-bar = A's points plus the points of the best B_1..B_3 that lie in voxels A does not occupy.
Everything is in the canonical box frame of the gtdb (centred, rotated by -yaw). docs/shapes.md explains the
terms, the edge cases and the defaults.

Speed: every source's cloud is sorted by voxel key and gets one cKDTree, shared by all targets (and by forked
workers). Per target, the cheap terms (size IoU, new voxels) are computed for all candidates in one vectorised
pass; the half-Chamfer is then found by an exact branch and bound: a first slice of A's (shuffled) points gives
every candidate a lower bound and an estimate, candidates are scored best-estimate first, and a candidate is
dropped as soon as its partial sum proves it cannot enter the current top k. The result equals an exhaustive
evaluation of the same candidate set (tests/test_shapes.py checks it against full distance matrices).
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing
import os
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
from scipy.spatial import cKDTree
from tqdm import tqdm

from . import __version__
from .errors import InputError
from .gtdb import GTDB_SCHEMA, objects_fingerprint
from .kitti import require_object_classes
from .parquet_io import flat_list_column, list_column, read_table, read_verified, table_writer, with_metadata, \
    write_table_atomic
from .provenance import SHAPES_SCHEMA
from .runtime import OutputStage, write_bytes_atomic

FIT_MODES = ("clip", "none")
CHAMFER_REDUCE = ("sum", "mean")
# Voxel indices are packed into one int64: 21 bits per axis, offset so negative indices stay positive.
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
# Size of the first slice of A's points that every candidate is scored on, and growth of later slices.
_FIRST_SLICE = 48
_SLICE_GROWTH = 2
# Relative slack so that near-ties are always evaluated in full and then ordered by (H, source index).
_TIE_SLACK = 1e-9


# (alpha, beta) per class: the ratios of the terms' spreads measured on the real KITTI sample (docs/shapes.md).
# Classes not listed use the Car values.
CLASS_WEIGHTS = {"Car": (400.0, 5500.0), "Cyclist": (900.0, 4500.0), "Pedestrian": (25.0, 55.0)}


@dataclass(frozen=True)
class ShapeConfig:
    """Parameters of the paper heuristic (defaults and their reasoning: docs/shapes.md).

    alpha: weight of the size-IoU term. beta: numerator of the new-voxel term; None = the class's value in
    CLASS_WEIGHTS (PaperHeuristic fills them in per class). voxel_size: edge (m) of the 3-D
    cubic voxels of Vox(.). topk: candidates kept per target by size IoU (None = no prefilter, exhaustive).
    min_points: a source needs at least this many LiDAR points of its own. num_sources: k of the top-k.
    fit: "clip" considers (for the new-voxel term and for borrowing) only B's voxels whose centre lies in A's
    box; "none" takes B's voxels wherever they are. chamfer_reduce: "sum" (paper) or "mean" over A's points.
    ground_clearance: points with z < -h/2 + clearance are left out of matching and borrowing (A's own points
    always stay in S-bar).
    """

    alpha: float | None = None
    beta: float | None = None
    voxel_size: float = 0.1
    topk: int | None = 256
    min_points: int = 20
    num_sources: int = 3
    fit: str = "clip"
    chamfer_reduce: str = "sum"
    ground_clearance: float = 0.0

    def __post_init__(self) -> None:
        if self.fit not in FIT_MODES:
            raise ValueError(f"fit must be one of {FIT_MODES}, got {self.fit!r}")
        if self.chamfer_reduce not in CHAMFER_REDUCE:
            raise ValueError(f"chamfer_reduce must be one of {CHAMFER_REDUCE}, got {self.chamfer_reduce!r}")
        if not self.voxel_size > 0:
            raise ValueError(f"voxel_size must be > 0, got {self.voxel_size}")
        if self.topk is not None and self.topk < 1:
            raise ValueError(f"topk must be >= 1 or None, got {self.topk}")
        if self.num_sources < 1 or self.min_points < 0:
            raise ValueError("num_sources must be >= 1 and min_points >= 0")

    def for_class(self, cls: str) -> "ShapeConfig":
        """This config with alpha / beta left as None filled in from CLASS_WEIGHTS."""
        alpha, beta = CLASS_WEIGHTS.get(cls, CLASS_WEIGHTS["Car"])
        return replace(self, alpha=alpha if self.alpha is None else self.alpha,
                       beta=beta if self.beta is None else self.beta)


# ----------------------------------------------------------------------------------------------
# the three terms on plain arrays
def size_iou(dims_a: np.ndarray, dims_b: np.ndarray) -> np.ndarray:
    """IoU of boxes placed at the same centre and yaw, from their sizes: (3,) vs (N, 3) (l, w, h) -> (N,)."""
    dims_a = np.asarray(dims_a, dtype=np.float64).reshape(3)
    dims_b = np.asarray(dims_b, dtype=np.float64).reshape(-1, 3)
    inter = np.prod(np.minimum(dims_a, dims_b), axis=1)
    union = np.prod(dims_a) + np.prod(dims_b, axis=1) - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def voxel_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """(N, 3) points -> (N, 3) int64 voxel indices; voxel i spans [i * size, (i + 1) * size) on each axis."""
    return np.floor(np.asarray(points, dtype=np.float64)[:, :3] / voxel_size).astype(np.int64)


def pack_voxels(ijk: np.ndarray) -> np.ndarray:
    """(N, 3) int64 voxel indices -> (N,) int64 keys (order-preserving per axis, lexicographic i, j, k)."""
    shifted = np.asarray(ijk, dtype=np.int64) + _KEY_OFFSET
    if len(shifted) and (shifted.min() < 0 or shifted.max() >= (1 << _KEY_BITS)):
        raise ValueError("voxel index out of range: points too far from the box centre for this voxel size")
    return (shifted[:, 0] << (2 * _KEY_BITS)) | (shifted[:, 1] << _KEY_BITS) | shifted[:, 2]


def voxel_keys(points: np.ndarray, voxel_size: float, bev: bool = False) -> np.ndarray:
    """Packed voxel keys of points; bev=True ignores z (2-D cells, as the released code uses)."""
    ijk = voxel_indices(points, voxel_size)
    if bev:
        ijk[:, 2] = 0
    return pack_voxels(ijk)


def in_box(points: np.ndarray, dims: np.ndarray) -> np.ndarray:
    """(N,) bool: canonical-frame point inside the centred box of size dims (faces inclusive)."""
    half = np.asarray(dims, dtype=np.float64).reshape(3) / 2.0
    return (np.abs(np.asarray(points, dtype=np.float64)[:, :3]) <= half).all(axis=1)


def half_chamfer(a: np.ndarray, b: np.ndarray) -> float:
    """sum over a of the distance to the nearest point of b (0 for empty a; inf for empty b, non-empty a)."""
    if len(a) == 0:
        return 0.0
    if len(b) == 0:
        return float("inf")
    dist, _ = cKDTree(np.asarray(b, dtype=np.float64)[:, :3]).query(np.asarray(a, dtype=np.float64)[:, :3])
    return float(dist.sum())


def comparison_cloud(own: np.ndarray, mirrored: np.ndarray, dims: np.ndarray, ground_clearance: float
                     ) -> np.ndarray:
    """The cloud H compares: own plus mirrored points (xyz, float64), minus those below the ground clearance."""
    cloud = np.concatenate([np.asarray(own, dtype=np.float64)[:, :3].reshape(-1, 3),
                            np.asarray(mirrored, dtype=np.float64)[:, :3].reshape(-1, 3)])
    if ground_clearance > 0:
        cloud = cloud[cloud[:, 2] >= -float(dims[2]) / 2.0 + ground_clearance]
    return cloud


# ----------------------------------------------------------------------------------------------
# objects
@dataclass
class ObjectSet:
    """Columnar objects (one row per object): ids, LiDAR box sizes and canonical points (xyz, float32)."""

    frame_id: np.ndarray          # (n,) object (str)
    object_index: np.ndarray      # (n,) int32
    cls: np.ndarray               # (n,) object (str)
    dims: np.ndarray              # (n, 3) float64 l, w, h
    num_points: np.ndarray        # (n,) int32, own LiDAR points
    own_values: np.ndarray        # (sum, 3) float32
    own_offsets: np.ndarray       # (n + 1,) int64
    mir_values: np.ndarray        # (sum, 3) float32
    mir_offsets: np.ndarray       # (n + 1,) int64

    def __len__(self) -> int:
        return len(self.frame_id)

    def own(self, i: int) -> np.ndarray:
        return self.own_values[self.own_offsets[i]:self.own_offsets[i + 1]]

    def mirrored(self, i: int) -> np.ndarray:
        return self.mir_values[self.mir_offsets[i]:self.mir_offsets[i + 1]]

    @classmethod
    def from_lists(cls, frame_id: list[str], object_index: list[int], classes: list[str], dims: np.ndarray,
                   own: list[np.ndarray], mirrored: list[np.ndarray] | None = None) -> "ObjectSet":
        """Build from per-object arrays (tests, benchmarks). num_points = len(own[i])."""
        mirrored = mirrored if mirrored is not None else [np.zeros((0, 3), np.float32)] * len(own)

        def pack(arrs):
            arrs = [np.asarray(a, dtype=np.float32)[:, :3].reshape(-1, 3) for a in arrs]
            offsets = np.zeros(len(arrs) + 1, dtype=np.int64)
            offsets[1:] = np.cumsum([len(a) for a in arrs])
            values = np.concatenate(arrs) if arrs else np.zeros((0, 3), np.float32)
            return values, offsets

        own_v, own_o = pack(own)
        mir_v, mir_o = pack(mirrored)
        return cls(np.array(frame_id, dtype=object), np.asarray(object_index, dtype=np.int32),
                   np.array(classes, dtype=object), np.asarray(dims, dtype=np.float64).reshape(-1, 3),
                   np.diff(own_o).astype(np.int32), own_v, own_o, mir_v, mir_o)

    def take(self, index: np.ndarray) -> "ObjectSet":
        index = np.asarray(index, dtype=np.int64)

        def gather(values, offsets):
            lens = offsets[index + 1] - offsets[index]
            new_off = np.zeros(len(index) + 1, dtype=np.int64)
            new_off[1:] = np.cumsum(lens)
            return values[_ranges(offsets[index], lens)], new_off

        own_v, own_o = gather(self.own_values, self.own_offsets)
        mir_v, mir_o = gather(self.mir_values, self.mir_offsets)
        return ObjectSet(self.frame_id[index], self.object_index[index], self.cls[index], self.dims[index],
                         self.num_points[index], own_v, own_o, mir_v, mir_o)


def _ranges(starts: np.ndarray, lens: np.ndarray) -> np.ndarray:
    """Concatenation of arange(s, s + n) for each (s, n), without a Python loop."""
    starts = np.asarray(starts, dtype=np.int64)
    lens = np.asarray(lens, dtype=np.int64)
    total = int(lens.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    shift = np.repeat(starts - (np.cumsum(lens) - lens), lens)
    return shift + np.arange(total, dtype=np.int64)


@dataclass
class Target:
    """A target object A prepared for scoring."""

    dims: np.ndarray              # (3,) l, w, h
    cloud: np.ndarray             # (n, 3) float64 comparison cloud, in a fixed shuffled order
    vox: np.ndarray               # sorted unique int64 voxel keys of the cloud


def make_target(own: np.ndarray, mirrored: np.ndarray, dims: np.ndarray, voxel_size: float,
                ground_clearance: float = 0.0, bev: bool = False) -> Target:
    cloud = comparison_cloud(own, mirrored, dims, ground_clearance)
    # A fixed shuffle makes every slice of A a fair sample, so partial sums give early, honest bounds.
    cloud = cloud[np.random.default_rng(len(cloud)).permutation(len(cloud))]
    return Target(np.asarray(dims, dtype=np.float64).reshape(3), np.ascontiguousarray(cloud),
                  np.unique(voxel_keys(cloud, voxel_size, bev)))


class SourcePool:
    """Source objects of one class: clouds sorted by voxel key, one cKDTree each, built once."""

    def __init__(self, objects: ObjectSet, voxel_size: float, min_points: int, ground_clearance: float = 0.0,
                 bev: bool = False):
        self.objects = objects
        self.dims = objects.dims
        n = len(objects)
        clouds, keys = [], []
        for i in range(n):
            cloud = comparison_cloud(objects.own(i), objects.mirrored(i), objects.dims[i], ground_clearance)
            k = voxel_keys(cloud, voxel_size, bev)
            order = np.argsort(k, kind="stable")
            clouds.append(cloud[order])
            keys.append(k[order])
        self.offsets = np.zeros(n + 1, dtype=np.int64)
        self.offsets[1:] = np.cumsum([len(c) for c in clouds])
        self.cloud = np.ascontiguousarray(np.concatenate(clouds) if clouds else np.zeros((0, 3)))
        self.keys = np.concatenate(keys) if keys else np.zeros(0, dtype=np.int64)
        sizes = np.diff(self.offsets)
        # Voxel level: each source's distinct voxels (sorted), their centres, and where their points start.
        starts = np.ones(len(self.keys), dtype=bool)
        starts[1:] = self.keys[1:] != self.keys[:-1]
        starts[self.offsets[:-1][sizes > 0]] = True
        self.vstart = np.append(np.flatnonzero(starts), len(self.keys))
        self.vkeys = self.keys[self.vstart[:-1]]
        self.voffsets = np.searchsorted(self.vstart[:-1], self.offsets)
        self.num_voxels = np.diff(self.voffsets)
        ijk = np.floor(self.cloud[self.vstart[:-1]] / voxel_size)
        if bev:
            ijk[:, 2] = 0
        self.vcentre = (ijk + 0.5) * voxel_size
        self.valid = (objects.num_points >= min_points) & (sizes > 0)
        self.trees: list[cKDTree | None] = [
            cKDTree(self.cloud[self.offsets[i]:self.offsets[i + 1]]) if self.valid[i] else None for i in range(n)]
        self._index = {(str(f), int(o)): i for i, (f, o) in enumerate(zip(objects.frame_id, objects.object_index))}

    def __len__(self) -> int:
        return len(self.dims)

    def index_of(self, frame_id: str, object_index: int) -> int:
        """Pool index of an object, or -1."""
        return self._index.get((str(frame_id), int(object_index)), -1)

    def source_cloud(self, i: int) -> np.ndarray:
        return self.cloud[self.offsets[i]:self.offsets[i + 1]]


def new_voxels(pool: SourcePool, cand: np.ndarray, occupied: np.ndarray, clip_dims: np.ndarray | None
               ) -> np.ndarray:
    """For each candidate: its voxels not in `occupied` (sorted keys), if clip_dims: only voxels whose centre
    lies in the centred box of that size."""
    lens = pool.voffsets[cand + 1] - pool.voffsets[cand]
    idx = _ranges(pool.voffsets[cand], lens)
    fresh = _not_in(pool.vkeys[idx], occupied)
    if clip_dims is not None:
        fresh &= in_box(pool.vcentre[idx], clip_dims)
    return np.bincount(np.repeat(np.arange(len(cand)), lens)[fresh], minlength=len(cand)).astype(np.int64)


def new_voxels_clipped_points(pool: SourcePool, cand: np.ndarray, occupied: np.ndarray, dims: np.ndarray
                              ) -> np.ndarray:
    """For each candidate: distinct voxels of its points inside the centred box `dims`, not in `occupied`."""
    lens = pool.offsets[cand + 1] - pool.offsets[cand]
    idx = _ranges(pool.offsets[cand], lens)
    keys = pool.keys[idx]
    fresh = _not_in(keys, occupied) & in_box(pool.cloud[idx], dims)
    seg = np.repeat(np.arange(len(cand)), lens)
    kk, ss = keys[fresh], seg[fresh]
    if len(kk) == 0:
        return np.zeros(len(cand), dtype=np.int64)
    # Each source's points are sorted by key, so distinct voxels are the starts of runs.
    start = np.ones(len(kk), dtype=bool)
    start[1:] = (kk[1:] != kk[:-1]) | (ss[1:] != ss[:-1])
    return np.bincount(ss[start], minlength=len(cand)).astype(np.int64)


def _not_in(keys: np.ndarray, sorted_keys: np.ndarray) -> np.ndarray:
    if len(sorted_keys) == 0:
        return np.ones(len(keys), dtype=bool)
    pos = np.minimum(np.searchsorted(sorted_keys, keys), len(sorted_keys) - 1)
    return sorted_keys[pos] != keys


def top_k_desc(scores: np.ndarray, k: int) -> np.ndarray:
    """Positions of the k largest scores, ties broken by the lower position; returned in position order."""
    n = len(scores)
    if k >= n:
        return np.arange(n)
    kth = np.partition(scores, n - k)[n - k]
    above = np.flatnonzero(scores > kth)
    tied = np.flatnonzero(scores == kth)[:k - len(above)]
    return np.sort(np.concatenate([above, tied]))


@dataclass(frozen=True)
class Selection:
    """The chosen sources of one target, best first, with the raw terms of H."""

    sources: np.ndarray           # (k,) int64 pool indices
    chamfer: np.ndarray           # (k,) half-Chamfer, summed (or averaged, per config) over A's points
    iou: np.ndarray               # (k,) size IoU
    extra: np.ndarray             # (k,) new voxels B adds
    total: np.ndarray             # (k,) H
    num_candidates: int = 0       # candidates scored (after prefilter and validity)
    num_full: int = 0             # candidates whose half-Chamfer was evaluated over all of A's points

    @classmethod
    def empty(cls) -> "Selection":
        z = np.zeros(0)
        return cls(np.zeros(0, dtype=np.int64), z, z, z, z)


def _slices(n: int) -> list[tuple[int, int]]:
    out, lo, size = [], 0, _FIRST_SLICE
    while lo < n:
        out.append((lo, min(n, lo + size)))
        lo, size = lo + size, size * _SLICE_GROWTH
    return out


def candidates(target: Target, pool: SourcePool, config: ShapeConfig, exclude: int = -1) -> np.ndarray:
    """Valid sources other than `exclude`, prefiltered to the top-K by size IoU (pool order)."""
    valid = pool.valid.copy()
    if exclude >= 0:
        valid[exclude] = False
    cand = np.flatnonzero(valid)
    if config.topk is not None and len(cand) > config.topk:
        cand = cand[top_k_desc(size_iou(target.dims, pool.dims[cand]), config.topk)]
    return cand


def select_sources(target: Target, pool: SourcePool, config: ShapeConfig, exclude: int = -1) -> Selection:
    """The top-k sources by (H, pool index) among the prefiltered candidates; exact for that candidate set."""
    if config.alpha is None or config.beta is None:
        raise ValueError("alpha and beta must be set: use ShapeConfig.for_class(cls)")
    cand = candidates(target, pool, config, exclude)
    iou = size_iou(target.dims, pool.dims[cand])
    extra = new_voxels(pool, cand, target.vox, target.dims if config.fit == "clip" else None)
    keep = extra > 0                           # beta / 0 = inf: B adds nothing, never chosen
    cand, iou, extra = cand[keep], iou[keep], extra[keep]
    cheap = -config.alpha * iou + config.beta / extra
    n_a = len(target.cloud)
    scale = 1.0 / n_a if (config.chamfer_reduce == "mean" and n_a) else 1.0
    k = config.num_sources
    if len(cand) == 0:
        return Selection.empty()
    if n_a == 0:                               # empty sum: H is the two box/voxel terms
        order = np.lexsort((cand, cheap))[:k]
        return Selection(cand[order], np.zeros(len(order)), iou[order], extra[order].astype(np.float64),
                         cheap[order], len(cand), 0)

    slices = _slices(n_a)
    lo0, hi0 = slices[0]
    first = np.array([pool.trees[c].query(target.cloud[lo0:hi0])[0].sum() for c in cand])
    estimate = first * (n_a / hi0) * scale + cheap
    best: list[tuple[float, int, int, float]] = []     # (H, source, position in cand, chamfer sum)
    num_full = 0
    for pos in np.lexsort((cand, estimate)):
        h_k = best[-1][0] if len(best) == k else np.inf
        slack = _TIE_SLACK * (abs(h_k) + 1.0)
        if first[pos] * scale + cheap[pos] > h_k + slack:
            continue
        budget = (h_k + slack - cheap[pos]) / scale
        total = first[pos]
        tree = pool.trees[cand[pos]]
        for lo, hi in slices[1:]:
            remaining = budget - total
            dist, _ = tree.query(target.cloud[lo:hi], distance_upper_bound=remaining if remaining > 0 else 0.0)
            if not np.isfinite(dist).all():    # one point alone is farther than the whole remaining budget
                total = np.inf
                break
            total += dist.sum()
            if total > budget:
                break
        if total > budget:
            continue
        num_full += 1
        entry = (total * scale + cheap[pos], int(cand[pos]), int(pos), float(total))
        best.append(entry)
        best.sort(key=lambda e: (e[0], e[1]))
        del best[k:]
    pos = np.array([e[2] for e in best], dtype=np.int64)
    return Selection(cand[pos], np.array([e[3] * scale for e in best]), iou[pos],
                     extra[pos].astype(np.float64), np.array([e[0] for e in best]), len(cand), num_full)


def borrowed_points(target: Target, pool: SourcePool, source: int, config: ShapeConfig) -> np.ndarray:
    """The points of a source that fill A's shape miss: those in its voxels that A does not occupy (with clip:
    only voxels whose centre lies in A's box, so no borrowed point is more than voxel_size / 2 outside it)."""
    v = np.arange(pool.voffsets[source], pool.voffsets[source + 1])
    fresh = _not_in(pool.vkeys[v], target.vox)
    if config.fit == "clip":
        fresh &= in_box(pool.vcentre[v], target.dims)
    v = v[fresh]
    return pool.cloud[_ranges(pool.vstart[v], pool.vstart[v + 1] - pool.vstart[v])]


@dataclass(frozen=True)
class Assembly:
    """S-bar of one target: own (+ mirrored) points first, then the borrowed points of each source in order."""

    points: np.ndarray            # (num_own + num_borrowed, 3) float32
    num_own: int
    borrowed_counts: np.ndarray   # (k,) int32, points taken from each chosen source


def assemble(own: np.ndarray, mirrored: np.ndarray, target: Target, pool: SourcePool, selection: Selection,
             config: ShapeConfig) -> Assembly:
    own_xyz = np.asarray(own, dtype=np.float32)[:, :3].reshape(-1, 3)
    mir_xyz = np.asarray(mirrored, dtype=np.float32)[:, :3].reshape(-1, 3)
    parts = [own_xyz, mir_xyz]
    counts = []
    for s in selection.sources:
        pts = borrowed_points(target, pool, int(s), config)
        parts.append(pts.astype(np.float32))
        counts.append(len(pts))
    return Assembly(np.concatenate(parts), len(own_xyz) + len(mir_xyz), np.asarray(counts, dtype=np.int32))


# ----------------------------------------------------------------------------------------------
# exhaustive reference (full distance matrices, Python sets): for tests and the benchmark baseline
@dataclass(frozen=True)
class PairTerms:
    chamfer: float
    iou: float
    extra: int
    total: float


def brute_force_terms(a_cloud: np.ndarray, a_dims: np.ndarray, b_cloud: np.ndarray, b_dims: np.ndarray,
                      config: ShapeConfig) -> PairTerms:
    """H(A, B) by direct evaluation: dense distance matrix, corner-based box overlap, voxel sets."""
    a = np.asarray(a_cloud, dtype=np.float64)[:, :3]
    b = np.asarray(b_cloud, dtype=np.float64)[:, :3]
    chamfer = 0.0
    for lo in range(0, len(a), 512):
        d2 = ((a[lo:lo + 512, None, :] - b[None, :, :]) ** 2).sum(axis=-1)
        chamfer += float(np.sqrt(d2.min(axis=1)).sum()) if len(b) else np.inf
    if config.chamfer_reduce == "mean" and len(a):
        chamfer /= len(a)
    lo_a, hi_a = -np.asarray(a_dims) / 2, np.asarray(a_dims) / 2
    lo_b, hi_b = -np.asarray(b_dims) / 2, np.asarray(b_dims) / 2
    inter = float(np.prod(np.clip(np.minimum(hi_a, hi_b) - np.maximum(lo_a, lo_b), 0, None)))
    iou = inter / (float(np.prod(a_dims)) + float(np.prod(b_dims)) - inter)
    vox_a = {tuple(v) for v in np.floor(a / config.voxel_size).astype(int)}
    vox_b = {tuple(v) for v in np.floor(b / config.voxel_size).astype(int)}
    if config.fit == "clip":
        vox_b = {v for v in vox_b if all(abs((i + 0.5) * config.voxel_size) <= h for i, h in zip(v, hi_a))}
    extra = len(vox_b - vox_a)
    total = chamfer - config.alpha * iou + (config.beta / extra if extra else np.inf)
    return PairTerms(chamfer, iou, extra, total)


def brute_force_select(target: Target, pool: SourcePool, config: ShapeConfig, exclude: int = -1
                       ) -> list[tuple[int, PairTerms]]:
    """Top-k (source, terms) by (H, index) over the same candidates as select_sources, evaluated directly."""
    scored = []
    for c in candidates(target, pool, config, exclude):
        terms = brute_force_terms(target.cloud, target.dims, pool.source_cloud(int(c)), pool.dims[c], config)
        if np.isfinite(terms.total):
            scored.append((terms.total, int(c), terms))
    scored.sort(key=lambda e: (e[0], e[1]))
    return [(c, t) for _, c, t in scored[:config.num_sources]]


# ----------------------------------------------------------------------------------------------
# the heuristic as the runner uses it (the released-code variant in shapes_released.py has the same methods)
class PaperHeuristic:
    """H of the paper with a ShapeConfig; one pool per class, one call per target."""

    name = "paper"

    def __init__(self, config: ShapeConfig):
        self.config = config

    def params(self) -> dict:
        fields = self.config.__dataclass_fields__
        per_class = {c: [self.config.for_class(c).alpha, self.config.for_class(c).beta] for c in CLASS_WEIGHTS}
        return {"heuristic": self.name, **{k: getattr(self.config, k) for k in fields},
                "alpha_beta_per_class": per_class}

    def build_pool(self, cls: str, objects: ObjectSet) -> SourcePool:
        c = self.config
        return SourcePool(objects, c.voxel_size, c.min_points, c.ground_clearance)

    def process(self, cls: str, own: np.ndarray, mirrored: np.ndarray, dims: np.ndarray, pool: SourcePool,
                exclude: int) -> tuple[Selection, Assembly]:
        c = self.config.for_class(cls)
        target = make_target(own, mirrored, dims, c.voxel_size, c.ground_clearance)
        selection = select_sources(target, pool, c, exclude)
        return selection, assemble(own, mirrored, target, pool, selection, c)


# ----------------------------------------------------------------------------------------------
# Parquet in and out, resumable chunked runner
SOURCE_SPLIT = "train"
DEFAULT_CLASSES = ("Car", "Pedestrian", "Cyclist")
_ABORT_ENV = "BTCDET_SHAPES_ABORT_AFTER"       # test hook: hard-exit after this many chunks (simulates a kill)
SHAPES_ARROW_SCHEMA = pa.schema([
    ("frame_id", pa.string()), ("object_index", pa.int32()), ("class", pa.string()),
    ("num_own", pa.int32()), ("num_borrowed", pa.int32()), ("points", pa.list_(pa.float32())),
    ("source_frame_ids", pa.list_(pa.string())), ("source_object_indices", pa.list_(pa.int32())),
    ("borrowed_counts", pa.list_(pa.int32())), ("h_chamfer", pa.list_(pa.float64())),
    ("h_iou", pa.list_(pa.float64())), ("h_extra", pa.list_(pa.float64())), ("h_total", pa.list_(pa.float64())),
])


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


def _read_objects(path: Path, split: str) -> pa.Table:
    objects_fingerprint(path, split)  # the right table of the right split, with provenance
    table = read_table(path, GTDB_SCHEMA)
    missing = {"frame_id", "object_index", "class", "box_l", "box_w", "box_h", "num_points", "points",
               "mirrored"} - set(table.column_names)
    if missing:
        raise InputError(path, f"objects table lacks columns {sorted(missing)}")
    return table


def resolve_classes(classes: tuple[str, ...] | None, source_path: Path, source_table: pa.Table) -> tuple[str, ...]:
    """The classes to assemble: the given ones, each known and present among the sources, or by default those
    of DEFAULT_CLASSES that the source table holds. A class without sources would give an empty table."""
    present = set(source_table.column("class").to_pylist())
    if classes is None:
        chosen = tuple(c for c in DEFAULT_CLASSES if c in present)
        if not chosen:
            raise InputError(source_path, f"holds none of the default classes {', '.join(DEFAULT_CLASSES)}")
        return chosen
    if not classes:
        raise InputError(source_path, "no classes given")
    require_object_classes(classes, source_path)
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

    heuristic: object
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


def assemble_shapes(gtdb_dir: str | Path, out_dir: str | Path, heuristic: PaperHeuristic | object,
                    targets: tuple[str, ...] = ("train", "val"), classes: tuple[str, ...] | None = None,
                    workers: int = 1, chunk_size: int = 64, progress: bool = False,
                    stop_after_chunks: int | None = None) -> list[SplitSummary]:
    """Write out_dir/shapes_{split}.parquet for each target split; sources come from objects_train only.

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
    train_path = gtdb_dir / f"objects_{SOURCE_SPLIT}.parquet"
    target_paths = {split: gtdb_dir / f"objects_{split}.parquet" for split in targets}
    finals = {split: out_dir / f"shapes_{split}.parquet" for split in targets}
    work_root = out_dir / ".shapes_work"
    inputs = sorted({train_path, *target_paths.values()})
    with OutputStage(out_dir, inputs=inputs, outputs=[*finals.values(), work_root]) as stage:
        source_table = _read_objects(train_path, SOURCE_SPLIT)
        classes = resolve_classes(classes, train_path, source_table)
        train_fingerprint = objects_fingerprint(train_path, SOURCE_SPLIT)
        target_tables = {split: source_table if split == SOURCE_SPLIT else _read_objects(path, split)
                         for split, path in target_paths.items()}
        sources = objects_from_table(source_table, classes)
        pools: dict[str, SourcePool] = {}
        for cls in classes:
            pools[cls] = heuristic.build_pool(cls, sources.take(np.flatnonzero(sources.cls == cls)))
        abort_after = int(os.environ.get(_ABORT_ENV, "0")) or None
        committed = 0
        summaries = []
        work_dirs = []
        for split in targets:
            target_set = objects_from_table(target_tables[split], classes)
            n_chunks = (len(target_set) + chunk_size - 1) // chunk_size
            params = {"schema": SHAPES_SCHEMA, "split": split, "source_split": SOURCE_SPLIT,
                      "classes": list(classes), "chunk_size": chunk_size, **heuristic.params()}
            fingerprints = {"gtdb_fingerprint": objects_fingerprint(target_paths[split], split),
                            "source_fingerprint": train_fingerprint}
            key_src = {**params, "version": __version__, **fingerprints}
            key = hashlib.sha256(json.dumps(key_src, sort_keys=True).encode()).hexdigest()
            work_dir = work_root / split
            done = _prepare_work_dir(work_dir, key, n_chunks)
            todo = [i for i in range(n_chunks) if i not in done]
            _JOB = _Job(heuristic, pools, target_set, split == SOURCE_SPLIT, work_dir, chunk_size)
            stop = stop_after_chunks is not None and committed + len(todo) > stop_after_chunks
            if stop:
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


def _map_chunks(todo: list[int], workers: int):
    """Yield finished chunk indices; forked workers share the pools built by the parent."""
    if workers == 1 or len(todo) <= 1 or "fork" not in multiprocessing.get_all_start_methods():
        for i in todo:
            yield _run_chunk(i)
        return
    with multiprocessing.get_context("fork").Pool(min(workers, len(todo))) as procs:
        yield from procs.imap_unordered(_run_chunk, todo)
