"""RoI pooling of the sparse local geometry map f_geo (paper Sec. 3.3, Eq. 11; App. D).

Every proposal (x, y, z, l, w, h, yaw) gets 3 x 3 x 3 local grids. Grid (i, j, k), i, j, k in {-1, 0, +1},
is centred at the proposal centre plus (i lambda l, j lambda w, k lambda h) along the proposal's own axes
(local x = heading, with its length l; local y with its width w; z with its height h), measures
mu (l, w, h) and is split into gx x gy x gz cells (12 x 4 x 2). f_geo is sampled at every cell centre by
trilinear interpolation; absent sites and sites outside the map count as zeros (the densified map).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from btc_prep.jit import njit

from .boxes import rotate_xy
from .data.voxelize import VoxelGrid
from .sparse import SparseTensor, flat_keys
from .sparse.threads import run_two
from .sync_count import device_constant


def grid_shifts(dtype: torch.dtype, device: torch.device) -> Tensor:
    """The 27 grid shifts (i, j, k) along local (x, y, z) in units of lambda x (l, w, h), i varying fastest and
    k slowest: (27, 3). Made from an arange on `device`, where a table from the host would be a copy to wait
    for."""
    n = torch.arange(27, device=device)
    return (torch.stack([n % 3, n // 3 % 3, n // 9], dim=1) - 1).to(dtype)


GRID_SHIFTS = tuple(tuple(shift) for shift in grid_shifts(torch.long, torch.device("cpu")).tolist())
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
    shifts = grid_shifts(dtype, dev) * shift_lambda  # (27, 3)

    def centres(n: int) -> Tensor:
        return (torch.arange(n, dtype=dtype, device=dev) + 0.5) / n - 0.5

    cz, cy, cx = torch.meshgrid(centres(gz), centres(gy), centres(gx), indexing="ij")
    cells = torch.stack([cx, cy, cz], dim=-1) * size_factor  # (gz, gy, gx, 3), in units of the RoI size
    local = (shifts[:, None, None, None, :] + cells[None])[None] * size[:, None, None, None, None, :]
    x, y = rotate_xy(local[..., 0], local[..., 1], rois[:, 6, None, None, None, None])
    world = torch.stack([x, y, local[..., 2]], dim=-1)
    return world + rois[:, None, None, None, None, :3]


@njit(nogil=True)
def _weighted_row(table, rows, weights, p, out, n, lo, hi):
    """out[n, lo:hi] = the sum over point p's corners k with rows[p, k] >= 0, in corner order, of
    table[rows[p, k], lo:hi] * weights[p, k]."""
    for c in range(lo, hi):
        out[n, c] = 0
    for k in range(rows.shape[1]):
        row = rows[p, k]
        if row >= 0:
            w = weights[p, k]
            for c in range(lo, hi):
                out[n, c] += table[row, c] * w


@njit(nogil=True)
def _gather_kernel(table, rows, weights, out, lo, hi):
    """out[p, lo:hi] = sum over the corners k with rows[p, k] >= 0, in corner order, of
    table[rows[p, k], lo:hi] * weights[p, k]: the torch loop's sums, bit for bit (no FMA contraction)."""
    for p in range(rows.shape[0]):
        _weighted_row(table, rows, weights, p, out, p, lo, hi)


@njit(nogil=True)
def _scatter_kernel(grad, rows, weights, grad_table, lo, hi):
    """grad_table[rows[p, k], lo:hi] += grad[p, lo:hi] * weights[p, k]: corner by corner and, within a corner,
    point by point, the order in which the torch loop's index_add_ calls sum."""
    for k in range(rows.shape[1]):
        for p in range(rows.shape[0]):
            row = rows[p, k]
            if row >= 0:
                w = weights[p, k]
                for c in range(lo, hi):
                    grad_table[row, c] += grad[p, c] * w


def uses_numba_kernels(tensor: Tensor) -> bool:
    """Whether the CPU kernels (numba: float32 / float64 arrays) take `tensor`'s work; else torch ops."""
    return tensor.device.type == "cpu" and tensor.dtype in (torch.float32, torch.float64)


def _in_halves(work, n: int) -> list:
    """[work(0, n)], or [work(0, n // 2), work(n // 2, n)] on two threads when torch has two or more: the
    kernels compute each output number alone, so the split never changes a bit."""
    if torch.get_num_threads() < 2 or n < 2:
        return [work(0, n)]
    half = n // 2
    return list(run_two(lambda: work(0, half), lambda: work(half, n)))


def _by_channel_halves(kernel, a: Tensor, rows: Tensor, weights: Tensor, out: Tensor) -> None:
    """kernel over all channels, one channel half per thread (_in_halves)."""
    args = (a.numpy(), rows.numpy(), weights.numpy(), out.numpy())
    _in_halves(lambda lo, hi: kernel(*args, lo, hi), out.shape[1])


