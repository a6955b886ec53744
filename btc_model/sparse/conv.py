"""Sparse convolution layers: per-offset gather -> matmul -> scatter-add over the rulebook pairs.

Weight layout (all conv layers): (kz, ky, kx, in_channels, out_channels), the layout of spconv 1.x, so W[k] is
the (Cin, Cout) matrix of kernel offset k. The dense equivalents are
  conv3d weight           = weight.permute(4, 3, 0, 1, 2)   (Cout, Cin, kz, ky, kx)   SubMConv3d, SparseConv3d
  conv_transpose3d weight = weight.permute(3, 4, 0, 1, 2)   (Cin, Cout, kz, ky, kx)   SparseConvTranspose3d,
                                                                                      SparseInverseConv3d
"""

from __future__ import annotations

import contextlib
import math
import threading
from dataclasses import dataclass
from collections.abc import Callable

import torch
from torch import nn

from .rulebook import Rulebook, build_conv, build_subm, build_transpose, same_indices, transpose_output_shape
from . import cpu_pairs
from .norm import batch_norm_relu, fusable
from .cpu_kernels import balanced_cuts, gather_add_offsets_, row_gather, row_scatter, scatter_offsets_
from .tensor import Shape3, SparseTensor
from .threads import run_two, single_intra_op_thread

BACKENDS = ("torch", "spconv", "auto")


def triple(value: int | tuple[int, ...]) -> Shape3:
    if isinstance(value, int):
        return (value, value, value)
    value = tuple(int(v) for v in value)
    if len(value) != 3:
        raise ValueError(f"expected an int or 3 ints, got {value}")
    return value


def _segments(counts: tuple[int, ...]) -> list[tuple[int, int, int]]:
    """(offset, start, end) of every non-empty offset's run of pairs."""
    segs, start = [], 0
    for k, count in enumerate(counts):
        if count:
            segs.append((k, start, start + count))
            start += count
    return segs


# CPU parallelism: a layer's work is cut in two parts, one run by the calling thread and one by a helper
# thread, each with a single intra-op thread. Per-op OpenMP parallelism (torch's default) pays a barrier per op,
# and a layer runs dozens of small ops; when the other core is busy each barrier can wait a scheduler
# time-slice, which makes one thread faster than many. Two ways to cut:
# - by result rows, for big layers: each thread scatters into its own disjoint half of the output (half the
#   cache footprint, no second full-size buffer). It needs every offset's pairs in increasing row order, which
#   all rulebooks built here from key-sorted sites have. It doubles the number of ops and halves their size,
#   so it pays only when each offset has many pairs.
# - by kernel offsets, for the smaller layers: each thread runs whole offsets, as many ops as one thread would
#   run for them, the helper into a result buffer of its own that is added at the end (cheap when the layer is
#   small). Row order does not matter. It pays once the layer moves enough numbers (pairs x the channels each
#   pair reads and writes, counted once per gradient in the backward) to outweigh starting the helper; the
#   GIL-free loop of cpu_pairs.py keeps that start cheap, so the threshold is low.
# Either way the cut is where both parts get the same work (pairs, plus the centre offset's rows): halving the
# rows instead leaves the parts unequal, since pairs are not spread evenly over the rows.
# The thresholds below and their measurements: docs/sparse.md.
_MIN_PAIRS_PER_OFFSET_TO_SPLIT_ROWS = 4000
_MIN_NUMBERS_TO_SPLIT_OFFSETS = 2_000_000

Segments = list[tuple[int, int, int]]
# Bytes of gathered rows (and of products) per gather -> matmul -> scatter step on CPU: small enough that both
# stay in a core's L2 cache next to the rows being scattered into, which a whole offset of a big layer (tens of
# thousands of pairs) does not.
_STEP_BYTES = 1 << 18
_MIN_STEP_PAIRS = 1024  # below this the per-op overhead outweighs the cache gain


