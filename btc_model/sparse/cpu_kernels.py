"""numba kernels of the CPU path: the gather of input rows, the scatter-add of product rows, and where pair lists
split by row range.

torch's CPU index_add_ and index_select pay a per-row dispatch that dominates at the narrow (16-64 channel)
rows of a sparse backbone; these loops do the same adds and gathers without it (docs/sparse.md has the
measurements). The kernels release the GIL, so the two parts of a layer run truly in parallel on two Python
threads.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from btc_prep.jit import njit

_NUMBA_DTYPES = (torch.float32, torch.float64)


@njit(nogil=True)
def _scatter_add_rows(out: np.ndarray, rows: np.ndarray, src: np.ndarray, row_offset: int) -> None:
    channels = src.shape[1]
    for p in range(rows.shape[0]):
        o = rows[p] - row_offset
        for c in range(channels):
            out[o, c] += src[p, c]


@njit(nogil=True)
def _gather_rows(dst: np.ndarray, src: np.ndarray, rows: np.ndarray) -> None:
    channels = src.shape[1]
    for p in range(rows.shape[0]):
        r = rows[p]
        for c in range(channels):
            dst[p, c] = src[r, c]


def row_gather(source: torch.Tensor, rows: torch.Tensor, max_rows: int) -> Callable[[int, int], torch.Tensor]:
    """take(start, end): source[rows[start:end]], written into one buffer of max_rows rows that every call
    reuses (the result is valid until the next call). `source` must not require grad."""
    buffer = source.new_empty(max_rows, source.shape[1])
    if (source.device.type == "cpu" and source.dtype in _NUMBA_DTYPES and source.is_contiguous()
            and rows.dtype == torch.int64):
        source_np, rows_np, buffer_np = source.numpy(), rows.numpy(), buffer.numpy()

        def take(start: int, end: int) -> torch.Tensor:
            _gather_rows(buffer_np, source_np, rows_np[start:end])
            return buffer[:end - start]
    else:
        def take(start: int, end: int) -> torch.Tensor:
            return torch.index_select(source, 0, rows[start:end], out=buffer[:end - start])
    return take


def row_scatter(target: torch.Tensor, rows: torch.Tensor, row_offset: int) -> Callable[[int, int, torch.Tensor], None]:
    """add(start, end, src): target[rows[start:end] - row_offset] += src, in place (rows may repeat).

    The numpy views are taken once per target, not once per call: a layer makes tens of calls, and the tensor
    conversions are not free. `target` and `src` must not require grad (true inside an
    autograd.Function)."""
    if (target.device.type == "cpu" and target.dtype in _NUMBA_DTYPES and target.is_contiguous()
            and rows.dtype == torch.int64):
        target_np, rows_np = target.numpy(), rows.numpy()

        def add(start: int, end: int, src: torch.Tensor) -> None:
            _scatter_add_rows(target_np, rows_np[start:end], src.contiguous().numpy(), row_offset)
    else:
        def add(start: int, end: int, src: torch.Tensor) -> None:
            target.index_add_(0, rows[start:end] - row_offset if row_offset else rows[start:end], src)
    return add


@njit(nogil=True)
def _count_below(rows: np.ndarray, starts: np.ndarray, ends: np.ndarray, mid: int, cuts: np.ndarray) -> int:
    """Pairs whose row is < mid, each segment's first position at or above mid written to cuts (the segments'
    rows are increasing, so a binary search per segment)."""
    total = 0
    for s in range(starts.shape[0]):
        lo, hi = starts[s], ends[s]
        while lo < hi:
            m = (lo + hi) // 2
            if rows[m] < mid:
                lo = m + 1
            else:
                hi = m
        cuts[s] = lo
        total += lo - starts[s]
    return total


@njit(nogil=True)
def _balanced_cuts(rows: np.ndarray, starts: np.ndarray, ends: np.ndarray, num_rows: int, rows_weight: int,
                   shares: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row bounds mids[0] = 0 < mids[1] < ... < mids[blocks] = num_rows such that block j of rows gets about
    shares[j] / sum(shares) of the work (a pair each, plus rows_weight per row), and cuts[j, s]: segment s's
    first position with row >= mids[j]. mids[0] = -1 when some segment's rows are not strictly increasing.
    Needs num_rows >= blocks."""
    blocks = shares.shape[0]
    num_segs = starts.shape[0]
    mids = np.zeros(blocks + 1, np.int64)
    cuts = np.empty((blocks + 1, num_segs), np.int64)
    pairs = 0
    for s in range(num_segs):
        pairs += ends[s] - starts[s]
        for p in range(starts[s] + 1, ends[s]):
            if rows[p] <= rows[p - 1]:
                mids[0] = -1
                return mids, cuts
    total = pairs + rows_weight * num_rows
    cuts[0] = starts
    mids[blocks] = num_rows
    cuts[blocks] = ends
    share_sum = shares.sum()
    below = 0
    for j in range(1, blocks):
        below += shares[j - 1]
        target = total * below // share_sum
        lo, hi = mids[j - 1] + 1, num_rows - (blocks - j)  # every block keeps at least one row
        while lo < hi:  # the work below a row grows with the row
            m = (lo + hi) // 2
            if _count_below(rows, starts, ends, m, cuts[j]) + rows_weight * m < target:
                lo = m + 1
            else:
                hi = m
        mids[j] = lo
        _count_below(rows, starts, ends, lo, cuts[j])
    return mids, cuts