class _WeightedGather(torch.autograd.Function):
    """out[p] = sum_k weights[p, k] * table[rows[p, k]] over the corners k with rows >= 0 (-1 = absent).

    On CPU one numba pass over the points writes each output row once (no (P, C) temporaries); elsewhere
    corner by corner over every point, a miss adding an exact zero. The two give the same bits: the same
    products, summed in the same order. The backward keeps only rows and weights (no (P, 8, C) gathered copy).
    """

    @staticmethod
    def forward(ctx, table: Tensor, rows: Tensor, weights: Tensor) -> Tensor:
        ctx.save_for_backward(rows, weights)
        ctx.table_rows = table.shape[0]
        if uses_numba_kernels(table):
            out = table.new_empty(rows.shape[0], table.shape[1])
            _by_channel_halves(_gather_kernel, table.detach().contiguous(), rows, weights, out)
            return out
        out = table.new_zeros(rows.shape[0], table.shape[1])
        for k in range(rows.shape[1]):  # all points: selecting the hits would need their count on the host
            hit = rows[:, k:k + 1] >= 0
            out += torch.where(hit, table.index_select(0, rows[:, k].clamp(min=0)) * weights[:, k:k + 1], 0)
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        rows, weights = ctx.saved_tensors
        if uses_numba_kernels(grad):
            grad_table = grad.new_zeros(ctx.table_rows, grad.shape[1])
            _by_channel_halves(_scatter_kernel, grad.contiguous(), rows, weights, grad_table)
            return grad_table, None, None
        # A miss goes to an extra last row, dropped after: no selection, whose size the host would wait for.
        grad_table = grad.new_zeros(ctx.table_rows + 1, grad.shape[1])
        for k in range(rows.shape[1]):
            row = torch.where(rows[:, k] >= 0, rows[:, k], ctx.table_rows)
            grad_table.index_add_(0, row, grad * weights[:, k:k + 1])
        return grad_table[:-1], None, None


@njit(nogil=True)
def _gather_nonzero_kernel(table, rows, weights, out, keep, start, stop):
    """_gather_kernel for points start..stop - 1, keeping only the rows that are not all zero: written to out
    from row 0 on, their points to keep; returns how many."""
    n = 0
    for p in range(start, stop):
        _weighted_row(table, rows, weights, p, out, n, 0, table.shape[1])
        for c in range(table.shape[1]):
            if out[n, c] != 0:
                keep[n] = p
                n += 1
                break
    return n


class _WeightedGatherNonzero(torch.autograd.Function):
    """(the rows of _WeightedGather's output that are not all zero, their indices): CPU only. Each thread
    takes half of the points and writes its non-zero rows compactly, so the (P, C) output is never written
    in full nor searched for its zero rows afterwards; the numbers are _WeightedGather's."""

    @staticmethod
    def forward(ctx, table: Tensor, rows: Tensor, weights: Tensor) -> tuple[Tensor, Tensor]:
        t, r, w = table.detach().contiguous().numpy(), rows.numpy(), weights.numpy()

        def work(lo: int, hi: int) -> tuple[Tensor, Tensor]:
            out, keep = table.new_empty(hi - lo, table.shape[1]), torch.empty(hi - lo, dtype=torch.long)
            n = _gather_nonzero_kernel(t, r, w, out.numpy(), keep.numpy(), lo, hi)
            return out[:n], keep[:n]

        parts = _in_halves(work, rows.shape[0])
        out, keep = torch.cat([o for o, _ in parts]), torch.cat([k for _, k in parts])
        if ctx.needs_input_grad[0]:
            ctx.save_for_backward(rows[keep], weights[keep])
        ctx.table_rows = table.shape[0]
        ctx.mark_non_differentiable(keep)
        return out, keep

    @staticmethod
    def backward(ctx, grad: Tensor, _keep_grad: Tensor | None):
        rows, weights = ctx.saved_tensors
        grad_table = grad.new_zeros(ctx.table_rows, grad.shape[1])
        _by_channel_halves(_scatter_kernel, grad.contiguous(), rows, weights, grad_table)
        return grad_table, None, None


