"""Figures for slides, drawn with matplotlib (the optional `viz` extra) on its non-interactive Agg backend:
a bird's-eye view (points, ground truth, predictions with scores, the fused P(O_S) with its colour scale) and
a camera view (3D boxes projected onto image_2). The PR curves (evaluation/pr_plot.py) use the same helpers.

numpy and matplotlib only, no torch: btc-eval's file-based path imports this through pr_plot.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from btc_prep.errors import InputError
from btc_prep.geometry import box_corners
from btc_prep.kitti import Calib
from btc_prep.runtime import atomic_path

GT_COLOR = "#2ca02c"
PRED_COLOR = "#d62728"
POINT_COLOR = "#3c3c3c"
OCCUPANCY_CMAP = "viridis"
DPI = 100
# Bottom face, top face, then the verticals (docs/conventions.md: corners 0-3 bottom, 4-7 top).
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def pyplot(path: str | Path):
    """matplotlib.pyplot on the Agg backend; an InputError naming the figure `path` when matplotlib is not
    installed, so a command reports it as one line instead of a traceback."""
    try:
        import matplotlib
    except ImportError:
        raise InputError(path, "drawing figures needs matplotlib, which is not installed: "
                               "pip install 'btcdet[viz]'") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_png(fig, path: str | Path) -> None:
    """Write the figure (fixed size and dpi, no tight crop, so pixel positions follow from the axes) and close
    it. The file appears whole or not at all."""
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=DPI)
    pyplot(path).close(fig)


def bev_outline(box: np.ndarray) -> np.ndarray:
    """(8, 2): the closed footprint of a LiDAR box, a NaN row (matplotlib's pen-up), then a tick from the
    centre to the front face showing the heading."""
    corners = box_corners(np.asarray(box, np.float64).reshape(1, 7))[0][:, :2]
    front = (corners[0] + corners[3]) / 2
    return np.vstack([corners[[0, 1, 2, 3, 0]], [np.nan, np.nan], np.asarray(box, np.float64)[:2], front])


def bev_figure(path: str | Path, points: np.ndarray, point_range: Sequence[float],
               predictions: np.ndarray, scores: np.ndarray, ground_truth: np.ndarray | None = None,
               occupancy: np.ndarray | None = None, occupancy_extent: Sequence[float] | None = None,
               title: str = ""):
    """Bird's-eye view over the detection range, LiDAR frame (x forward to the right, y left upwards).

    predictions / ground_truth: (M, 7) LiDAR boxes; occupancy: (Y, X) P(O_S) per BEV cell, NaN where empty.
    Returns (figure, axes); `path` only names the figure in errors.
    """
    plt = pyplot(path)
    x0, y0, x1, y1 = point_range[0], point_range[1], point_range[3], point_range[4]
    width = 10.0
    height = max(3.0, min(12.0, width * 0.82 * (y1 - y0) / (x1 - x0)))
    fig, ax = plt.subplots(figsize=(width, height), dpi=DPI, layout="constrained")
    ax.set_facecolor("white")
    if occupancy is not None:
        extent = occupancy_extent or (x0, x1, y0, y1)
        image = ax.imshow(np.ma.masked_invalid(occupancy), origin="lower", extent=extent, cmap=OCCUPANCY_CMAP,
                          vmin=0.0, vmax=1.0, interpolation="nearest", zorder=1)
        fig.colorbar(image, ax=ax, label="fused occupancy P(O_S)", fraction=0.04, pad=0.02)
    pts = np.asarray(points)
    ax.scatter(pts[:, 0], pts[:, 1], s=1.0, c=POINT_COLOR, marker=".", linewidths=0, zorder=2, rasterized=True)
    if ground_truth is not None:
        for k, box in enumerate(ground_truth):
            outline = bev_outline(box)
            ax.plot(outline[:, 0], outline[:, 1], color=GT_COLOR, lw=2.0, zorder=3,
                    label="ground truth" if k == 0 else None)
    for k, (box, score) in enumerate(zip(predictions, scores)):
        outline = bev_outline(box)
        ax.plot(outline[:, 0], outline[:, 1], color=PRED_COLOR, lw=1.5, zorder=4,
                label="prediction (score)" if k == 0 else None)
        ax.text(outline[:4, 0].max() + 0.3, outline[:4, 1].max(), f"{score:.2f}", color=PRED_COLOR, fontsize=7,
                zorder=5, clip_on=True)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m, forward)")
    ax.set_ylabel("y (m, left)")
    ax.grid(True, color="#dddddd", lw=0.5, zorder=0)
    ax.set_axisbelow(True)
    _legend_and_title(ax, title)
    return fig, ax


def _legend_and_title(ax, title: str) -> None:
    handles, _ = ax.get_legend_handles_labels()
    if handles:
        ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    if title:
        ax.set_title(title)


def _image_edges(boxes: np.ndarray, calib: Calib) -> list[np.ndarray]:
    """Per box in front of the camera, its 12 edges as (12, 2, 2) pixel segments; boxes with a corner behind
    the camera are left out (their projection would wrap around)."""
    out = []
    for corners in box_corners(np.asarray(boxes, np.float64).reshape(-1, 7)):
        uv, depth = calib.lidar_to_image(corners)
        if (depth > 0.1).all():
            out.append(np.stack([uv[list(e)] for e in _EDGES]))
    return out


def camera_figure(path: str | Path, image: np.ndarray, calib: Calib, predictions: np.ndarray,
                  scores: np.ndarray, ground_truth: np.ndarray | None = None, title: str = ""):
    """The 3D boxes projected onto image_2 (uint8 or float (H, W, 3|4) array). Returns (figure, axes)."""
    plt = pyplot(path)
    h, w = image.shape[:2]
    fig, ax = plt.subplots(figsize=(12.0, 12.0 * h / w + 0.6), dpi=DPI, layout="constrained")
    ax.imshow(image, extent=(0, w, h, 0), interpolation="bilinear")
    for boxes, color, label, lw in ((ground_truth, GT_COLOR, "ground truth", 2.0),
                                    (predictions, PRED_COLOR, "prediction (score)", 1.5)):
        if boxes is None:
            continue
        for k, edges in enumerate(_image_edges(boxes, calib)):
            for e, seg in enumerate(edges):
                ax.plot(seg[:, 0], seg[:, 1], color=color, lw=lw, label=label if k == 0 and e == 0 else None)
    for box, score in zip(predictions, scores):
        uv, depth = calib.lidar_to_image(box_corners(np.asarray(box, np.float64).reshape(1, 7))[0])
        if (depth > 0.1).all() and 0 <= uv[:, 0].min() < w and 0 <= uv[:, 1].min() < h:
            ax.text(uv[:, 0].min(), uv[:, 1].min() - 3, f"{score:.2f}", color=PRED_COLOR, fontsize=8,
                    clip_on=True)
    ax.set_xlim(0, w)
    ax.set_ylim(h, 0)
    ax.set_xlabel("u (px)")
    ax.set_ylabel("v (px)")
    _legend_and_title(ax, title)
    return fig, ax


def read_image(path: Path) -> np.ndarray:
    """image_2 as an array (matplotlib's PNG reader); InputError naming the file when it does not decode."""
    plt = pyplot(path)
    try:
        return plt.imread(path)
    except (OSError, ValueError, SyntaxError) as err:
        raise InputError(path, f"not a readable PNG image ({err})") from None
