"""BatchNorm1d followed by ReLU on sparse features, fused into numba passes on CPU.

Every sparse conv of the detector is followed by BatchNorm1d and ReLU. Run as the two modules they cost four
passes over the (N, C) features forward and four backward, each a separate torch op, and the backward ones run
on the autograd engine's intra-op threads, whose per-op barrier is what the conv engine avoids (conv.py). Fused,
the forward reads the input twice (statistics, then normalise-and-clip) and writes once; the backward reads
twice and writes once. The results equal the two modules' (same formulas, float64 statistics), running
statistics included; anything the fused path does not cover (GPU tensors, other dtypes, a single row in
training) runs the modules themselves.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from btc_prep.jit import njit

from .threads import run_two, single_intra_op_thread

_DTYPES = (torch.float32, torch.float64)


def bn_relu(channels: int) -> list[nn.Module]:
    """The BatchNorm1d + ReLU after a sparse conv (OpenPCDet's eps and momentum; BtcDet sets its momentum from
    the config), as the pair SparseSequential fuses."""
    return [nn.BatchNorm1d(channels, eps=1e-3, momentum=0.01), nn.ReLU()]


def fusable(norm: nn.Module, activation: nn.Module) -> bool:
    """Whether SparseSequential may run `norm` then `activation` as one fused op."""
    return type(norm) is nn.BatchNorm1d and type(activation) is nn.ReLU


@njit(nogil=True)
def _shifted_sums(x: np.ndarray, pivot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per channel, in float64: the sums of (x - pivot) and of its square. Shifting by a sample of the data keeps
    the one-pass variance free of cancellation when the mean is large against the spread."""
    n, channels = x.shape
    s1 = np.zeros(channels)
    s2 = np.zeros(channels)
    for i in range(n):
        for c in range(channels):
            d = np.float64(x[i, c]) - pivot[c]
            s1[c] += d
            s2[c] += d * d
    return s1, s2


@njit(nogil=True)
def _affine_relu(x: np.ndarray, out: np.ndarray, scale: np.ndarray, shift: np.ndarray) -> None:
    n, channels = x.shape
    for i in range(n):
        for c in range(channels):
            v = x[i, c] * scale[c] + shift[c]
            out[i, c] = max(0, v)


