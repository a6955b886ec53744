"""The shape heuristic of the paper (Sec. 3.1, Appendix B) on plain arrays: pick source objects B for a target
A with

    H(A, B) = sum_{x in P_A} min_{y in P_B} |x - y|  -  alpha * IoU(D_A, D_B)  +  beta / |Vox(P_B) \\ Vox(P_A)|

and assemble S-bar = A's points plus the points of the best B_1..B_3 that lie in voxels A does not occupy.
Everything is in the canonical box frame of the gtdb (centred, rotated by -yaw). docs/shapes.md explains the
terms, the edge cases and the defaults; btc_prep/shapes.py runs a heuristic over a gtdb (Parquet in and out).

Speed: every source's cloud is sorted by voxel key and gets one cKDTree, shared by all targets (and by forked
workers). Per target, the cheap terms (size IoU, new voxels) are computed for all candidates in one vectorised
pass; the half-Chamfer is then found by an exact branch and bound: a first slice of A's (shuffled) points gives
every candidate a lower bound and an estimate, candidates are scored best-estimate first, and a candidate is
dropped as soon as its partial sum proves it cannot enter the current top k. The result equals an exhaustive
evaluation of the same candidate set (tests/test_shapes.py checks it against full distance matrices).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from scipy.spatial import cKDTree

from .kitti import settings_class

FIT_MODES = ("clip", "none")
CHAMFER_REDUCE = ("sum", "mean")
# Voxel indices are packed into one int64: 21 bits per axis, offset so negative indices stay positive.
_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)
# Size of the first slice of A's points that every candidate is scored on, and growth of later slices.
_FIRST_SLICE = 48
_SLICE_GROWTH = 2
# Relative slack so that near-ties are always evaluated in full and then ordered by (H, source index).
TIE_SLACK = 1e-9


# (alpha, beta) per class: the ratios of the terms' spreads measured on the real KITTI sample (docs/shapes.md).
# Another dataset's class takes the values of its KITTI counterpart (kitti.settings_class: Waymo's Vehicle
# those of Car); classes with none use the Car values.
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

    def for_class(self, cls: str) -> ShapeConfig:
        """This config with alpha / beta left as None filled in from CLASS_WEIGHTS."""
        alpha, beta = CLASS_WEIGHTS.get(settings_class(cls), CLASS_WEIGHTS["Car"])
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
    return np.all(np.abs(np.asarray(points, dtype=np.float64)[:, :3]) <= half, axis=1)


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
                   own: list[np.ndarray], mirrored: list[np.ndarray] | None = None) -> ObjectSet:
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

    def take(self, index: np.ndarray) -> ObjectSet:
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
    def empty(cls) -> Selection:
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
        slack = TIE_SLACK * (abs(h_k) + 1.0)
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
# the heuristic as shapes.assemble_shapes runs it (shapes_released.ReleasedHeuristic has the same methods)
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
