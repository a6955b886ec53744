"""RoI pooling of the sparse local geometry map f_geo (paper Sec. 3.3, Eq. 11; App. D).

Every proposal (x, y, z, l, w, h, yaw) gets 3 x 3 x 3 local grids. Grid (i, j, k), i, j, k in {-1, 0, +1},
is centred at the proposal centre plus (i lambda l, j lambda w, k lambda h) along the proposal's own axes
(local x = heading, with its length l; local y with its width w; z with its height h), measures
mu (l, w, h) and is split into gx x gy x gz cells (12 x 4 x 2). f_geo is sampled at every cell centre by
trilinear interpolation; absent sites and sites outside the map count as zeros (the densified map).
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import torch
from torch import Tensor

from .boxes import rotate_xy
from .data.voxelize import VoxelGrid
from .sparse import SparseTensor, flat_keys

# The 27 grid shifts (i, j, k) along local (x, y, z) in units of lambda x (l, w, h); z varies slowest.
GRID_SHIFTS = tuple((i, j, k) for k, j, i in itertools.product((-1, 0, 1), repeat=3))
# Points whose 8 corner keys trilinear_sample looks up at once; bounds the (points, 8, 4) int64 temporaries.
_LOOKUP_POINTS = 1 << 16


@dataclass(frozen=True)
class MapFrame:
    """Where the cells of a sparse map lie: cell index (ix, iy, iz) has its centre at origin + index * step
    (metres, x / y / z order)."""

    origin: tuple[float, float, float]
    step: tuple[float, float, float]

    @classmethod
    def after_convs(cls, grid: VoxelGrid, paddings: list[tuple[int, int, int]]) -> MapFrame:
        """The frame of the output of kernel-3 stride-2 convs with these (z, y, x) paddings on `grid`."""
        return cls.after_layers(grid, [((3, 3, 3), (2, 2, 2), p) for p in paddings])

    @classmethod
    def after_layers(cls, grid: VoxelGrid,
                     layers: list[tuple[tuple[int, int, int], tuple[int, int, int], tuple[int, int, int]]]) -> MapFrame:
        """The frame of the output of conv (or pool) layers, each (kernel, stride, padding) in (z, y, x), on `grid`.

        Output cell o of such a layer reads input cells s o - p .. s o - p + k - 1, so its centre is input cell
        s o - p + (k - 1) / 2; composing the layers gives centre = scale o + offset in input voxel units. With
        kernel 3 and padding 1 the offset stays that of the input (0.5 on the voxel grid); padding 0 moves it by
        half a window.
        """
        scale = [1.0, 1.0, 1.0]
        offset = [0.5, 0.5, 0.5]  # centre of voxel i is at (i + 0.5) voxel sizes from the range's minimum
        for kernel, stride, padding in layers:
            for axis in range(3):  # x, y, z; the layer tuples are (z, y, x)
                k, st, p = kernel[2 - axis], stride[2 - axis], padding[2 - axis]
                offset[axis] += scale[axis] * ((k - 1) / 2 - p)
                scale[axis] *= st
        lo, vs = grid.point_range[:3], grid.voxel_size
        return cls(tuple(lo[a] + offset[a] * vs[a] for a in range(3)),  # type: ignore[arg-type]
                   tuple(scale[a] * vs[a] for a in range(3)))  # type: ignore[arg-type]


def local_grid_points(rois: Tensor, grid_size: tuple[int, int, int], shift_lambda: float,
                      size_factor: float) -> Tensor:
    """Cell centres of the 27 shifted local grids of each RoI: (N, 7) -> (N, 27, gz, gy, gx, 3) (x, y, z).

    grid_size = (gx, gy, gz) cells along local (x, y, z); grids follow GRID_SHIFTS.
    """
    gx, gy, gz = grid_size
    dtype, dev = rois.dtype, rois.device
    size = rois[:, 3:6]  # (N, 3) = (l, w, h) along local (x, y, z)
    shifts = torch.tensor(GRID_SHIFTS, dtype=dtype, device=dev) * shift_lambda  # (27, 3)

    def centres(n: int) -> Tensor:
        return (torch.arange(n, dtype=dtype, device=dev) + 0.5) / n - 0.5

    cz, cy, cx = torch.meshgrid(centres(gz), centres(gy), centres(gx), indexing="ij")
    cells = torch.stack([cx, cy, cz], dim=-1) * size_factor  # (gz, gy, gx, 3), in units of the RoI size
    local = (shifts[:, None, None, None, :] + cells[None])[None] * size[:, None, None, None, None, :]
    x, y = rotate_xy(local[..., 0], local[..., 1], rois[:, 6, None, None, None, None])
    world = torch.stack([x, y, local[..., 2]], dim=-1)
    return world + rois[:, None, None, None, None, :3]


class _WeightedGather(torch.autograd.Function):
    """out[p] = sum_k weights[p, k] * table[rows[p, k]] over the corners k with rows >= 0 (-1 = absent).

    Corner by corner, only the hits are gathered and scattered: the work follows the occupied cells, a
    temporary is at most (P, C), and the backward keeps only the hit lists (no (P, 8, C) gathered copy).
    """

    @staticmethod
    def forward(ctx, table: Tensor, rows: Tensor, weights: Tensor) -> Tensor:
        out = table.new_zeros(rows.shape[0], table.shape[1])
        saved = []
        for k in range(rows.shape[1]):
            point = torch.nonzero(rows[:, k] >= 0, as_tuple=True)[0]
            row, w = rows[point, k], weights[point, k:k + 1]
            out.index_add_(0, point, table.index_select(0, row) * w)  # each point once per corner: no clash
            saved += [point, row, w]
        ctx.save_for_backward(*saved)
        ctx.table_rows = table.shape[0]
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        saved = ctx.saved_tensors
        grad_table = grad.new_zeros(ctx.table_rows, grad.shape[1])
        for k in range(0, len(saved), 3):
            point, row, w = saved[k:k + 3]
            grad_table.index_add_(0, row, grad.index_select(0, point) * w)
        return grad_table, None, None


def trilinear_sample(source: SparseTensor, frame: MapFrame, points: Tensor, batch_index: Tensor) -> Tensor:
    """Trilinear interpolation of a sparse map at points (P, 3) of samples batch_index (P,) -> (P, C).

    The map is read as its densified grid: the 8 cells around a point are looked up by key (binary search
    in the sorted site keys), absent or out-of-grid cells contribute 0. A point at a cell centre gets that
    cell's features exactly. Differentiable in the features. Memory: the lookup runs in chunks; what is
    kept for the backward is the list of hit corners, not (P, 8, C) gathered features.
    """
    c = source.features.shape[1]
    n_points = points.shape[0]
    if n_points == 0 or source.num_sites == 0:
        return source.features.new_zeros(n_points, c)
    dev = points.device
    # Keys in the grid padded by one cell: the 8 corners of a cell in [-1, size - 1] then have keys
    # base + constant offsets that never wrap into another row.
    pad = (1, 1, 1)
    keys = flat_keys(source.indices, source.spatial_shape, pad)
    order = torch.argsort(keys)
    sorted_keys = keys[order]
    origin = torch.tensor(frame.origin, dtype=points.dtype, device=dev)
    step = torch.tensor(frame.step, dtype=points.dtype, device=dev)
    zs, ys, xs = source.spatial_shape
    size = torch.tensor([xs, ys, zs], device=dev)
    corners = torch.tensor(list(itertools.product((0, 1), repeat=3)), device=dev)  # (8, 3) as (dx, dy, dz)
    yp, xp = ys + 2, xs + 2
    corner_offsets = (corners[:, 2] * yp + corners[:, 1]) * xp + corners[:, 0]
    all_rows, all_weights = [], []
    for start in range(0, n_points, _LOOKUP_POINTS):
        u = (points[start:start + _LOOKUP_POINTS] - origin) / step  # continuous cell index, x / y / z
        base = torch.floor(u)
        frac = (u - base).to(source.features.dtype)
        cell = base.long()
        # Per axis: is the lower / upper corner inside the grid? (p, 3, 2)
        axis_ok = torch.stack([(cell >= 0) & (cell < size), (cell >= -1) & (cell < size - 1)], dim=-1)
        inside = axis_ok[:, 0, corners[:, 0]] & axis_ok[:, 1, corners[:, 1]] & axis_ok[:, 2, corners[:, 2]]
        cell = torch.maximum(torch.minimum(cell, size - 1), torch.full_like(cell, -1))
        b = batch_index[start:start + _LOOKUP_POINTS].long()
        base_key = flat_keys(torch.stack([b, cell[:, 2], cell[:, 1], cell[:, 0]], dim=1), source.spatial_shape, pad)
        query = base_key[:, None] + corner_offsets[None]  # (p, 8)
        pos = torch.searchsorted(sorted_keys, query.reshape(-1)).clamp(max=len(sorted_keys) - 1).view_as(query)
        hit = (sorted_keys[pos] == query) & inside
        all_rows.append(torch.where(hit, order[pos], torch.full_like(pos, -1)))
        all_weights.append(torch.where(corners[None].bool(), frac[:, None, :], 1 - frac[:, None, :]).prod(dim=-1))
    return _WeightedGather.apply(source.features, torch.cat(all_rows), torch.cat(all_weights))
