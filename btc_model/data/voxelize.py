"""Cartesian voxelization of a point cloud for the detector (mean of the points in each voxel)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..grid import EMPTY_TOP_CELLS


@dataclass(frozen=True)
class VoxelGrid:
    """An axis-aligned grid: range (x_min, y_min, z_min, x_max, y_max, z_max) and voxel size (dx, dy, dz)."""

    point_range: tuple[float, float, float, float, float, float] = (0.0, -40.0, -3.0, 70.4, 40.0, 1.0)
    voxel_size: tuple[float, float, float] = (0.05, 0.05, 0.1)

    @property
    def shape_xyz(self) -> tuple[int, int, int]:
        lo, hi, vs = np.array(self.point_range[:3]), np.array(self.point_range[3:]), np.array(self.voxel_size)
        return tuple(int(v) for v in np.round((hi - lo) / vs))

    @property
    def spatial_shape(self) -> tuple[int, int, int]:
        """(z, y, x) size of the sparse grid the detector's tensors live on, the order of sparse-tensor indices:
        the voxel cells plus EMPTY_TOP_CELLS empty layers above the range (no point is ever voxelized there)."""
        nx, ny, nz = self.shape_xyz
        return nz + EMPTY_TOP_CELLS, ny, nx


@dataclass
class Voxels:
    coords: np.ndarray  # (V, 3) int32 (z, y, x), sorted by linear index
    features: np.ndarray  # (V, C) float32: mean of the points' columns
    num_points: np.ndarray  # (V,) int32


def voxelize(points: np.ndarray, grid: VoxelGrid) -> Voxels:
    """Average the points (all columns) of each occupied voxel; points outside the range are dropped.

    Voxels come out sorted by their (z, y, x) linear index, so the result does not depend on point order
    apart from floating-point summation order.
    """
    lo = np.array(grid.point_range[:3])
    vs = np.array(grid.voxel_size)
    nx, ny, nz = grid.shape_xyz
    idx = np.floor((points[:, :3].astype(np.float64) - lo) / vs).astype(np.int64)
    ok = (idx >= 0).all(axis=1) & (idx[:, 0] < nx) & (idx[:, 1] < ny) & (idx[:, 2] < nz)
    idx, pts = idx[ok], points[ok].astype(np.float64)
    linear = (idx[:, 2] * ny + idx[:, 1]) * nx + idx[:, 0]
    keys, inverse, counts = np.unique(linear, return_inverse=True, return_counts=True)
    sums = np.zeros((len(keys), points.shape[1]))
    np.add.at(sums, inverse, pts)
    coords = np.stack([keys // (ny * nx), (keys // nx) % ny, keys % nx], axis=1).astype(np.int32)
    return Voxels(coords, (sums / counts[:, None]).astype(np.float32), counts.astype(np.int32))
