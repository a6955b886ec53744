"""numba rulebook builders for CPU tensors; the same pairs, in the same order, as the torch builders.

The torch builders issue 3-5 vectorised ops per kernel offset (searchsorted, gathers, compares, a unique over
all pairs); on CPU those ~100 small ops cost 5-7 ms per layer for a KITTI frame. Here a SubM neighbour search
is one merge per kernel row (dz, dy) of the sorted keys with themselves shifted, and a strided layer's output
sites come from merging the per-offset key runs (each already sorted when the input sites are) instead of
sorting all pairs.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def _row_matches(keys: np.ndarray, row_base: int, radius_x: int, first_k: int, min_dx: int, counts: np.ndarray,
                 starts: np.ndarray, pin: np.ndarray, pout: np.ndarray, fill: bool) -> None:
    """Pairs of the kernel row whose offsets k = first_k + dx + radius_x have key displacement row_base + dx:
    input j of output o where keys[j] - keys[o] - row_base = dx in [min_dx, radius_x]. One merge per row: the
    candidates of o are consecutive keys from the first key >= keys[o] + row_base + min_dx. Counts (fill=False)
    or writes at starts[k] + counts[k] (fill=True); o increases within every offset."""
    n = keys.shape[0]
    j = 0
    for o in range(n):
        lo = keys[o] + row_base + min_dx
        while j < n and keys[j] < lo:
            j += 1
        t = j
        while t < n and keys[t] - keys[o] - row_base <= radius_x:
            k = first_k + keys[t] - keys[o] - row_base + radius_x
            if fill:
                at = starts[k] + counts[k]
                pin[at] = t
                pout[at] = o
            counts[k] += 1
            t += 1


@numba.njit(cache=True)
def subm_pairs(keys: np.ndarray, kernel: np.ndarray, row_stride: int, plane_stride: int):
    """SubM pairs of strictly increasing site keys in a grid padded by the kernel radius, where a site's
    neighbour at (dz, dy, dx) has key + dz * plane_stride + dy * row_stride + dx. Offsets z-major; the centre's
    pairs (i, i) are implied, not stored.

    Offset k < centre holds the pairs of its mirror offset num_k - 1 - k with roles swapped, so only the
    offsets after the centre are searched.
    """
    kz, ky, kx = kernel[0], kernel[1], kernel[2]
    rz, ry, rx = kz // 2, ky // 2, kx // 2
    num_k = kz * ky * kx
    centre = num_k // 2
    counts = np.zeros(num_k, np.int64)
    starts = np.zeros(num_k + 1, np.int64)
    pin = np.empty(0, np.int64)
    pout = np.empty(0, np.int64)
    for fill in (False, True):
        if fill:
            for k in range(centre):
                counts[k] = counts[num_k - 1 - k]
            for k in range(num_k):
                starts[k + 1] = starts[k] + counts[k]
            pin = np.empty(starts[num_k], np.int64)
            pout = np.empty(starts[num_k], np.int64)
            counts[:] = 0
        for row in range(centre // kx, kz * ky):
            dz, dy = row // ky - rz, row % ky - ry
            min_dx = 1 if row == centre // kx else -rx  # the centre row: only the offsets after the centre
            _row_matches(keys, dz * plane_stride + dy * row_stride, rx, row * kx, min_dx, counts, starts, pin,
                         pout, fill)
    for k in range(centre + 1, num_k):
        mirror = num_k - 1 - k
        for p in range(counts[k]):
            pin[starts[mirror] + p] = pout[starts[k] + p]
            pout[starts[mirror] + p] = pin[starts[k] + p]
    for k in range(centre):
        counts[k] = counts[num_k - 1 - k]
    return pin, pout, counts


@numba.njit(cache=True)
def _axis_output(coord: int, i: int, s: int, p: int, out: int, transpose: bool) -> int:
    """Output coordinate along one axis for kernel index i, or -1 when that kernel tap gives none."""
    if transpose:
        o = coord * s - p + i
        return o if 0 <= o < out else -1
    num = coord + p - i
    if num < 0 or num % s != 0:
        return -1
    o = num // s
    return o if o < out else -1


@numba.njit(cache=True)
def _merge_runs(keys: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Stable order of positions sorting `keys`, given that keys[bounds[r]:bounds[r + 1]] are each sorted."""
    n = keys.shape[0]
    order = np.arange(n)
    scratch = np.empty(n, np.int64)
    runs = bounds.copy()
    num_runs = runs.shape[0] - 1
    while num_runs > 1:
        merged = np.empty((num_runs + 1) // 2 + 1, np.int64)
        merged[0] = 0
        m = 0
        for r in range(0, num_runs, 2):
            lo, mid = runs[r], runs[r + 1]
            hi = runs[r + 2] if r + 1 < num_runs else mid
            a, b, t = lo, mid, lo
            while a < mid and b < hi:
                if keys[order[b]] < keys[order[a]]:
                    scratch[t] = order[b]
                    b += 1
                else:
                    scratch[t] = order[a]
                    a += 1
                t += 1
            while a < mid:
                scratch[t] = order[a]
                a += 1
                t += 1
            while b < hi:
                scratch[t] = order[b]
                b += 1
                t += 1
            m += 1
            merged[m] = hi
        order, scratch = scratch, order
        runs = merged[: m + 1]
        num_runs = m
    return order


@numba.njit(cache=True)
def strided_pairs(indices: np.ndarray, kernel: np.ndarray, stride: np.ndarray, padding: np.ndarray,
                  out_shape: np.ndarray, transpose: bool):
    """Pairs of a strided (or transposed) conv of sites `indices` (n, 4) int64, offsets z-major, inputs in row
    order within each offset; output sites = the sorted unique output keys, decoded to (M, 4) int32."""
    n = indices.shape[0]
    kz, ky, kx = kernel[0], kernel[1], kernel[2]
    num_k = kz * ky * kx
    oz_n, oy_n, ox_n = out_shape[0], out_shape[1], out_shape[2]
    # Output coordinate of every site for every kernel index, per axis: 3 * k divisions per site, not 3 * k^3.
    axis_out = np.empty((3, max(kz, ky, kx), n), np.int64)
    for a in range(3):
        for i in range(kernel[a]):
            for row in range(n):
                axis_out[a, i, row] = _axis_output(indices[row, a + 1], i, stride[a], padding[a], out_shape[a],
                                                   transpose)
    counts = np.zeros(num_k, np.int64)
    total = 0
    pin = np.empty(0, np.int64)
    keys = np.empty(0, np.int64)
    for fill in (False, True):
        if fill:
            total = counts.sum()
            pin = np.empty(total, np.int64)
            keys = np.empty(total, np.int64)
        at = 0
        for iz in range(kz):
            for iy in range(ky):
                for ix in range(kx):
                    k = (iz * ky + iy) * kx + ix
                    c = 0
                    for row in range(n):
                        oz = axis_out[0, iz, row]
                        oy = axis_out[1, iy, row]
                        ox = axis_out[2, ix, row]
                        if oz < 0 or oy < 0 or ox < 0:
                            continue
                        if fill:
                            pin[at] = row
                            keys[at] = ((indices[row, 0] * oz_n + oz) * oy_n + oy) * ox_n + ox
                            at += 1
                        c += 1
                    counts[k] = c
    bounds = np.zeros(num_k + 1, np.int64)
    sorted_runs = True
    for k in range(num_k):
        bounds[k + 1] = bounds[k] + counts[k]
        for p in range(bounds[k] + 1, bounds[k + 1]):
            if keys[p] < keys[p - 1]:
                sorted_runs = False
    order = _merge_runs(keys, bounds) if sorted_runs else np.argsort(keys, kind="mergesort")
    pout = np.empty(total, np.int64)
    uniq = np.empty(total, np.int64)
    m = -1
    for t in range(total):
        p = order[t]
        if m < 0 or keys[p] != uniq[m]:
            m += 1
            uniq[m] = keys[p]
        pout[p] = m
    out_indices = np.empty((m + 1, 4), np.int32)
    for r in range(m + 1):
        key = uniq[r]
        out_indices[r, 3] = key % ox_n
        key //= ox_n
        out_indices[r, 2] = key % oy_n
        key //= oy_n
        out_indices[r, 1] = key % oz_n
        out_indices[r, 0] = key // oz_n
    return pin, pout, counts, out_indices