def _pairs_per_step(row_bytes: int) -> int:
    return max(_MIN_STEP_PAIRS, _STEP_BYTES // max(1, row_bytes))


def _size_steps(segs: Segments, row_bytes: int) -> Segments:
    """The segments cut into consecutive steps of at most _STEP_BYTES of rows each."""
    size = _pairs_per_step(row_bytes)
    return [(k, s, min(s + size, e)) for k, start, e in segs for s in range(start, e, size)]


@dataclass(frozen=True)
class _Part:
    """A share of a layer: the result rows lo:hi and the steps of pairs that land there.

    private: the part writes into a zeroed full-size buffer of its own (returned, for the caller to add)
    instead of into rows lo:hi of the result; it then also leaves the dense centre offset and the bias to the
    shared part."""

    lo: int
    hi: int
    steps: Segments
    private: bool = False


# The row cut makes blocks of rows with these shares of the work. The two threads start at either end and take
# the next block inward when done, so when the helper starts late (the other core busy, or an OpenMP worker of
# an earlier torch op still spinning there) the calling thread goes on with its blocks. Every block runs the
# same ops whichever thread takes it, so the result does not depend on the timing. More, smaller blocks would
# also even out threads of unequal speed, but they make each offset's ops smaller, which costs more than it
# evens out (docs/sparse.md).
_ROW_BLOCK_SHARES = (1, 1)


def _plan_parts(rows: torch.Tensor, segs: Segments, num_rows: int, identity: bool, device: torch.device,
                threads: int, row_bytes: int, numbers_per_pair: int) -> list[_Part]:
    """The parts to run: blocks of result rows (for two threads sharing them), two offset halves (one per
    thread), or the whole layer. On CPU the pairs run in cache-sized steps; a GPU gets whole offsets.
    rows: the result row of every pair; identity: whether a dense centre offset (num_rows pairs) comes on top;
    row_bytes: the size of the widest feature row a step moves; numbers_per_pair: how many feature numbers one
    pair reads and writes."""
    if device.type != "cpu" or not segs:
        return [_Part(0, num_rows, segs)]
    whole = [_Part(0, num_rows, _size_steps(segs, row_bytes))]
    if threads < 2:
        return whole
    pairs = segs[-1][2]
    if pairs >= _MIN_PAIRS_PER_OFFSET_TO_SPLIT_ROWS * len(segs) and num_rows >= len(_ROW_BLOCK_SHARES):
        row_cuts = balanced_cuts(rows, segs, num_rows, int(identity), _ROW_BLOCK_SHARES)
        if row_cuts is not None:
            bounds, cuts = row_cuts
            return [_Part(bounds[j], bounds[j + 1], _size_steps(
                        [(k, cuts[j][s], cuts[j + 1][s]) for s, (k, _, _) in enumerate(segs)
                         if cuts[j + 1][s] > cuts[j][s]], row_bytes))
                    for j in range(len(_ROW_BLOCK_SHARES))]
    if len(segs) < 2 or pairs * numbers_per_pair < _MIN_NUMBERS_TO_SPLIT_OFFSETS:
        return whole
    # Cut the offsets where the two parts' work meets. Besides its pairs the shared part runs the centre offset
    # (about a pair's work per row), and the private part zeroes its buffer, which the caller adds afterwards
    # (also about a pair per row; leaving it out would give the helper the larger part).
    shared_extra = num_rows if identity else 0
    private_extra = num_rows
    cut = 1
    while cut < len(segs) - 1 and 2 * (shared_extra + segs[cut][2]) <= pairs + shared_extra + private_extra:
        cut += 1
    return [_Part(0, num_rows, _size_steps(segs[:cut], row_bytes)),
            _Part(0, num_rows, _size_steps(segs[cut:], row_bytes), private=True)]


def _part_target(part: _Part, result: torch.Tensor, source: torch.Tensor,
                 centre: torch.Tensor | None) -> torch.Tensor:
    """Where a part writes: a zeroed buffer of its own (private parts) or its rows of `result`, started with the
    centre offset's product source[lo:hi] @ centre (SubM) or with zeros."""
    if part.private:
        return torch.zeros_like(result)
    dst = result[part.lo:part.hi]
    if centre is not None:
        torch.mm(source[part.lo:part.hi], centre, out=dst)
    else:
        dst.zero_()
    return dst


def _run_parts(work: Callable[[_Part], object], parts: list[_Part]) -> list[object]:
    """[work(part) for part in parts]: one part in this thread; an offset half (private part) on the helper
    thread while this one runs the other; row blocks taken from both ends by the two threads until none is
    left."""
    if len(parts) == 1:
        return [work(parts[0])]
    if parts[1].private:
        return list(run_two(lambda: work(parts[0]), lambda: work(parts[1])))
    results: list[object] = [None] * len(parts)
    bounds = [0, len(parts)]  # the next block from the front, one past the next from the back
    lock = threading.Lock()

    def take(front: bool) -> int | None:
        with lock:
            if bounds[0] >= bounds[1]:
                return None
            if front:
                bounds[0] += 1
                return bounds[0] - 1
            bounds[1] -= 1
            return bounds[1]

    def drain(front: bool) -> None:
        while (j := take(front)) is not None:
            results[j] = work(parts[j])

    run_two(lambda: drain(True), lambda: drain(False))
    return results


class _PairConv(torch.autograd.Function):
    """out[o] = bias + sum over pairs (i, o, k) of x[i] @ W[k]; the backward runs the same pairs transposed.

    One offset at a time, in cache-sized steps: the gathered rows and products stay in cache instead of making
    a round trip through memory, whose bandwidth is the limit (docs/sparse.md).
    `identity` (SubM only, where input row = output row) is the centre offset, applied as one dense product.
    """

    @staticmethod
    def forward(ctx, features, weight, bias, pair_in, pair_out, counts, num_out, identity):
        threads = torch.get_num_threads()
        features = features.contiguous()
        with single_intra_op_thread(features.device):
            out = _PairConv._forward(features, weight, bias, pair_in, pair_out, counts, num_out, identity, threads)
        ctx.save_for_backward(features, weight, pair_in, pair_out)
        ctx.counts = counts
        ctx.identity = identity
        ctx.has_bias = bias is not None
        return out

    @staticmethod
    def _forward(features, weight, bias, pair_in, pair_out, counts, num_out, identity, threads):
        if _multiply_first(weight):
            return _PairConv._forward_narrow(features, weight, bias, pair_in, pair_out, counts, num_out, identity)
        out = features.new_empty(num_out, weight.shape[2])

        w = weight.unbind(0)

        direct = _direct_kernels(features)

        def rows(part: _Part) -> torch.Tensor | None:
            if direct:
                dst = torch.empty_like(out) if part.private else out[part.lo:part.hi]
                cpu_pairs.forward_part(features.detach(), weight.detach(),
                                       None if bias is None or part.private else bias.detach(), pair_in, pair_out,
                                       part.steps, dst, 0 if part.private else part.lo,
                                       None if part.private else identity)
                return dst if part.private else None
            dst = _part_target(part, out, features, None if identity is None else w[identity])
            add = row_scatter(dst, pair_out, part.lo)
            most = cpu_pairs.most_pairs(part.steps)
            take = row_gather(features, pair_in, most)
            product = features.new_empty(most, weight.shape[2])
            for k, start, end in part.steps:
                add(start, end, torch.mm(take(start, end), w[k], out=product[:end - start]))
            if bias is not None and not part.private:
                dst += bias
            return dst if part.private else None

        row_bytes = features.element_size() * max(weight.shape[1], weight.shape[2])
        parts = _plan_parts(pair_out, _segments(counts), num_out, identity is not None, features.device, threads,
                            row_bytes, weight.shape[1] + weight.shape[2])
        for private in _run_parts(rows, parts):
            if private is not None:
                out += private
        return out

    @staticmethod
    def _forward_narrow(features, weight, bias, pair_in, pair_out, counts, num_out, identity):
        num_k, cin, cout = weight.shape
        products = (features @ weight.permute(1, 0, 2).reshape(cin, num_k * cout)).view(-1, num_k, cout)
        if identity is not None:
            out = products[:, identity].clone(memory_format=torch.contiguous_format)
        else:
            out = features.new_zeros(num_out, cout)
        gather_add_offsets_(out, products, pair_in, pair_out, _segments(counts))
        if bias is not None:
            out += bias
        return out

    @staticmethod
    def backward(ctx, grad_out):
        threads = torch.get_num_threads()
        with single_intra_op_thread(grad_out.device), _without_autocast(grad_out.device):
            return _PairConv._backward(ctx, grad_out, threads)

    @staticmethod
    def _backward(ctx, grad_out, threads):
        features, weight, pair_in, pair_out = ctx.saved_tensors
        identity = ctx.identity
        grad_out = grad_out.contiguous()
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_b = grad_out.sum(0) if ctx.has_bias and ctx.needs_input_grad[2] else None
        if _multiply_first(weight):
            grad_x, grad_w = _PairConv._backward_narrow(ctx, grad_out, features, weight, pair_in, pair_out,
                                                        need_x, need_w)
            return grad_x, grad_w, grad_b, None, None, None, None, None
        grad_x = features.new_empty(features.shape) if need_x else None
        grad_w = None

        w_t = weight.transpose(1, 2).unbind(0)

        direct = _direct_kernels(features)

        def rows(part: _Part) -> tuple[torch.Tensor | None, torch.Tensor | None]:
            """This part's share of grad_w, and its private grad_x buffer (None when it wrote grad_x rows)."""
            gw = torch.zeros_like(weight) if need_w else None
            if direct:
                dst = None
                if need_x:
                    dst = torch.empty_like(features) if part.private else grad_x[part.lo:part.hi]
                cpu_pairs.backward_part(features.detach(), grad_out.detach(), weight.detach(), pair_in, pair_out,
                                        part.steps, dst, 0 if part.private else part.lo,
                                        None if part.private else identity, gw)
                return gw, dst if part.private else None
            gw_k = gw.unbind(0) if need_w else None
            dst = None
            if need_x:
                dst = _part_target(part, grad_x, grad_out, None if identity is None else w_t[identity])
                add = row_scatter(dst, pair_in, part.lo)
            if need_w and identity is not None and not part.private:
                torch.mm(features[part.lo:part.hi].t(), grad_out[part.lo:part.hi], out=gw_k[identity])
            most = cpu_pairs.most_pairs(part.steps)
            take_grad = row_gather(grad_out, pair_out, most)
            take_features = row_gather(features, pair_in, most) if need_w else None
            product = features.new_empty(most, features.shape[1]) if need_x else None
            for k, start, end in part.steps:
                g = take_grad(start, end)
                if need_x:
                    add(start, end, torch.mm(g, w_t[k], out=product[:end - start]))
                if need_w:
                    gw_k[k].addmm_(take_features(start, end).t(), g)
            return gw, dst if part.private else None

        if need_x or need_w:
            row_bytes = features.element_size() * max(weight.shape[1], weight.shape[2])
            numbers = (weight.shape[1] + weight.shape[2]) * (int(need_x) + int(need_w))
            parts = _plan_parts(pair_in, _segments(ctx.counts), features.shape[0], identity is not None,
                                features.device, threads, row_bytes, numbers)
            results = _run_parts(rows, parts)
            for gw, private in results:
                if private is not None:
                    grad_x += private
            if need_w:  # summed in part order, whichever thread ran which part
                grad_w = results[0][0]
                for gw, _ in results[1:]:
                    grad_w += gw
        return grad_x, grad_w, grad_b, None, None, None, None, None

    @staticmethod
    def _backward_narrow(ctx, grad_out, features, weight, pair_in, pair_out, need_x, need_w):
        """The transposed pairs of _forward_narrow: spread[i, k] = grad_out[o] over the pairs (one GEMM each
        for the input and the weight gradient then)."""
        num_k, cin, cout = weight.shape
        spread = grad_out.new_zeros(features.shape[0], num_k, cout)
        if ctx.identity is not None:
            spread[:, ctx.identity] = grad_out
        scatter_offsets_(spread, grad_out, pair_in, pair_out, _segments(ctx.counts))
        flat = spread.view(features.shape[0], num_k * cout)
        grad_x = flat @ weight.permute(1, 0, 2).reshape(cin, num_k * cout).t() if need_x else None
        grad_w = (features.t() @ flat).view(cin, num_k, cout).permute(1, 0, 2).contiguous() if need_w else None
        return grad_x, grad_w


def _direct_kernels(features: torch.Tensor) -> bool:
    """Whether the pair loops run as one GIL-free numba call per part (cpu_pairs.py) instead of torch ops."""
    return _USE_DIRECT_KERNELS and features.device.type == "cpu" and cpu_pairs.available(features.dtype)


_USE_DIRECT_KERNELS = True  # tests switch it off to compare the two loops


def _multiply_first(weight: torch.Tensor) -> bool:
    """Whether to multiply every input row by all offsets' weights in one GEMM, then gather-add the product
    rows per pair: for narrow outputs (Omega's 1-channel head) that moves K * Cout numbers per input row
    instead of Cin per pair."""
    num_k, cin, cout = weight.shape
    return cout * num_k <= 2 * cin


def pair_conv(
    features: torch.Tensor,
    weight: torch.Tensor,
    bias: torch.Tensor | None,
    pair_in: torch.Tensor,
    pair_out: torch.Tensor,
    counts: tuple[int, ...],
    num_out: int,
    identity: int | None,
) -> torch.Tensor:
    """Features (num_out, Cout) of a sparse conv given its pairs; weight (kz, ky, kx, Cin, Cout)."""
    w = weight.reshape(-1, weight.shape[-2], weight.shape[-1]).contiguous()  # the CPU kernels index it densely
    if features.shape[1] != w.shape[1]:
        raise ValueError(f"features have {features.shape[1]} channels, the layer expects {w.shape[1]}")
    if not torch.is_autocast_enabled(features.device.type):
        return _PairConv.apply(features, w, bias, pair_in, pair_out, counts, num_out, identity)
    with _without_autocast(features.device):
        return _PairConv.apply(features.float(), w.float(), None if bias is None else bias.float(), pair_in,
                               pair_out, counts, num_out, identity)


def _without_autocast(device: torch.device) -> contextlib.AbstractContextManager:
    """Autocast (mixed precision) switched off on the device, if on. Under autocast the products come out in
    half precision while the scatter-adds accumulate into buffers of the features' dtype, which index_add_
    refuses. The pairs run in float32 instead: a sum over up to 27 offsets keeps full precision, and the
    engine's output stays float32 for the layers that index into it. The cost is the half-precision GEMM
    speed-up, on a loop whose gathers and scatters bound its time on CPU (docs/sparse.md); on GPU it is not
    measured yet."""
    if torch.is_autocast_enabled(device.type):
        return torch.autocast(device.type, enabled=False)
    return contextlib.nullcontext()


def cached_rulebook(
    x: SparseTensor,
    indice_key: str | None,
    kind: str,
    kernel_size: Shape3,
    stride: Shape3,
    padding: Shape3,
    build: Callable[[], Rulebook],
) -> Rulebook:
    """The rulebook stored under indice_key when it fits this layer and input, else a new one (then stored)."""
    if indice_key is not None and indice_key in x.indice_dict:
        rb = x.indice_dict[indice_key]
        if not isinstance(rb, Rulebook):
            raise ValueError(f"indice_key {indice_key!r} holds a {type(rb).__name__}, not a Rulebook (mixed backends?)")
        if rb.matches(kind, kernel_size, stride, padding, x.indices):
            return rb
        raise ValueError(
            f"indice_key {indice_key!r} already holds a {rb.kind} rulebook (kernel {rb.kernel_size}, stride "
            f"{rb.stride}, padding {rb.padding}, {rb.in_indices.shape[0]} input sites) that does not fit this "
            f"{kind} layer (kernel {kernel_size}, stride {stride}, padding {padding}, {x.num_sites} sites)"
        )
    rb = build()
    if indice_key is not None:
        x.indice_dict[indice_key] = rb
    return rb


class SparseModule(nn.Module):
    """A module that maps SparseTensor -> SparseTensor (SparseSequential passes it the whole tensor)."""


class _SparseConvBase(SparseModule):
    def __init__(
        self,
        in_channels: int,
        out_channels: int,
        kernel_size: int | tuple[int, int, int],
        stride: int | tuple[int, int, int],
        padding: int | tuple[int, int, int],
        bias: bool,
        indice_key: str | None,
        backend: str,
    ) -> None:
        super().__init__()
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if backend == "spconv":
            from .spconv_compat import require_spconv

            require_spconv()
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.kernel_size = triple(kernel_size)
        self.stride = triple(stride)
        self.padding = triple(padding)
        self.indice_key = indice_key
        self.backend = backend
        self.weight = nn.Parameter(torch.empty(*self.kernel_size, in_channels, out_channels))
        if bias:
            self.bias = nn.Parameter(torch.empty(out_channels))
        else:
            self.register_parameter("bias", None)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # nn.Conv3d's default init (kaiming-uniform, a = sqrt(5)) with the same fan-in.
        fan_in = self.in_channels * math.prod(self.kernel_size)
        bound = 1.0 / math.sqrt(fan_in) if fan_in else 0.0
        nn.init.uniform_(self.weight, -bound, bound)
        if self.bias is not None:
            nn.init.uniform_(self.bias, -bound, bound)

    def _use_spconv(self, x: SparseTensor) -> bool:
        if self.backend == "torch" or not x.features.is_cuda:
            return False  # spconv's CPU build is racy above one thread: never a CPU backend
        from .spconv_compat import spconv_available

        return self.backend == "spconv" or spconv_available()

    def forward(self, x: SparseTensor) -> SparseTensor:
        if self._use_spconv(x):
            from .spconv_compat import spconv_forward

            return spconv_forward(self, x)
        return self._forward_torch(x)

    def _forward_torch(self, x: SparseTensor) -> SparseTensor:
        raise NotImplementedError

    def extra_repr(self) -> str:
        return (f"{self.in_channels}, {self.out_channels}, kernel_size={self.kernel_size}, stride={self.stride}, "
                f"padding={self.padding}, bias={self.bias is not None}, indice_key={self.indice_key!r}")


class SubMConv3d(_SparseConvBase):
    """Submanifold conv: output sites = input sites; equals dense conv3d (padding k // 2) read at the sites.

    stride must be 1; padding is accepted for spconv compatibility and must be 0 or kernel_size // 2 (the
    output grid is the input grid either way).
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int, int] = 3,
                 stride: int | tuple[int, int, int] = 1, padding: int | tuple[int, int, int] = 0,
                 bias: bool = True, indice_key: str | None = None, backend: str = "torch") -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, padding, bias, indice_key, backend)
        if self.stride != (1, 1, 1):
            raise ValueError(f"SubMConv3d needs stride 1, got {self.stride}")
        radius = tuple(k // 2 for k in self.kernel_size)
        if self.padding not in ((0, 0, 0), radius):
            raise ValueError(f"SubMConv3d padding must be 0 or kernel_size // 2 = {radius}, got {self.padding}")
        if any(k % 2 == 0 for k in self.kernel_size):
            raise ValueError(f"SubMConv3d needs odd kernel sizes, got {self.kernel_size}")
        self.padding = radius

    def _forward_torch(self, x: SparseTensor) -> SparseTensor:
        rb = cached_rulebook(x, self.indice_key, "subm", self.kernel_size, (1, 1, 1), self.padding,
                             lambda: build_subm(x.indices, x.spatial_shape, self.kernel_size))
        feats = pair_conv(x.features, self.weight, self.bias, rb.pair_in, rb.pair_out, rb.counts,
                          x.num_sites, rb.identity_offset)
        return x.replace_feature(feats)


class SparseConv3d(_SparseConvBase):
    """Regular sparse conv (any stride, dilation 1): output sites are exactly those where a dense conv3d with
    this kernel/stride/padding has an active input in its window; equals that conv3d read at those sites.

    With an indice_key that already holds the rulebook of a conv of the same geometry on the same input index
    set, that rulebook is reused, so two branches produce the same output sites in the same order.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int, int] = 3,
                 stride: int | tuple[int, int, int] = 1, padding: int | tuple[int, int, int] = 0,
                 bias: bool = True, indice_key: str | None = None, backend: str = "torch") -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, padding, bias, indice_key, backend)

    def _forward_torch(self, x: SparseTensor) -> SparseTensor:
        rb = cached_rulebook(x, self.indice_key, "conv", self.kernel_size, self.stride, self.padding,
                             lambda: build_conv(x.indices, x.spatial_shape, self.kernel_size, self.stride,
                                                self.padding))
        feats = pair_conv(x.features, self.weight, self.bias, rb.pair_in, rb.pair_out, rb.counts, rb.num_out, None)
        return SparseTensor(feats, rb.out_indices, rb.out_shape, x.batch_size, x.indice_dict)


