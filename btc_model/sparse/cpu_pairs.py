"""The CPU pair loops of a sparse conv as single GIL-free numba calls: gather -> GEMM -> scatter-add per step.

The GEMM is torch's own: the MKL `sgemm_` / `dgemm_` that libtorch_cpu exports (and torch.mm calls), reached
from numba through ctypes, so the products are bitwise those of torch.mm. Run from Python instead, a step is a
gather call, a torch.mm and a scatter call, each taking and releasing the GIL, and when the two threads of a
split layer both want the GIL each handover waits for a thread wake-up: the second thread then buys little
(docs/sparse.md). Where the symbols are missing (torch builds without MKL) `available()` is False and conv.py
keeps its torch loop.
"""

from __future__ import annotations

import ctypes
import os
from functools import cache

import numba
import numpy as np
import torch

from btc_prep.jit import njit

_N, _T = ord("N"), ord("T")


@cache
def _blas_function(name: str):
    path = os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so")
    try:
        function = getattr(ctypes.CDLL(path), name)
    except (OSError, AttributeError):
        return None
    function.restype = None
    function.argtypes = [ctypes.c_void_p] * 13
    return function


@cache
def available(dtype: torch.dtype) -> bool:
    """Whether the kernels run for this dtype: the BLAS symbol is there and, called through them, gives what
    torch.mm gives on a small check (guarding against a build whose symbol takes other integer widths)."""
    if dtype not in _GEMM_NAMES or _blas_function(_GEMM_NAMES[dtype]) is None:
        return False
    g = torch.Generator().manual_seed(0)
    features = torch.randn(7, 3, generator=g, dtype=dtype)
    weight = torch.randn(2, 3, 5, generator=g, dtype=dtype)
    pair_in, pair_out = torch.tensor([0, 2, 6, 1, 5]), torch.tensor([1, 3, 4, 0, 2])
    out = torch.empty(5, 5, dtype=dtype)
    forward_part(features, weight, None, pair_in, pair_out, [(0, 0, 3), (1, 3, 5)], out, 0, None)
    expected = torch.zeros(5, 5, dtype=dtype)
    expected.index_add_(0, pair_out[:3], features[pair_in[:3]] @ weight[0])
    expected.index_add_(0, pair_out[3:], features[pair_in[3:]] @ weight[1])
    return bool(torch.allclose(out, expected))


_GEMM_NAMES = {torch.float32: "sgemm_", torch.float64: "dgemm_"}


@njit(nogil=True)
def _gather(dst, src, rows, start, n):
    """dst[t] = src[rows[start + t]] for t < n."""
    for t in range(n):
        row = rows[start + t]
        for c in range(src.shape[1]):
            dst[t, c] = src[row, c]


@njit(nogil=True)
def _scatter_add(dst, src, rows, start, n, row_offset):
    """dst[rows[start + t] - row_offset] += src[t] for t < n."""
    for t in range(n):
        row = rows[start + t] - row_offset
        for c in range(src.shape[1]):
            dst[row, c] += src[t, c]