def _segment_arrays(segments: list[tuple[int, int, int]]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    arr = np.array(segments, np.int64).reshape(-1, 3)
    return arr[:, 0].copy(), arr[:, 1].copy(), arr[:, 2].copy()


def balanced_cuts(rows: torch.Tensor, segments: list[tuple[int, int, int]], num_rows: int, rows_weight: int,
                  shares: tuple[int, ...]) -> tuple[list[int], list[list[int]]] | None:
    """Where to cut the result rows into blocks whose work is in the proportions `shares`: (row bounds, one more
    than blocks, from 0 to num_rows; per bound, where each (offset, start, end) segment of `rows` crosses it).
    The work is a pair each, plus rows_weight per result row (the dense centre offset of a SubM layer). None
    when a segment's rows are not strictly increasing (then cutting by rows would need a sort). Needs
    num_rows >= len(shares)."""
    _, starts, ends = _segment_arrays(segments)
    mids, cuts = _balanced_cuts(rows.numpy(), starts, ends, num_rows, rows_weight, np.array(shares, np.int64))
    if mids[0] < 0:
        return None
    return mids.tolist(), cuts.tolist()


@njit(nogil=True)
def _gather_add_offsets(out: np.ndarray, products: np.ndarray, pin: np.ndarray, pout: np.ndarray,
                        seg_k: np.ndarray, seg_start: np.ndarray, seg_end: np.ndarray) -> None:
    channels = out.shape[1]
    for s in range(seg_k.shape[0]):
        k = seg_k[s]
        for p in range(seg_start[s], seg_end[s]):
            i, o = pin[p], pout[p]
            for c in range(channels):
                out[o, c] += products[i, k, c]


@njit(nogil=True)
def _scatter_offsets(spread: np.ndarray, grad: np.ndarray, pin: np.ndarray, pout: np.ndarray,
                     seg_k: np.ndarray, seg_start: np.ndarray, seg_end: np.ndarray) -> None:
    channels = grad.shape[1]
    for s in range(seg_k.shape[0]):
        k = seg_k[s]
        for p in range(seg_start[s], seg_end[s]):
            i, o = pin[p], pout[p]
            for c in range(channels):
                spread[i, k, c] = grad[o, c]


def gather_add_offsets_(out: torch.Tensor, products: torch.Tensor, pair_in: torch.Tensor, pair_out: torch.Tensor,
                        segments: list[tuple[int, int, int]]) -> None:
    """out[o] += products[i, k] for every pair (i, o) of every (offset k, start, end) segment; products
    (N_in, K, C)."""
    if out.device.type == "cpu" and out.dtype in _NUMBA_DTYPES and products.dtype == out.dtype:
        _gather_add_offsets(out.numpy(), products.contiguous().numpy(), pair_in.numpy(), pair_out.numpy(),
                            *_segment_arrays(segments))
    else:
        for k, start, end in segments:
            out.index_add_(0, pair_out[start:end], products[pair_in[start:end], k])


def scatter_offsets_(spread: torch.Tensor, grad: torch.Tensor, pair_in: torch.Tensor, pair_out: torch.Tensor,
                     segments: list[tuple[int, int, int]]) -> None:
    """spread[i, k] = grad[o] for every pair (i, o) of every (offset k, start, end) segment (no (i, k) repeats
    within a rulebook); spread (N_in, K, C)."""
    if spread.device.type == "cpu" and spread.dtype in _NUMBA_DTYPES and grad.dtype == spread.dtype:
        _scatter_offsets(spread.numpy(), grad.contiguous().numpy(), pair_in.numpy(), pair_out.numpy(),
                         *_segment_arrays(segments))
    else:
        for k, start, end in segments:
            spread[pair_in[start:end], k] = grad[pair_out[start:end]]