class SparseConvTranspose3d(_SparseConvBase):
    """Transposed sparse conv: new sites wherever a dense conv_transpose3d's output has support; equals it there.

    Output grid: (in - 1) * stride - 2 * padding + kernel_size + output_padding.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int, int] = 3,
                 stride: int | tuple[int, int, int] = 1, padding: int | tuple[int, int, int] = 0,
                 output_padding: int | tuple[int, int, int] = 0, bias: bool = True,
                 indice_key: str | None = None, backend: str = "torch") -> None:
        super().__init__(in_channels, out_channels, kernel_size, stride, padding, bias, indice_key, backend)
        self.output_padding = triple(output_padding)

    def _forward_torch(self, x: SparseTensor) -> SparseTensor:
        rb = cached_rulebook(x, self.indice_key, "transpose", self.kernel_size, self.stride, self.padding,
                             lambda: build_transpose(x.indices, x.spatial_shape, self.kernel_size, self.stride,
                                                     self.padding, self.output_padding))
        if rb.out_shape != _transpose_shape(self, x.spatial_shape):
            raise ValueError(f"indice_key {self.indice_key!r} rulebook has output grid {rb.out_shape}, this layer "
                             f"makes {_transpose_shape(self, x.spatial_shape)}")
        feats = pair_conv(x.features, self.weight, self.bias, rb.pair_in, rb.pair_out, rb.counts, rb.num_out, None)
        return SparseTensor(feats, rb.out_indices, rb.out_shape, x.batch_size, x.indice_dict)


def _transpose_shape(layer: SparseConvTranspose3d, in_shape: Shape3) -> Shape3:
    return transpose_output_shape(in_shape, layer.kernel_size, layer.stride, layer.padding, layer.output_padding)


class SparseInverseConv3d(_SparseConvBase):
    """Inverse of the SparseConv3d that stored its rulebook under indice_key: maps that conv's output sites back
    onto its input sites (same set, same order) through the transposed pairs. Equals conv_transpose3d with the
    forward conv's kernel/stride/padding, read at the forward conv's input sites.
    """

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int | tuple[int, int, int],
                 indice_key: str, bias: bool = True, backend: str = "torch") -> None:
        if indice_key is None:
            raise ValueError("SparseInverseConv3d needs the indice_key of the SparseConv3d it inverts")
        super().__init__(in_channels, out_channels, kernel_size, 1, 0, bias, indice_key, backend)

    def _forward_torch(self, x: SparseTensor) -> SparseTensor:
        rb = x.indice_dict.get(self.indice_key)
        if not isinstance(rb, Rulebook) or rb.kind != "conv":
            raise ValueError(f"SparseInverseConv3d: no SparseConv3d rulebook under indice_key {self.indice_key!r}")
        if rb.kernel_size != self.kernel_size:
            raise ValueError(f"SparseInverseConv3d kernel {self.kernel_size} != forward conv kernel {rb.kernel_size}")
        if not same_indices(rb.out_indices, x.indices):
            raise ValueError(f"SparseInverseConv3d: input sites are not the output sites of {self.indice_key!r}")
        feats = pair_conv(x.features, self.weight, self.bias, rb.pair_out, rb.pair_in, rb.counts,
                          rb.in_indices.shape[0], None)
        return SparseTensor(feats, rb.in_indices, rb.in_shape, x.batch_size, x.indice_dict)


class SparseSequential(nn.Sequential):
    """Runs SparseModules on the tensor and any other module (BatchNorm1d, ReLU, ...) on its features.

    On CPU the feature modules run on one intra-op thread: an (N, C) BatchNorm or ReLU is a few hundred
    microseconds of work, and a per-op thread barrier can wait a whole scheduler time-slice when the other core
    is busy.
    A BatchNorm1d directly followed by a ReLU runs as one fused op (norm.py), with the same results.
    """

    def forward(self, x: SparseTensor) -> SparseTensor:
        modules = list(self)
        i = 0
        while i < len(modules):
            module = modules[i]
            if isinstance(module, SparseModule):
                x = module(x)
            elif i + 1 < len(modules) and fusable(module, modules[i + 1]):
                x = x.replace_feature(batch_norm_relu(x.features, module))  # splits its own work in two
                i += 1
            else:
                with single_intra_op_thread(x.features.device):
                    x = x.replace_feature(module(x.features))
            i += 1
        return x