def _compile(blas_gemm):
    """The kernels for one dtype, calling `blas_gemm` (column-major Fortran BLAS)."""

    @numba.njit(nogil=True)
    def gemm(a, b, c, trans_a, trans_b, beta, ints, scalars):
        """Row-major c = op(a) @ op(b) + beta * c, as the column-major c^T = op(b)^T @ op(a)^T."""
        m = a.shape[1] if trans_a else a.shape[0]
        k = a.shape[0] if trans_a else a.shape[1]
        n = b.shape[0] if trans_b else b.shape[1]
        if m == 0 or n == 0:
            return
        if k == 0:
            for i in range(m):
                for j in range(n):
                    c[i, j] *= beta
            return
        ints[0], ints[1], ints[2] = n, m, k
        ints[3], ints[4], ints[5] = b.shape[1], a.shape[1], c.shape[1]
        ints[6], ints[7] = _T if trans_b else _N, _T if trans_a else _N
        scalars[0], scalars[1] = 1.0, beta
        blas_gemm(ints[6:].ctypes, ints[7:].ctypes, ints[0:].ctypes, ints[1:].ctypes, ints[2:].ctypes,
                  scalars[0:].ctypes, b.ctypes, ints[3:].ctypes, a.ctypes, ints[4:].ctypes, scalars[1:].ctypes,
                  c.ctypes, ints[5:].ctypes)

    @numba.njit(nogil=True)
    def forward_part(features, weight, pair_in, pair_out, steps, dst, row_offset, centre, bias, gathered, products):
        """dst = rows row_offset.. of sum over the steps' pairs (i, o, k) of features[i] @ weight[k], plus
        features @ weight[centre] on those rows (centre >= 0) and the bias (when given, size > 0)."""
        ints = np.zeros(8, np.int32)
        scalars = np.zeros(2, dst.dtype)
        if centre >= 0:
            gemm(features[row_offset:row_offset + dst.shape[0]], weight[centre], dst, False, False, 0.0, ints,
                 scalars)
        else:
            dst[:] = 0
        for s in range(steps.shape[0]):
            k, start, end = steps[s, 0], steps[s, 1], steps[s, 2]
            _gather(gathered, features, pair_in, start, end - start)
            gemm(gathered[:end - start], weight[k], products[:end - start], False, False, 0.0, ints, scalars)
            _scatter_add(dst, products, pair_out, start, end - start, row_offset)
        if bias.shape[0]:
            for r in range(dst.shape[0]):
                for c in range(dst.shape[1]):
                    dst[r, c] += bias[c]

    @numba.njit(nogil=True)
    def backward_part(features, grad_out, weight, pair_in, pair_out, steps, grad_x, row_offset, centre, grad_w,
                      gathered_grad, gathered_features, products):
        """The transposed pairs: grad_x (when size > 0) = rows row_offset.. of sum of grad_out[o] @ weight[k]^T
        over pairs (i, o, k) plus the centre offset on those rows; grad_w (when size > 0) += this part's
        features[i]^T @ grad_out[o] per offset (the centre offset from rows row_offset.. of both)."""
        ints = np.zeros(8, np.int32)
        scalars = np.zeros(2, features.dtype)
        need_x, need_w = grad_x.size > 0, grad_w.size > 0
        rows = grad_x.shape[0]
        if need_x:
            if centre >= 0:
                gemm(grad_out[row_offset:row_offset + rows], weight[centre], grad_x, False, True, 0.0, ints,
                     scalars)
            else:
                grad_x[:] = 0
        if need_w and centre >= 0:
            gemm(features[row_offset:row_offset + rows], grad_out[row_offset:row_offset + rows], grad_w[centre],
                 True, False, 1.0, ints, scalars)
        for s in range(steps.shape[0]):
            k, start, end = steps[s, 0], steps[s, 1], steps[s, 2]
            n = end - start
            _gather(gathered_grad, grad_out, pair_out, start, n)
            if need_x:
                gemm(gathered_grad[:n], weight[k], products[:n], False, True, 0.0, ints, scalars)
                _scatter_add(grad_x, products, pair_in, start, n, row_offset)
            if need_w:
                _gather(gathered_features, features, pair_in, start, n)
                gemm(gathered_features[:n], gathered_grad[:n], grad_w[k], True, False, 1.0, ints, scalars)

    return forward_part, backward_part


@cache
def _kernels(dtype: torch.dtype):
    return _compile(_blas_function(_GEMM_NAMES[dtype]))


def most_pairs(steps: list[tuple[int, int, int]]) -> int:
    """The pairs of the longest (offset, start, end) step: what a step's buffers must hold."""
    return max((end - start for _, start, end in steps), default=0)


def _steps_array(steps: list[tuple[int, int, int]]) -> np.ndarray:
    return np.array(steps, np.int64).reshape(-1, 3)


def forward_part(features: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None, pair_in: torch.Tensor,
                 pair_out: torch.Tensor, steps: list[tuple[int, int, int]], dst: torch.Tensor, row_offset: int,
                 centre: int | None) -> None:
    """Writes dst (contiguous; rows row_offset.. of the layer's output, or a private full-size buffer with
    row_offset 0, centre None and no bias): the steps' pair products, the centre offset and the bias.
    features (N, Cin) and weight (K, Cin, Cout) contiguous, not requiring grad."""
    most = most_pairs(steps)
    x = features.numpy()
    no_bias = np.zeros(0, x.dtype)
    _kernels(features.dtype)[0](
        x, weight.numpy(), pair_in.numpy(), pair_out.numpy(), _steps_array(steps), dst.numpy(), row_offset,
        -1 if centre is None else centre, no_bias if bias is None else bias.numpy(),
        np.empty((most, x.shape[1]), x.dtype), np.empty((most, dst.shape[1]), x.dtype))


def backward_part(features: torch.Tensor, grad_out: torch.Tensor, weight: torch.Tensor, pair_in: torch.Tensor,
                  pair_out: torch.Tensor, steps: list[tuple[int, int, int]], grad_x: torch.Tensor | None,
                  row_offset: int, centre: int | None, grad_w: torch.Tensor | None) -> None:
    """Writes grad_x (rows row_offset.. of the input gradient, or a private full-size buffer with row_offset 0
    and centre None) and adds this part's weight gradient into grad_w (K, Cin, Cout); either may be None."""
    most = most_pairs(steps)
    x, g = features.numpy(), grad_out.numpy()
    nothing = np.zeros((0, x.shape[1]), x.dtype)
    _kernels(features.dtype)[1](
        x, g, weight.numpy(), pair_in.numpy(), pair_out.numpy(), _steps_array(steps),
        nothing if grad_x is None else grad_x.numpy(), row_offset, -1 if centre is None else centre,
        np.zeros((0, 0, 0), x.dtype) if grad_w is None else grad_w.numpy(),
        np.empty((most, g.shape[1]), x.dtype), np.empty((most if grad_w is not None else 0, x.shape[1]), x.dtype),
        np.empty((most if grad_x is not None else 0, x.shape[1]), x.dtype))
