"""The occlusion view, a slide version of the paper's Figures 1 and 4: for the objects with most points in a
frame, what the scan shows of each (its points), where the rest of it may hide (the R_OC and R_SM voxels of its
box), and where Omega says it is (the box's voxels with P(O_S) >= a threshold), beside the complete shape its
labels are made from (S-bar: its own and mirrored points plus those assemble-shapes borrowed).

Seen from above: the part the scan misses is mostly the side facing away from the sensor, which a bird's-eye
view shows whole, where a side view would stack it behind the visible side.

numpy and matplotlib only, no torch (like btc_model/viz.py): the caller runs Omega.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from btc_prep.geometry import from_canonical, points_in_boxes
from btc_prep.spherical import OCCLUDED, SIGNAL_MISS, Regions, SphericalGrid, box_voxel_mask

from .viz import DPI, GT_COLOR, POINT_COLOR, bev_outline, pyplot

OCCLUDED_COLOR = "#a6cee3"
SIGNAL_MISS_COLOR = "#fdbf6f"
OMEGA_COLOR = "#e31a1c"
BORROWED_COLOR = "#6a3d9a"
MARGIN = 1.0  # metres of context around the box on every side
SENSOR_ARROW = np.array([0.86, 0.84])  # axes fraction


@dataclass
class ObjectOcclusion:
    """One object's part of the view; voxels as (K, 3) spherical indices (i_r, i_phi, i_theta) of voxels whose
    centre lies in the box, points in the LiDAR frame."""

    name: str
    box: np.ndarray  # (7,) LiDAR box
    points: np.ndarray  # (n, 3) scan points inside the box
    occluded: np.ndarray  # the box's R_OC voxels
    signal_miss: np.ndarray  # the box's R_SM voxels
    predicted: np.ndarray | None  # the box's region voxels with P(O_S) >= threshold; None without Omega
    shape_own: np.ndarray  # (k, 3) S-bar's own and mirrored points, placed at the box
    shape_borrowed: np.ndarray  # (l, 3) S-bar's borrowed points, placed at the box


def object_occlusions(points: np.ndarray, boxes: np.ndarray, names: Sequence[str], shapes: Sequence[np.ndarray],
                      shape_num_own: Sequence[int], regions: Regions, probability: np.ndarray | None,
                      threshold: float, count: int) -> list[ObjectOcclusion]:
    """The `count` objects with most scan points, most first (ties: the earlier box). shapes: S-bar per box in its
    canonical frame, its first shape_num_own points own and mirrored; regions: the scan's R_OC / R_SM;
    probability: Omega's P(O_S) as a dense array of the regions' grid (0 where it has no site), or None."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    inside = points_in_boxes(points, boxes)
    order = np.argsort(-inside.sum(axis=0), kind="stable")[:count]
    region = regions.flags & (OCCLUDED | SIGNAL_MISS)
    predicted = None if probability is None else (probability >= threshold) & (region != 0)
    out = []
    for k in order:
        in_box = box_voxel_mask(boxes[k], regions.grid)
        placed = from_canonical(np.asarray(shapes[k], np.float64)[:, :3], boxes[k])
        own = int(shape_num_own[k])
        out.append(ObjectOcclusion(
            names[k], boxes[k], np.asarray(points)[inside[:, k], :3],
            np.argwhere(in_box & ((region & OCCLUDED) != 0)), np.argwhere(in_box & ((region & SIGNAL_MISS) != 0)),
            None if predicted is None else np.argwhere(in_box & predicted), placed[:own], placed[own:]))
    return out


def voxel_footprints(coords: np.ndarray, grid: SphericalGrid) -> np.ndarray:
    """(K, 4, 2): the bird's-eye outline of each voxel (i_r, i_phi, i_theta; i_theta may be fractional), its r
    and phi bounds at the elevation of its centre: the horizontal distance r cos(theta) is up to 4 % shorter
    than r over KITTI's elevations, 0.8 m at 20 m, more than a voxel."""
    r0, dr, p0, dp, t0, dt, *_ = grid.params
    c = np.asarray(coords, np.float64).reshape(-1, 3)
    rho = (r0 + (c[:, :1] + [0, 1, 1, 0]) * dr) * np.cos(t0 + (c[:, 2:] + 0.5) * dt)
    phi = p0 + (c[:, 1:2] + [0, 0, 1, 1]) * dp
    return np.stack([rho * np.cos(phi), rho * np.sin(phi)], axis=2)


COLUMN_SIGNAL_MISS, COLUMN_OCCLUDED, COLUMN_PREDICTED = 0, 1, 2