@njit(nogil=True)
def _corner_kernel(points, batch, origin, step, lut, one, rows, weights, start, stop):
    """The torch lookup of _corners for points start..stop - 1, with a dense site table lut (B, z, y, x)
    (-1 = no site) instead of the binary search; the same floats in the same order."""
    frac = np.empty(3, weights.dtype)
    cell = np.empty(3, np.int64)
    size = (lut.shape[3], lut.shape[2], lut.shape[1])
    for p in range(start, stop):
        for a in range(3):
            u = (points[p, a] - origin[a]) / step[a]
            base = np.floor(u)
            frac[a] = u - base
            cell[a] = int(base)
        b = batch[p]
        for k in range(8):
            d = (k >> 2, (k >> 1) & 1, k & 1)  # itertools.product((0, 1), repeat=3) as (dx, dy, dz)
            x, y, z = cell[0] + d[0], cell[1] + d[1], cell[2] + d[2]
            inside = 0 <= x < size[0] and 0 <= y < size[1] and 0 <= z < size[2]
            rows[p, k] = lut[b, z, y, x] if inside else -1
            wx = frac[0] if d[0] else one[0] - frac[0]
            wy = frac[1] if d[1] else one[0] - frac[1]
            wz = frac[2] if d[2] else one[0] - frac[2]
            weights[p, k] = wx * wy * wz


def _corners(source: SparseTensor, frame: MapFrame, points: Tensor, batch_index: Tensor) -> tuple[Tensor, Tensor]:
    """(rows (P, 8) of the sites at the 8 cells around each point, -1 where the cell has no site or lies
    outside the grid; their trilinear weights (P, 8) in the features' dtype), corners in
    itertools.product((0, 1), repeat=3) order of (dx, dy, dz)."""
    n_points = points.shape[0]
    dev = points.device
    origin = device_constant(frame.origin, points.dtype, dev)
    step = device_constant(frame.step, points.dtype, dev)
    zs, ys, xs = source.spatial_shape
    if uses_numba_kernels(points) and uses_numba_kernels(source.features):
        # A dense table of site rows: 4 bytes per cell of the map (5.6 MB per sample for the paper's
        # 5 x 400 x 352 f_geo), for an O(1) lookup per corner.
        lut = torch.full((source.batch_size, zs, ys, xs), -1, dtype=torch.int32)
        lut.view(-1)[flat_keys(source.indices, source.spatial_shape)] = torch.arange(source.num_sites,
                                                                                     dtype=torch.int32)
        rows = torch.empty(n_points, 8, dtype=torch.long)
        weights = torch.empty(n_points, 8, dtype=source.features.dtype)
        args = (points.contiguous().numpy(), batch_index.long().contiguous().numpy(), origin.numpy(), step.numpy(),
                lut.numpy(), torch.ones(1, dtype=weights.dtype).numpy(), rows.numpy(), weights.numpy())
        _in_halves(lambda lo, hi: _corner_kernel(*args, lo, hi), n_points)
        return rows, weights
    # Keys in the grid padded by one cell: the 8 corners of a cell in [-1, size - 1] then have keys
    # base + constant offsets that never wrap into another row.
    pad = (1, 1, 1)
    keys = flat_keys(source.indices, source.spatial_shape, pad)
    order = torch.argsort(keys)
    sorted_keys = keys[order]
    size = device_constant((xs, ys, zs), torch.long, dev)
    k = torch.arange(8, device=dev)
    corners = torch.stack([k >> 2, (k >> 1) & 1, k & 1], dim=1)  # (8, 3) as (dx, dy, dz)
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
    return torch.cat(all_rows), torch.cat(all_weights)


def trilinear_sample(source: SparseTensor, frame: MapFrame, points: Tensor, batch_index: Tensor) -> Tensor:
    """Trilinear interpolation of a sparse map at points (P, 3) of samples batch_index (P,) -> (P, C).

    The map is read as its densified grid: the 8 cells around a point are looked up (on CPU in a dense table
    of site rows, elsewhere by binary search in the sorted site keys), absent or out-of-grid cells contribute
    0. A point at a cell centre gets that cell's features exactly. Differentiable in the features. Memory:
    what is kept for the backward is the corners' rows and weights, not (P, 8, C) gathered features.
    """
    n_points = points.shape[0]
    if n_points == 0 or source.num_sites == 0:
        return source.features.new_zeros(n_points, source.features.shape[1])
    return _WeightedGather.apply(source.features, *_corners(source, frame, points, batch_index))


def trilinear_sample_nonzero(source: SparseTensor, frame: MapFrame, points: Tensor,
                             batch_index: Tensor) -> tuple[Tensor, Tensor]:
    """(the rows of trilinear_sample(source, frame, points, batch_index) that are not all zero (A, C), their
    point indices (A,), ascending): what a sparse aggregation of the samples reads, without the zero rows
    ever being stored on CPU."""
    c = source.features.shape[1]
    if points.shape[0] == 0 or source.num_sites == 0:
        return source.features.new_zeros(0, c), torch.zeros(0, dtype=torch.long, device=points.device)
    rows, weights = _corners(source, frame, points, batch_index)
    if uses_numba_kernels(source.features):
        return _WeightedGatherNonzero.apply(source.features, rows, weights)
    out = _WeightedGather.apply(source.features, rows, weights)
    keep = torch.nonzero((out != 0).any(dim=1), as_tuple=True)[0]
    return out[keep], keep
