"""The released code's source selection (`--heuristic released`), for comparison with the paper's H.

What the authors' script does (../shared/reference/original_implementation_notes.md §1.2 step 6), per target
A, on ground-free mirrored clouds: 2-D BEV cells of 0.16 m; Vox(B|A) = cells of B's points clipped to A's box;
D(A, B) = max over A's points of the nearest-neighbour distance to B (one-sided Hausdorff, not a sum); and
greedy rounds, each taking argmin H = D + beta / extra + 2.0 [IoU < 0.9] + 1.0 [extra < 30], where extra counts
Vox(B|A) cells not yet in the union map (which starts as Vox(A)). A round stops the search when the best B has
IoU < 0.9 (and A has points) or adds no cell; otherwise B's whole cloud minus points within `nearest_dist` of the
assembly so far is added if more than 4 points remain, and the union is OR-ed with Vox(B|A). At most
`max_sources` rounds, and none once the union has `max_union_cells` cells. Readings where the notes leave room
are in docs/shapes.md.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np
from scipy.spatial import cKDTree

from .kitti import settings_class
from .heuristic import (TIE_SLACK, Assembly, ObjectSet, Selection, SourcePool, Target, in_box, make_target,
                        new_voxels_clipped_points, size_iou, top_k_desc, voxel_keys)


@dataclass(frozen=True)
class ReleasedConfig:
    """One class's constants of the released script (original_implementation_notes.md §1.2, the table)."""

    min_cells: int                     # PNT_THRESH: a source needs more BEV cells than this
    beta: float                        # ex_coords_ratio
    max_sources: int                   # max_num_bm: greedy rounds
    nearest_dist: float                # added points closer than this to the assembly are dropped
    iou_thresh: float = 0.9
    iou_penalty: float = 2.0
    small_extra: int = 30
    small_extra_penalty: float = 1.0
    max_union_cells: int = 2000
    cell_size: float = 0.16
    topk: int | None = 800
    ground_clearance: float = 0.15
    fit: str = "none"                  # the script adds B's points unclipped; "clip" keeps those in A's box


RELEASED_DEFAULTS = {
    "Car": ReleasedConfig(min_cells=80, beta=50.0, max_sources=2, nearest_dist=0.10),
    "Cyclist": ReleasedConfig(min_cells=5, beta=5.0, max_sources=1, nearest_dist=0.05),
    "Pedestrian": ReleasedConfig(min_cells=5, beta=5.0, max_sources=1, nearest_dist=0.05),
}
# Classes the script never ran on get the small-object constants.
_OTHER = RELEASED_DEFAULTS["Pedestrian"]


def max_nn_distance(tree: cKDTree, query: np.ndarray, bound: float) -> float:
    """max over query of the NN distance, or inf if it exceeds `bound` (then it is not needed exactly)."""
    if len(query) == 0:
        return 0.0
    dist, _ = tree.query(query, distance_upper_bound=bound)
    return float(dist.max())


