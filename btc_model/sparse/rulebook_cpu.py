"""numba rulebook builders for CPU tensors; the same pairs, in the same order, as the torch builders.

The torch builders run 3-5 vectorised ops per kernel offset (searchsorted, gathers, compares, a unique over
all pairs); on CPU the overhead of those ~100 small ops per layer dominates. Here a SubM neighbour search
is one merge per kernel row (dz, dy) of the sorted keys with themselves shifted, and a strided layer's output
sites come from a two-digit radix sort of the pairs' output keys (position in the grid row, then the row).
"""

from __future__ import annotations

import numpy as np

from btc_prep.jit import njit


@njit()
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


@njit()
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


@njit()
def _axis_table(size: int, k: int, s: int, p: int, out: int, transpose: bool) -> np.ndarray:
    """table[i, c]: the output coordinate along one axis of input coordinate c through kernel index i, or -1
    where that kernel tap gives none (a lookup instead of a division per site and tap)."""
    table = np.full((k, size), -1, np.int64)
    for i in range(k):
        for c in range(size):
            if transpose:
                o = c * s - p + i
                if 0 <= o < out:
                    table[i, c] = o
            else:
                num = c + p - i
                if num >= 0 and num % s == 0 and num // s < out:
                    table[i, c] = num // s
    return table


@njit()
def _counting_pass(keys: np.ndarray, order: np.ndarray, divisor: int, modulus: int) -> np.ndarray:
    """`order` stably re-sorted by the digit (keys // divisor) % modulus."""
    count = np.zeros(modulus + 1, np.int64)
    for t in range(order.shape[0]):
        count[(keys[order[t]] // divisor) % modulus + 1] += 1
    for d in range(modulus):
        count[d + 1] += count[d]
    out = np.empty_like(order)
    for t in range(order.shape[0]):
        p = order[t]
        d = (keys[p] // divisor) % modulus
        out[count[d]] = p
        count[d] += 1
    return out


@njit()
def _order_by_rows(keys: np.ndarray, row_width: int, num_rows: int) -> np.ndarray:
    """Stable order of positions sorting `keys` (< num_rows * row_width): a two-digit radix sort, by the
    position in the grid row (key % row_width), then by the row. Faster than merging a strided layer's 27
    sorted runs, whose indirect loads miss the cache."""
    order = _counting_pass(keys, np.arange(keys.shape[0]), 1, row_width)
    return _counting_pass(keys, order, row_width, num_rows)


@njit()
def strided_pairs(indices: np.ndarray, in_shape: np.ndarray, kernel: np.ndarray, stride: np.ndarray,
                  padding: np.ndarray, out_shape: np.ndarray, transpose: bool):
    """Pairs of a strided (or transposed) conv of sites `indices` (n, 4) int64, offsets z-major, inputs in row
    order within each offset; output sites = the sorted unique output keys, decoded to (M, 4) int32."""
    n = indices.shape[0]
    kz, ky, kx = kernel[0], kernel[1], kernel[2]
    num_k = kz * ky * kx
    oz_n, oy_n, ox_n = out_shape[0], out_shape[1], out_shape[2]
    tz = _axis_table(in_shape[0], kz, stride[0], padding[0], oz_n, transpose)
    ty = _axis_table(in_shape[1], ky, stride[1], padding[1], oy_n, transpose)
    tx = _axis_table(in_shape[2], kx, stride[2], padding[2], ox_n, transpose)
    # Site-major passes (each site's taps looked up once), counting then writing each offset's pairs at its
    # own cursor, so every offset still lists its inputs in row order.
    counts = np.zeros(num_k, np.int64)
    for row in range(n):
        z, y, x = indices[row, 1], indices[row, 2], indices[row, 3]
        for iz in range(kz):
            if tz[iz, z] < 0:
                continue
            for iy in range(ky):
                if ty[iy, y] < 0:
                    continue
                for ix in range(kx):
                    if tx[ix, x] >= 0:
                        counts[(iz * ky + iy) * kx + ix] += 1
    total = counts.sum()
    cursor = np.zeros(num_k, np.int64)
    for k in range(1, num_k):
        cursor[k] = cursor[k - 1] + counts[k - 1]
    pin = np.empty(total, np.int64)
    keys = np.empty(total, np.int64)
    for row in range(n):
        b, z, y, x = indices[row, 0], indices[row, 1], indices[row, 2], indices[row, 3]
        for iz in range(kz):
            oz = tz[iz, z]
            if oz < 0:
                continue
            for iy in range(ky):
                oy = ty[iy, y]
                if oy < 0:
                    continue
                base = ((b * oz_n + oz) * oy_n + oy) * ox_n
                for ix in range(kx):
                    ox = tx[ix, x]
                    if ox >= 0:
                        k = (iz * ky + iy) * kx + ix
                        at = cursor[k]
                        pin[at] = row
                        keys[at] = base + ox
                        cursor[k] = at + 1
    num_rows = (indices[:, 0].max() + 1 if n else 1) * oz_n * oy_n
    if num_rows <= 8 * total + 4096:
        order = _order_by_rows(keys, ox_n, num_rows)
    else:  # an output grid too big for a count per row (few sites in a huge grid)
        order = np.argsort(keys, kind="mergesort")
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