@njit(nogil=True)
def _masked_sums(grad: np.ndarray, x: np.ndarray, scale: np.ndarray,
                 shift: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per channel, in float64: the sums of dz and of dz * x, where dz is grad where the ReLU passed. Whether it
    passed is recomputed from x exactly as _affine_relu computed it, instead of reading the output back."""
    n, channels = x.shape
    sum_dz = np.zeros(channels)
    sum_dz_x = np.zeros(channels)
    for i in range(n):
        for c in range(channels):
            v = x[i, c] * scale[c] + shift[c]
            dz = np.float64(grad[i, c]) if v > 0 else 0.0
            sum_dz[c] += dz
            sum_dz_x[c] += dz * x[i, c]
    return sum_dz, sum_dz_x


@njit(nogil=True)
def _masked_affine(grad: np.ndarray, x: np.ndarray, out: np.ndarray, scale: np.ndarray, shift: np.ndarray,
                   a: np.ndarray, b: np.ndarray, d: np.ndarray) -> None:
    """out = a * dz + b * x + d per channel (the input gradient, its coefficients folded per channel)."""
    n, channels = x.shape
    for i in range(n):
        for c in range(channels):
            v = x[i, c] * scale[c] + shift[c]
            dz = grad[i, c] if v > 0 else grad.dtype.type(0)
            out[i, c] = a[c] * dz + b[c] * x[i, c] + d[c]


# Split the rows over two threads from this many numbers on: each pass is memory-bound, about 25 GB/s per core
# here, and handing half to the helper thread costs some tens of microseconds.
_MIN_NUMBERS_TO_SPLIT = 1 << 19


def _over_rows(kernel, arrays: tuple[np.ndarray, ...], per_channel: tuple[np.ndarray, ...], threads: int):
    """kernel(*row slices of arrays, *per_channel) over all rows: in two halves on two threads when the caller
    allows two and the arrays are big, else in one call. Returns the per-half results (one or two)."""
    n = arrays[0].shape[0]
    if threads < 2 or arrays[0].size < _MIN_NUMBERS_TO_SPLIT:
        return [kernel(*arrays, *per_channel)]
    mid = n // 2
    return list(run_two(lambda: kernel(*(a[:mid] for a in arrays), *per_channel),
                        lambda: kernel(*(a[mid:] for a in arrays), *per_channel)))


def _sum_halves(results) -> tuple[torch.Tensor, ...]:
    return tuple(torch.from_numpy(sum(parts)) for parts in zip(*results))


class _BatchNormReLU(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x, weight, bias, mean, invstd, batch_stats, threads):
        gamma = weight.detach().double() if weight is not None else torch.ones_like(mean)
        beta = bias.detach().double() if bias is not None else torch.zeros_like(mean)
        scale64 = invstd * gamma
        scale, shift = scale64.to(x.dtype), (beta - mean * scale64).to(x.dtype)
        x = x.detach()
        out = torch.empty_like(x)
        _over_rows(_affine_relu, (x.numpy(), out.numpy()), (scale.numpy(), shift.numpy()), threads)
        ctx.save_for_backward(x, mean, invstd, gamma, scale, shift)
        ctx.batch_stats = batch_stats
        ctx.affine = (weight is not None, bias is not None)
        return out

    @staticmethod
    def backward(ctx, grad_out):
        threads = torch.get_num_threads()
        x, mean, invstd, gamma, scale, shift = (t.detach() for t in ctx.saved_tensors)
        grad_out = grad_out.detach().contiguous()
        mask = (scale.numpy(), shift.numpy())
        sum_dz, sum_dz_x = _sum_halves(_over_rows(_masked_sums, (grad_out.numpy(), x.numpy()), mask, threads))
        sum_dz_xhat = invstd * (sum_dz_x - mean * sum_dz)
        grad_x = None
        if ctx.needs_input_grad[0]:
            # dx = gain * (dz - mean_dz - xhat * mean_dz_xhat), gain = gamma * invstd; with running statistics
            # the two batch means drop out (the statistics do not depend on x)
            gain = gamma * invstd
            if ctx.batch_stats:
                n = x.shape[0]
                mean_dz, mean_dz_xhat = sum_dz / n, sum_dz_xhat / n
            else:
                mean_dz = mean_dz_xhat = torch.zeros_like(mean)
            b = -gain * invstd * mean_dz_xhat
            d = gain * (mean * invstd * mean_dz_xhat - mean_dz)
            grad_x = torch.empty_like(x)
            coefficients = tuple(v.to(x.dtype).numpy() for v in (gain, b, d))
            _over_rows(_masked_affine, (grad_out.numpy(), x.numpy(), grad_x.numpy()), mask + coefficients, threads)
        has_weight, has_bias = ctx.affine
        grad_w = sum_dz_xhat.to(x.dtype) if has_weight and ctx.needs_input_grad[1] else None
        grad_b = sum_dz.to(x.dtype) if has_bias and ctx.needs_input_grad[2] else None
        return grad_x, grad_w, grad_b, None, None, None, None


def batch_norm_relu(features: torch.Tensor, norm: nn.BatchNorm1d) -> torch.Tensor:
    """relu(norm(features)) for (N, C) features, with norm's running statistics updated as the module would."""
    batch_stats = norm.training or norm.running_mean is None
    if (features.device.type != "cpu" or features.dtype not in _DTYPES or features.dim() != 2
            or (batch_stats and features.shape[0] < 2)):
        with single_intra_op_thread(features.device):
            return torch.relu(norm(features))
    threads = torch.get_num_threads()
    x = features.contiguous()
    if batch_stats:
        x_np = x.detach().numpy()
        pivot = x_np[0].astype(np.float64)
        s1, s2 = _sum_halves(_over_rows(_shifted_sums, (x_np,), (pivot,), threads))
        n = x.shape[0]
        mean = torch.from_numpy(pivot) + s1 / n
        var = (s2 / n - (s1 / n) ** 2).clamp_min(0)
        if norm.training and norm.track_running_stats:
            _update_running_stats(norm, mean, var, n)
    else:
        mean, var = norm.running_mean.double(), norm.running_var.double()
    invstd = 1.0 / torch.sqrt(var + norm.eps)
    return _BatchNormReLU.apply(x, norm.weight, norm.bias, mean, invstd, batch_stats, threads)


@torch.no_grad()
def _update_running_stats(norm: nn.BatchNorm1d, mean: torch.Tensor, var: torch.Tensor, n: int) -> None:
    """What nn.BatchNorm1d does in training: count the batch, then blend in its mean and unbiased variance."""
    norm.num_batches_tracked += 1
    factor = norm.momentum if norm.momentum is not None else 1.0 / float(norm.num_batches_tracked)
    norm.running_mean.mul_(1 - factor).add_(mean.to(norm.running_mean.dtype), alpha=factor)
    norm.running_var.mul_(1 - factor).add_((var * (n / (n - 1))).to(norm.running_var.dtype), alpha=factor)