def select_released(target: Target, pool: SourcePool, config: ReleasedConfig, exclude: int = -1
                    ) -> tuple[Selection, list[np.ndarray]]:
    """Greedy rounds of the released script; returns the accepted sources and the points each added."""
    valid = pool.valid & (pool.num_voxels > config.min_cells)
    if exclude >= 0:
        valid[exclude] = False
    cand = np.flatnonzero(valid)
    iou_all = size_iou(target.dims, pool.dims[cand])
    if config.topk is not None and len(cand) > config.topk:
        keep = top_k_desc(iou_all, config.topk)
        cand, iou_all = cand[keep], iou_all[keep]
    n_a = len(target.cloud)
    dist = np.full(len(cand), np.nan)            # exact D where known
    dist_lb = np.zeros(len(cand))                # else a lower bound from an aborted query
    alive = np.ones(len(cand), dtype=bool)
    union = target.vox
    assembly = target.cloud
    picked: list[tuple[int, float, float, int, float]] = []
    added_points: list[np.ndarray] = []
    for _ in range(config.max_sources):
        if len(union) >= config.max_union_cells or not alive.any():
            break
        extra = new_voxels_clipped_points(pool, cand, union, target.dims)
        with np.errstate(divide="ignore"):
            cheap = np.where((extra > 0) & alive,
                             config.beta / np.maximum(extra, 1) + config.iou_penalty * (iou_all < config.iou_thresh)
                             + config.small_extra_penalty * (extra < config.small_extra), np.inf)
        best_h, best_pos = np.inf, -1
        for pos in np.lexsort((cand, cheap + dist_lb)):
            bound = cheap[pos] + dist_lb[pos]
            slack = TIE_SLACK * (abs(best_h) + 1.0) if np.isfinite(best_h) else 0.0
            if not np.isfinite(bound) or bound > best_h + slack:
                break                            # sorted by lower bound: nobody later can win
            if np.isnan(dist[pos]):
                limit = best_h + slack - cheap[pos]
                d = max_nn_distance(pool.trees[cand[pos]], target.cloud, limit if np.isfinite(limit) else np.inf)
                if np.isfinite(d):
                    dist[pos] = d
                else:
                    dist_lb[pos] = max(dist_lb[pos], limit)
                    continue
            h = dist[pos] + cheap[pos]
            if (h, cand[pos]) < (best_h, cand[best_pos] if best_pos >= 0 else np.inf):
                best_h, best_pos = h, pos
        if best_pos < 0:
            break                                # every candidate adds no new cell
        if iou_all[best_pos] < config.iou_thresh and n_a > 0:
            break
        alive[best_pos] = False
        src = pool.source_cloud(int(cand[best_pos]))
        pts = src[in_box(src, target.dims)] if config.fit == "clip" else src
        if len(assembly):
            d, _ = cKDTree(assembly).query(pts, distance_upper_bound=config.nearest_dist)
            pts = pts[~(d <= config.nearest_dist)]
        if len(pts) <= 4:
            continue                             # the round is spent, nothing is added
        picked.append((int(cand[best_pos]), float(dist[best_pos]), float(iou_all[best_pos]), int(extra[best_pos]),
                       float(best_h)))
        added_points.append(pts)
        assembly = np.concatenate([assembly, pts])
        inside = src[in_box(src, target.dims)]
        union = np.union1d(union, voxel_keys(inside, config.cell_size, bev=True))
    arr = np.array(picked, dtype=np.float64).reshape(-1, 5)
    selection = Selection(arr[:, 0].astype(np.int64), arr[:, 1], arr[:, 2], arr[:, 3], arr[:, 4],
                          len(cand), int(np.isfinite(dist).sum()))
    return selection, added_points


class ReleasedHeuristic:
    """The released script's rules, with per-class constants (overrides apply to every class)."""

    name = "released"

    def __init__(self, no_prefilter: bool = False, **overrides):
        known = {f.name for f in fields(ReleasedConfig)}
        unknown = set(overrides) - known
        if unknown:
            raise ValueError(f"unknown released-heuristic options: {sorted(unknown)}")
        self.overrides = {k: v for k, v in overrides.items() if v is not None}
        if no_prefilter:
            self.overrides["topk"] = None

    def config(self, cls: str) -> ReleasedConfig:
        return replace(RELEASED_DEFAULTS.get(settings_class(cls), _OTHER), **self.overrides)

    def params(self) -> dict:
        return {"heuristic": self.name, "overrides": dict(sorted(self.overrides.items())),
                "per_class": {c: self.config(c).__dict__ for c in sorted(RELEASED_DEFAULTS)}}

    def build_pool(self, cls: str, objects: ObjectSet) -> SourcePool:
        c = self.config(cls)
        return SourcePool(objects, c.cell_size, 0, c.ground_clearance, bev=True)

    def process(self, cls: str, own: np.ndarray, mirrored: np.ndarray, dims: np.ndarray, pool: SourcePool,
                exclude: int) -> tuple[Selection, Assembly]:
        c = self.config(cls)
        target = make_target(own, mirrored, dims, c.cell_size, c.ground_clearance, bev=True)
        selection, added = select_released(target, pool, c, exclude)
        own_xyz = np.asarray(own, dtype=np.float32)[:, :3].reshape(-1, 3)
        mir_xyz = np.asarray(mirrored, dtype=np.float32)[:, :3].reshape(-1, 3)
        points = np.concatenate([own_xyz, mir_xyz, *[p.astype(np.float32) for p in added]])
        return selection, Assembly(points, len(own_xyz) + len(mir_xyz),
                                   np.array([len(p) for p in added], dtype=np.int32))
