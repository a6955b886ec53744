"""Rulebooks: the (input row, output row) pairs of each kernel offset, built vectorised in torch (any device)
or, for CPU tensors, by the numba builders of rulebook_cpu.py (same pairs, same order, faster there:
docs/sparse.md).

Kernel offsets are flattened z-major: k = (kz_i * ky + ky_i) * kx + kx_i. A pair (i, o) of offset k means
input site i contributes x[i] @ W[k] to output site o. For a convolution, input coordinate
in = out * stride - padding + k; for a transposed convolution, out = in * stride - padding + k. Pairs are
stored grouped by offset (counts[k] pairs each, in offset order); within one offset every input and every
output row appears at most once, so a scatter-add of one offset never collides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from ..grid import layer_output_shape
from . import rulebook_cpu
from .tensor import Shape3, decode_keys, flat_keys
from .threads import single_intra_op_thread


@dataclass(frozen=True, eq=False)
class Rulebook:
    """Index structure of one sparse layer geometry on one input index set."""

    kind: str  # "subm", "conv" (strided / regular; also max-pool) or "transpose"
    kernel_size: Shape3
    stride: Shape3
    padding: Shape3
    in_indices: torch.Tensor  # (N_in, 4) int32
    out_indices: torch.Tensor  # (N_out, 4) int32; the same tensor object as in_indices for "subm"
    in_shape: Shape3
    out_shape: Shape3
    pair_in: torch.Tensor  # (P,) int64 rows of the input
    pair_out: torch.Tensor  # (P,) int64 rows of the output
    counts: tuple[int, ...]  # pairs per kernel offset, len = kz * ky * kx
    identity_offset: int | None  # "subm": the centre offset, whose pairs (i, i) are implied, not stored

    @property
    def num_out(self) -> int:
        return self.out_indices.shape[0]

    def matches(self, kind: str, kernel_size: Shape3, stride: Shape3, padding: Shape3, indices: torch.Tensor) -> bool:
        """True when this rulebook was built for the same geometry on the same input index set."""
        if (kind, kernel_size, stride, padding) != (self.kind, self.kernel_size, self.stride, self.padding):
            return False
        return same_indices(self.in_indices, indices)


def same_indices(a: torch.Tensor, b: torch.Tensor) -> bool:
    return a is b or (a.shape == b.shape and a.device == b.device and bool(torch.equal(a, b)))


def conv_output_shape(in_shape: Shape3, kernel_size: Shape3, stride: Shape3, padding: Shape3) -> Shape3:
    out = layer_output_shape(in_shape, (kernel_size, stride, padding))
    if min(out) < 1:
        raise ValueError(f"kernel {kernel_size}, stride {stride}, padding {padding} leave no output for grid {in_shape}")
    return out


def transpose_output_shape(
    in_shape: Shape3, kernel_size: Shape3, stride: Shape3, padding: Shape3, output_padding: Shape3
) -> Shape3:
    out = tuple(
        (i - 1) * s - 2 * p + k + op for i, k, s, p, op in zip(in_shape, kernel_size, stride, padding, output_padding)
    )
    if min(out) < 1:
        raise ValueError(f"transposed kernel {kernel_size}, stride {stride}, padding {padding} give empty grid {out}")
    return out


def _empty_pairs(device: torch.device) -> torch.Tensor:
    return torch.zeros(0, dtype=torch.int64, device=device)


def build_subm(indices: torch.Tensor, spatial_shape: Shape3, kernel_size: Shape3, cpu_builder: bool = True) -> Rulebook:
    """Submanifold rulebook: output sites = input sites; neighbour i of o at o + (k - kernel_size // 2).

    CPU tensors use the numba builder unless cpu_builder=False (the torch one, as on GPU; same result)."""
    # Dozens of small ops: on CPU one thread each beats per-op thread barriers (see conv.py).
    with single_intra_op_thread(indices.device):
        return _build_subm(indices, spatial_shape, kernel_size, cpu_builder)


def _build_subm(indices: torch.Tensor, spatial_shape: Shape3, kernel_size: Shape3, cpu_builder: bool) -> Rulebook:
    if any(k % 2 == 0 for k in kernel_size):
        raise ValueError(f"submanifold kernels must be odd, got {kernel_size}")
    device = indices.device
    radius = tuple(k // 2 for k in kernel_size)
    kz, ky, kx = kernel_size
    n = indices.shape[0]
    num_k = kz * ky * kx
    centre = num_k // 2
    if n == 0:
        return Rulebook("subm", kernel_size, (1, 1, 1), radius, indices, indices, spatial_shape, spatial_shape,
                        _empty_pairs(device), _empty_pairs(device), (0,) * num_k, centre)
    # In the grid padded by the kernel radius, a neighbour's key is the site's key plus a constant and
    # never wraps into another row, so neighbour search is a search for shifted keys.
    keys = flat_keys(indices, spatial_shape, radius)
    yp = spatial_shape[1] + 2 * radius[1]
    xp = spatial_shape[2] + 2 * radius[2]
    if device.type == "cpu" and cpu_builder:
        perm = None
        if n > 1 and not bool((keys[1:] > keys[:-1]).all()):
            keys, perm = torch.sort(keys)
        pin, pout, counts = rulebook_cpu.subm_pairs(keys.numpy(), np.array(kernel_size, np.int64), xp, yp * xp)
        pin, pout = torch.from_numpy(pin), torch.from_numpy(pout)
        if perm is not None:
            pin, pout = perm[pin], perm[pout]
        return Rulebook("subm", kernel_size, (1, 1, 1), radius, indices, indices, spatial_shape, spatial_shape,
                        pin, pout, tuple(counts.tolist()), centre)
    if num_k == 1:
        return Rulebook("subm", kernel_size, (1, 1, 1), radius, indices, indices, spatial_shape, spatial_shape,
                        _empty_pairs(device), _empty_pairs(device), (0,), centre)
    # Sorted even when sorted already: on a GPU, asking whether it is would wait for the device.
    keys, perm = torch.sort(keys)
    rows = torch.arange(n, device=device)
    last = n - 1
    # Every offset k > centre's candidate neighbour and whether it is one, row k - centre - 1 of (num_k // 2, n)
    # tables: all offsets' pairs then come from one mask and one host read of the counts, not one each.
    # Offset num_k - 1 - k is the negated displacement, whose pairs are the same pairs with roles swapped.
    cands, hits = [], []
    # Centre row, dx > 0: the candidates are the sites right after the site itself in key order.
    step = torch.ones_like(rows)
    for j in range(1, radius[2] + 1):
        cands.append(torch.clamp(rows + step, max=last))
        hits.append(keys[cands[-1]] == keys + j)
        step += hits[-1]
    # Within one (dz, dy) row the kx neighbours have consecutive keys, so one sorted search finds the first
    # candidate and the others follow at the next positions.
    for row in range(centre // kx + 1, kz * ky):
        dz, dy = row // ky - radius[0], row % ky - radius[1]
        base = keys + (dz * yp + dy) * xp - radius[2]
        pos = torch.searchsorted(keys, base)
        step = torch.zeros_like(pos)
        for j in range(kx):
            cands.append(torch.clamp(pos + step, max=last))
            hits.append(keys[cands[-1]] == base + j)
            step += hits[-1]
    cand, hit = torch.stack(cands), torch.stack(hits)
    upper = hit.sum(dim=1).tolist()
    total = sum(upper)
    # nonzero of the flattened (offset, site) mask lists pairs by offset, then by site, as the pair order asks;
    # the offsets below the centre are the upper ones in reverse order, so of the mask flipped.
    above = torch.nonzero_static(hit.flatten(), size=total).squeeze(1)
    below = torch.nonzero_static(hit.flip(0).flatten(), size=total).squeeze(1)
    pin = torch.cat([below % n, cand.flatten()[above]])
    pout = torch.cat([cand.flip(0).flatten()[below], above % n])
    return Rulebook("subm", kernel_size, (1, 1, 1), radius, indices, indices, spatial_shape, spatial_shape,
                    perm[pin], perm[pout], (*reversed(upper), 0, *upper), centre)


def _axis_candidates(coord: torch.Tensor, k: int, s: int, p: int, out: int, transpose: bool):
    """Per kernel index along one axis: (valid mask, output coordinate) for every input site."""
    res = []
    for i in range(k):
        if transpose:
            o = coord * s - p + i
            valid = (o >= 0) & (o < out)
        else:
            num = coord + p - i
            o = torch.div(num, s, rounding_mode="floor")
            valid = (num >= 0) & (num - o * s == 0) & (o < out)
        res.append((valid, o))
    return res


def _build_strided(
    kind: str,
    indices: torch.Tensor,
    in_shape: Shape3,
    out_shape: Shape3,
    kernel_size: Shape3,
    stride: Shape3,
    padding: Shape3,
    cpu_builder: bool,
) -> Rulebook:
    device = indices.device
    num_k = kernel_size[0] * kernel_size[1] * kernel_size[2]
    n = indices.shape[0]
    if n == 0:
        return Rulebook(kind, kernel_size, stride, padding, indices, indices.new_zeros(0, 4), in_shape, out_shape,
                        _empty_pairs(device), _empty_pairs(device), (0,) * num_k, None)
    idx = indices.long()
    if device.type == "cpu" and cpu_builder:
        geometry = [np.array(v, np.int64) for v in (in_shape, kernel_size, stride, padding, out_shape)]
        pin, pout, counts, out_indices = rulebook_cpu.strided_pairs(idx.numpy(), *geometry, kind == "transpose")
        return Rulebook(kind, kernel_size, stride, padding, indices, torch.from_numpy(out_indices), in_shape,
                        out_shape, torch.from_numpy(pin), torch.from_numpy(pout), tuple(counts.tolist()), None)
    transpose = kind == "transpose"
    axes = [
        _axis_candidates(idx[:, a + 1], kernel_size[a], stride[a], padding[a], out_shape[a], transpose)
        for a in range(3)
    ]
    # (kz, ky, kx, n) tables of every offset's validity and output key, flattened to (num_k, n): all offsets'
    # pairs come from one mask, and one host read gives the counts with the number of output sites.
    (vz, oz), (vy, oy), (vx, ox) = ((torch.stack(v), torch.stack(o)) for v, o in (zip(*axis) for axis in axes))
    valid = (vz[:, None, None] & vy[None, :, None] & vx[None, None, :]).reshape(num_k * n)
    kz_base = idx[:, 0] * out_shape[0] + oz
    keys = (((kz_base[:, None, None] * out_shape[1] + oy[None, :, None]) * out_shape[2]) + ox[None, None, :])
    # Sorted output keys give the output sites in canonical (b, z, y, x) order, and each key's rank among the
    # distinct ones is its pair's output row. The order depends only on the site set, so any two layers
    # producing the same set (a max-pool and a conv of one input, say) line up exactly. Invalid candidates
    # sort last, behind a key no site has.
    beyond = torch.iinfo(torch.int64).max
    sorted_keys, order = torch.sort(torch.where(valid, keys.reshape(num_k * n), beyond))
    first = torch.ones_like(valid)
    first[1:] = sorted_keys[1:] != sorted_keys[:-1]
    first &= sorted_keys != beyond
    *counts, num_out = torch.cat([valid.view(num_k, n).sum(dim=1), first.sum().reshape(1)]).tolist()
    out_row = torch.empty_like(order)
    out_row[order] = torch.cumsum(first, 0) - 1
    pairs = torch.nonzero_static(valid, size=sum(counts)).squeeze(1)  # by offset, then by input row
    out_indices = decode_keys(sorted_keys[torch.nonzero_static(first, size=num_out).squeeze(1)], out_shape)
    return Rulebook(kind, kernel_size, stride, padding, indices, out_indices, in_shape, out_shape,
                    pairs % n, out_row[pairs], tuple(counts), None)


def build_conv(indices: torch.Tensor, in_shape: Shape3, kernel_size: Shape3, stride: Shape3, padding: Shape3,
               cpu_builder: bool = True) -> Rulebook:
    """Regular (strided) sparse conv: an output site is active iff its dense receptive field holds an active site.

    CPU tensors use the numba builder unless cpu_builder=False (the torch one, as on GPU; same result)."""
    out_shape = conv_output_shape(in_shape, kernel_size, stride, padding)
    with single_intra_op_thread(indices.device):
        return _build_strided("conv", indices, in_shape, out_shape, kernel_size, stride, padding, cpu_builder)


def build_transpose(
    indices: torch.Tensor,
    in_shape: Shape3,
    kernel_size: Shape3,
    stride: Shape3,
    padding: Shape3,
    output_padding: Shape3 = (0, 0, 0),
    cpu_builder: bool = True,
) -> Rulebook:
    """Transposed sparse conv: every in-grid site that some active input reaches through the kernel is active.

    CPU tensors use the numba builder unless cpu_builder=False (the torch one, as on GPU; same result)."""
    out_shape = transpose_output_shape(in_shape, kernel_size, stride, padding, output_padding)
    with single_intra_op_thread(indices.device):
        return _build_strided("transpose", indices, in_shape, out_shape, kernel_size, stride, padding, cpu_builder)
