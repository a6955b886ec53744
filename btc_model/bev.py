"""Bird's-eye-view stages: height compression of Psi's output and the 2-D BEV network (paper App. D).

The BEV network follows OpenPCDet's BaseBEVBackbone, which the released code uses: blocks of 3x3 convs,
the first of each block strided, each block's output brought back to the input resolution by a transposed
conv and all of them concatenated. Paper App. D: "a thinner version" with 128-channel intermediate maps.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

from btc_model.config import BevConfig

# Released (OpenPCDet) batch-norm settings for the 2-D network.
_BN_EPS = 1e-3
_BN_MOMENTUM = 0.01


class HeightCompression(nn.Module):
    """Dense (B, C, D, H, W) -> (B, C * D, H, W): stack the D height slices as channels (c * D + d)."""

    def forward(self, dense: Tensor) -> Tensor:
        if dense.dim() != 5:
            raise ValueError(f"expected a dense (B, C, D, H, W) tensor, got shape {tuple(dense.shape)}")
        b, c, d, h, w = dense.shape
        return dense.reshape(b, c * d, h, w)


def _conv_bn_relu(c_in: int, c_out: int, stride: int) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, 3, stride=stride, padding=1, bias=False),
            nn.BatchNorm2d(c_out, eps=_BN_EPS, momentum=_BN_MOMENTUM), nn.ReLU()]


class BEVBackbone(nn.Module):
    """Multi-block 2-D network; output (B, sum(num_upsample_filters), H, W) at the input resolution.

    Block i: a 3x3 conv with stride layer_strides[i] from the previous block's output, then layer_nums[i]
    3x3 convs (each conv + BN + ReLU); its output is up-sampled by upsample_strides[i] (a transposed conv
    with kernel = stride, or a 1x1 conv when the stride is 1) to num_upsample_filters[i] channels.
    H and W must be divisible by the product of layer_strides.
    """

    def __init__(self, in_channels: int, layer_nums: Sequence[int], layer_strides: Sequence[int],
                 num_filters: Sequence[int], upsample_strides: Sequence[int], num_upsample_filters: Sequence[int]):
        super().__init__()
        n = len(layer_nums)
        if not (n > 0 and len(layer_strides) == len(num_filters) == len(upsample_strides)
                == len(num_upsample_filters) == n):
            raise ValueError("layer_nums, layer_strides, num_filters, upsample_strides and num_upsample_filters "
                             "need the same non-zero length")
        self.in_channels = in_channels
        self.blocks = nn.ModuleList()
        self.deblocks = nn.ModuleList()
        c_in = in_channels
        down = 1
        for i in range(n):
            down *= layer_strides[i]
            if upsample_strides[i] != down:
                raise ValueError(f"upsample_strides[{i}] = {upsample_strides[i]} must equal the cumulative "
                                 f"layer stride {down}")
            layers = _conv_bn_relu(c_in, num_filters[i], layer_strides[i])
            for _ in range(layer_nums[i]):
                layers += _conv_bn_relu(num_filters[i], num_filters[i], 1)
            self.blocks.append(nn.Sequential(*layers))
            up = upsample_strides[i]
            if up > 1:
                deconv = nn.ConvTranspose2d(num_filters[i], num_upsample_filters[i], up, stride=up, bias=False)
            else:
                deconv = nn.Conv2d(num_filters[i], num_upsample_filters[i], 1, bias=False)
            self.deblocks.append(nn.Sequential(
                deconv, nn.BatchNorm2d(num_upsample_filters[i], eps=_BN_EPS, momentum=_BN_MOMENTUM), nn.ReLU()))
            c_in = num_filters[i]
        self.total_stride = down
        self.out_channels = int(sum(num_upsample_filters))

    @classmethod
    def from_config(cls, in_channels: int, config: BevConfig) -> BEVBackbone:
        return cls(in_channels, config.layer_nums, config.layer_strides, config.num_filters,
                   config.upsample_strides, config.num_upsample_filters)

    def forward(self, features: Tensor) -> Tensor:
        if features.dim() != 4 or features.shape[1] != self.in_channels:
            raise ValueError(f"expected (B, {self.in_channels}, H, W), got {tuple(features.shape)}")
        h, w = features.shape[2:]
        if h % self.total_stride or w % self.total_stride:
            raise ValueError(f"BEV map {h} x {w} is not divisible by the network's stride {self.total_stride}")
        outs = []
        # The default (NCHW) layout, not channels-last: oneDNN's channels-last conv backward took twice as long
        # on this CPU for a forward that was no faster (benchmarks/bench_train.py).
        x = features.contiguous()
        for block, deblock in zip(self.blocks, self.deblocks):
            x = block(x)
            outs.append(deblock(x))
        return torch.cat(outs, dim=1)
