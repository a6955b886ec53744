"""Sparse max-pooling: the max over the active inputs of each window (inactive sites do not count as 0)."""

from __future__ import annotations

import torch

from .conv import SparseModule, cached_rulebook, triple
from .rulebook import build_conv
from .tensor import SparseTensor


class _PairMax(torch.autograd.Function):
    """Max over pairs per output site and channel; the gradient goes to the first maximal pair in offset order,
    which is the element dense max_pool3d picks (it scans its window in the same z, y, x order)."""

    @staticmethod
    def forward(ctx, features, pair_in, pair_out, num_out):
        c = features.shape[1]
        gathered = features.index_select(0, pair_in)
        index = pair_out.unsqueeze(1).expand(-1, c)
        out = features.new_full((num_out, c), float("-inf"))
        out.scatter_reduce_(0, index, gathered, reduce="amax", include_self=True)
        # Winner = smallest pair number attaining the max (pairs are stored in kernel-offset order).
        pair_no = torch.arange(pair_in.numel(), device=features.device).unsqueeze(1).expand(-1, c)
        big = torch.full_like(pair_no, pair_in.numel())
        cand = torch.where(gathered == out.index_select(0, pair_out), pair_no, big)
        winner = torch.full((num_out, c), pair_in.numel(), dtype=torch.int64, device=features.device)
        winner.scatter_reduce_(0, index, cand, reduce="amin", include_self=True)
        ctx.save_for_backward(pair_in[winner])
        ctx.num_in = features.shape[0]
        return out

    @staticmethod
    def backward(ctx, grad_out):
        (src,) = ctx.saved_tensors
        grad = grad_out.new_zeros(ctx.num_in, grad_out.shape[1])
        grad.scatter_add_(0, src, grad_out.contiguous())
        return grad, None, None, None


class SparseMaxPool3d(SparseModule):
    """Max-pool over the same output sites a SparseConv3d of this kernel/stride/padding would produce.

    An indice_key shared with such a conv reuses its rulebook; without one the output still comes out in
    the canonical (b, z, y, x) order, so it lines up with that conv's output either way.
    """

    def __init__(self, kernel_size: int | tuple[int, int, int], stride: int | tuple[int, int, int] | None = None,
                 padding: int | tuple[int, int, int] = 0, indice_key: str | None = None) -> None:
        super().__init__()
        self.kernel_size = triple(kernel_size)
        self.stride = triple(stride) if stride is not None else self.kernel_size
        self.padding = triple(padding)
        self.indice_key = indice_key

    def forward(self, x: SparseTensor) -> SparseTensor:
        rb = cached_rulebook(x, self.indice_key, "conv", self.kernel_size, self.stride, self.padding,
                             lambda: build_conv(x.indices, x.spatial_shape, self.kernel_size, self.stride,
                                                self.padding))
        if rb.pair_in.numel():
            feats = _PairMax.apply(x.features.contiguous(), rb.pair_in, rb.pair_out, rb.num_out)
        else:
            feats = x.features[:0]
        return SparseTensor(feats, rb.out_indices, rb.out_shape, x.batch_size, x.indice_dict)

    def extra_repr(self) -> str:
        return (f"kernel_size={self.kernel_size}, stride={self.stride}, padding={self.padding}, "
                f"indice_key={self.indice_key!r}")