def bev_columns(obj: ObjectOcclusion, grid: SphericalGrid) -> tuple[np.ndarray, np.ndarray]:
    """The box's voxel columns (i_r, i_phi) seen from above, where the voxels of a column stack: their
    footprints (K, 4, 2), at the mean elevation of the column's voxels, and what each shows (K,):
    COLUMN_PREDICTED where Omega reaches the threshold in any of its voxels (as the bird's-eye view's P(O_S)
    takes a column's largest), else COLUMN_OCCLUDED where any is in R_OC, else COLUMN_SIGNAL_MISS."""
    voxels = [obj.signal_miss, obj.occluded, *([] if obj.predicted is None else [obj.predicted])]
    kinds = np.concatenate([np.full(len(v), k, np.int64) for k, v in enumerate(voxels)])
    coords = np.concatenate([np.asarray(v, np.int64).reshape(-1, 3) for v in voxels])
    columns, inverse = np.unique(coords[:, :2], axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    kind = np.zeros(len(columns), np.int64)
    np.maximum.at(kind, inverse, kinds)
    theta = np.bincount(inverse, coords[:, 2], len(columns)) / np.maximum(np.bincount(inverse, None, len(columns)), 1)
    return voxel_footprints(np.column_stack([columns, theta]), grid), kind


def _legend_handles(with_omega: bool, threshold: float) -> list:
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    dot = dict(marker="o", linestyle="none", markersize=5)
    handles = [Line2D([], [], color=POINT_COLOR, label="scan points (observed)", **dot),
               Patch(facecolor=OCCLUDED_COLOR, label="R_OC (occluded)"),
               Patch(facecolor=SIGNAL_MISS_COLOR, label="R_SM (signal miss)")]
    if with_omega:
        handles.append(Patch(facecolor=OMEGA_COLOR, label=f"Ω: P(O_S) ≥ {threshold:g}"))
    return handles + [Line2D([], [], color=POINT_COLOR, label="S̄ own + mirrored points", **dot),
                      Line2D([], [], color=BORROWED_COLOR, label="S̄ borrowed points", **dot),
                      Line2D([], [], color=GT_COLOR, lw=2.0, label="ground-truth box")]


def _panel(ax, obj: ObjectOcclusion, title: str) -> None:
    from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar

    half = max(obj.box[3], obj.box[4]) / 2 + MARGIN
    x, y = obj.box[:2]
    outline = bev_outline(obj.box)
    ax.plot(outline[:, 0], outline[:, 1], color=GT_COLOR, lw=2.0, zorder=5)
    ax.set_xlim(x - half, x + half)
    ax.set_ylim(y - half, y + half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.grid(True, color="#dddddd", lw=0.5)
    ax.set_axisbelow(True)
    ax.set_title(title, fontsize=10)
    ax.add_artist(AnchoredSizeBar(ax.transData, 1.0, "1 m", "lower left", pad=0.4, borderpad=0.4, sep=3,
                                  frameon=False, size_vertical=0.04))


def occlusion_figure(path: str | Path, objects: Sequence[ObjectOcclusion], grid: SphericalGrid, threshold: float,
                     title: str = "", missing: str = "no objects"):
    """A column per object: on top the scan's points over the box's R_OC / R_SM voxels with Omega's predicted
    voxels (when the objects carry them), below S-bar; both in the LiDAR frame around the box, with an arrow
    towards the sensor. `missing` is shown instead when there are no objects. Returns (figure, axes (2, N))."""
    plt = pyplot(path)
    from matplotlib.collections import PolyCollection

    if not objects:
        fig, ax = plt.subplots(figsize=(6.0, 3.0), dpi=DPI, layout="constrained")
        ax.axis("off")
        ax.text(0.5, 0.5, missing, ha="center", va="center", fontsize=14, transform=ax.transAxes)
        ax.set_title(title)
        return fig, np.array([[ax]])
    n = len(objects)
    fig, axes = plt.subplots(2, n, figsize=(max(4.0 * n + 0.8, 7.0), 9.4), dpi=DPI, layout="constrained",
                             squeeze=False)
    with_omega = any(o.predicted is not None for o in objects)
    for k, obj in enumerate(objects):
        top, bottom = axes[0, k], axes[1, k]
        footprints, kind = bev_columns(obj, grid)
        colors = np.array([SIGNAL_MISS_COLOR, OCCLUDED_COLOR, OMEGA_COLOR])[kind]
        top.add_collection(PolyCollection(footprints, facecolors=colors, edgecolors="white", linewidths=0.3,
                                          zorder=1))
        top.scatter(obj.points[:, 0], obj.points[:, 1], s=14, c=POINT_COLOR, linewidths=0, zorder=4)
        bottom.scatter(obj.shape_borrowed[:, 0], obj.shape_borrowed[:, 1], s=8, c=BORROWED_COLOR, linewidths=0,
                       zorder=3)
        bottom.scatter(obj.shape_own[:, 0], obj.shape_own[:, 1], s=10, c=POINT_COLOR, linewidths=0, zorder=4)
        x, y = obj.box[:2]
        _panel(top, obj, f"{obj.name} at ({x:.1f}, {y:.1f}) m: {len(obj.points)} points\n"
                         + ("scan, regions and Ω's prediction" if obj.predicted is not None else "scan and regions"))
        _panel(bottom, obj, f"label shape S̄: {len(obj.shape_own)} own + mirrored, "
                            f"{len(obj.shape_borrowed)} borrowed")
        # In a corner, where the box and its voxels do not reach (axes of equal scale keep the direction).
        towards = -np.asarray([x, y]) / max(float(np.hypot(x, y)), 1e-9)
        top.annotate("", xy=SENSOR_ARROW + 0.07 * towards, xytext=SENSOR_ARROW - 0.07 * towards,
                     xycoords="axes fraction", arrowprops=dict(arrowstyle="->", color="#555555", lw=1.5))
        top.text(SENSOR_ARROW[0], SENSOR_ARROW[1] + 0.09, "to sensor", fontsize=8, ha="center", va="bottom",
                 transform=top.transAxes)
    fig.legend(handles=_legend_handles(with_omega, threshold), loc="outside lower center", ncol=min(4, n + 2),
               fontsize=9, frameon=False)
    if title:
        fig.suptitle(title)
    return fig, axes
