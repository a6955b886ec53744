"""Figure for docs/occupancy.md: R_OC, R_SM and the occupancy labels of one real KITTI frame, in range view and
in a bird's-eye slice (matplotlib, the `viz` extra).

    .venv/bin/python benchmarks/figure_occupancy.py [--kitti ROOT] [--frame 000008] [--out docs/figures]

S-bar here is each object's own + mirrored points (the fallback of bake-labels without a shapes table).
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np

from btc_model.viz import pyplot, save_png
from btc_prep.geometry import box_corners
from btc_prep.gtdb import frame_objects
from btc_prep.kitti import KittiLayout
from btc_prep.labels import compute_labels
from btc_prep.spherical import OCCLUDED, OCCUPIED, SIGNAL_MISS, SphericalGrid, voxel_indices

BLACK, GREY, BLUE, RED, ORANGE, WHITE, GREEN = (0, 0, 0), (90, 90, 90), (40, 90, 255), (230, 30, 30), \
    (255, 170, 0), (255, 255, 255), (40, 220, 40)
SLICE_Z = -0.8  # metres (LiDAR frame): mid-height of a car on KITTI's ground (about -1.73 m)


def scene(root: Path, fid: str):
    objects = frame_objects(KittiLayout(root), fid)
    return objects.points, objects.boxes, objects.shapes()


def colour(flags: np.ndarray, label: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Per-voxel colour: positive (w = 1 red, w = delta orange) > occupied white > R_SM blue > R_OC grey."""
    out = np.zeros(flags.shape + (3,), dtype=np.uint8)
    out[(flags & OCCLUDED) != 0] = GREY
    out[(flags & SIGNAL_MISS) != 0] = BLUE
    out[(flags & OCCUPIED) != 0] = WHITE
    out[(label == 1) & (weight < 1)] = ORANGE
    out[(label == 1) & (weight == 1)] = RED
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--kitti", type=Path, default=Path(os.environ.get(
        "BTCDET_KITTI_SAMPLE", Path(__file__).resolve().parents[2] / "shared" / "kitti_sample")))
    ap.add_argument("--frame", default="000008")
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "docs" / "figures")
    args = ap.parse_args()
    grid = SphericalGrid.kitti()
    points, boxes, shapes = scene(args.kitti, args.frame)
    labels = compute_labels(points, boxes, shapes, [len(s) for s in shapes], grid)
    _, label, weight = labels.dense()
    flags = labels.region().flags.copy()
    c = labels.coords.astype(int)
    flags[c[:, 0], c[:, 1], c[:, 2]] = labels.flags
    n_r, n_phi, n_theta = grid.shape

    # Range view: one cell per (phi, theta) ray. Rays with a return (R_OC from the first hit on) are grey,
    # brighter when nearer; R_SM rays blue; rays holding positive voxels red (some w = 1) or orange (w = delta only).
    first = labels.region().first_hit
    depth = grid.r_range[0] + first * grid.bin_size[0]
    rv = np.zeros((n_phi, n_theta, 3), dtype=np.uint8)
    hit = first < n_r
    shade = (230 - 170 * np.clip(depth / 60.0, 0, 1)).astype(np.uint8)
    rv[hit] = np.stack([shade[hit]] * 3, axis=1)
    rv[labels.region().signal_miss] = BLUE
    pos = label == 1
    rv[(pos & (weight < 1)).any(axis=0)] = ORANGE
    rv[(pos & (weight == 1)).any(axis=0)] = RED
    rv = rv.transpose(1, 0, 2)[::-1, ::-1]          # rows: theta high -> low; columns: phi left (+) -> right (-)

    # Bird's-eye slice at z = SLICE_Z: x 0..X_MAX m up, y +Y_MAX..-Y_MAX m left to right.
    res, x_max, y_max = 0.05, 40.0, 20.0
    xs = x_max - (np.arange(int(x_max / res)) + 0.5) * res
    ys = y_max - (np.arange(int(2 * y_max / res)) + 0.5) * res
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    probe = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, SLICE_Z)], axis=1)
    idx = voxel_indices(probe, grid)
    ok = idx[:, 0] >= 0
    bev = np.zeros((gx.size, 3), dtype=np.uint8)
    vox = colour(flags, label, weight)
    bev[ok] = vox[idx[ok, 0], idx[ok, 1], idx[ok, 2]]
    bev = bev.reshape(len(xs), len(ys), 3)

    out = args.out / f"occupancy_{args.frame}.png"
    plt = pyplot(out)
    fig, (ax_rv, ax_bev) = plt.subplots(2, 1, figsize=(12, 11), gridspec_kw={"height_ratios": [1, 2.2]})
    phi, theta = grid.phi_range, grid.theta_range
    ax_rv.imshow(rv, extent=(phi[1], phi[0], theta[0], theta[1]), aspect="auto", interpolation="nearest")
    ax_rv.set(title=f"KITTI {args.frame}: range view (grey: a ray with a return, brighter = nearer)",
              xlabel="azimuth phi (deg)", ylabel="elevation theta (deg)")
    ax_bev.imshow(bev, extent=(y_max, -y_max, 0, x_max), interpolation="nearest")
    near = points[np.abs(points[:, 2] - SLICE_Z) < 0.25]
    ax_bev.scatter(near[:, 1], near[:, 0], s=0.5, c="white", linewidths=0)
    for corners in box_corners(boxes):
        loop = corners[[0, 1, 2, 3, 0]]
        ax_bev.plot(loop[:, 1], loop[:, 0], color=np.array(GREEN) / 255, linewidth=1.2)
    ax_bev.set(title=f"bird's-eye slice at z = {SLICE_Z} m (GT boxes green, scan points near the slice white)",
               xlabel="y (m, LiDAR frame)", ylabel="x (m, LiDAR frame)", xlim=(y_max, -y_max), ylim=(0, x_max))
    from matplotlib.patches import Patch

    swatches = [Patch(facecolor=np.array(c) / 255, edgecolor="black", label=n) for n, c in (
        ("R_OC", GREY), ("R_SM", BLUE), ("occupied", WHITE), ("label 1, w = 1", RED), ("label 1, w = delta", ORANGE),
        ("outside R_OC + R_SM", BLACK))]
    fig.legend(handles=swatches, loc="lower center", ncol=6, frameon=False)
    fig.tight_layout(rect=(0, 0.04, 1, 1))
    save_png(fig, out)
    regions = labels.region()
    print(f"{out}: |R_OC| {regions.num_occluded}, |R_SM| {regions.num_signal_miss}, "
          f"positives {int(labels.label.sum())}, delta-weighted {int(((labels.weight < 1) & (labels.weight > 0)).sum())}")


if __name__ == "__main__":
    main()
