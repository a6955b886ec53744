"""The detection backbone Psi (App. D): a SECOND-style sparse 3D network with 8x down-sampling, into which
P(O_S)_perp is concatenated at the chosen layers (Eq. 10)."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .data.voxelize import VoxelGrid
from .fusion import gather_at, max_pool_occupancy, merge_into_input
from .grid import OUT_LAYER, STAGE_LAYERS, STAGE_PADDING
from .sparse import SparseConv3d, SparseSequential, SparseTensor, SubMConv3d, bn_relu


@dataclass
class BackboneOutput:
    stages: list[SparseTensor]  # outputs of layers 1..4 (strides 1, 2, 4, 8)
    out: SparseTensor  # after the height-reducing output conv, stride 8 in x and y
    occupancy_per_stage: list[SparseTensor | None]  # the occupancy map fused at each stage (None if not fused)


class SparseBackbone(nn.Module):
    """Psi. Layer i (1-based) fuses maxpool^{i-1}(P(O_S)_perp) when i is in fuse_layers:
    layer 1 takes the union of point voxels and occupancy voxels as its input sites with the two occupancy
    channels appended to the point features; layers 2-4 append the pooled occupancy, gathered at their
    sites, to the output of their strided conv.
    """

    def __init__(self, voxel_grid: VoxelGrid, in_channels: int = 4, channels: tuple[int, int, int, int] = (16, 32, 64, 64),
                 out_channels: int = 128, fuse_layers: tuple[int, ...] = (1, 2), occupancy_channels: int = 2):
        super().__init__()
        if any(layer not in (1, 2, 3, 4) for layer in fuse_layers):
            raise ValueError(f"fuse_layers must be among 1..4, got {fuse_layers}")
        self.voxel_grid = voxel_grid
        self.spatial_shape = voxel_grid.spatial_shape
        self.fuse_layers = tuple(sorted(fuse_layers))
        occ = {i: occupancy_channels if i in self.fuse_layers else 0 for i in (1, 2, 3, 4)}
        c1, c2, c3, c4 = channels
        self.layer1 = SparseSequential(
            SubMConv3d(in_channels + occ[1], c1, 3, bias=False, indice_key="subm1"), *bn_relu(c1),
            SubMConv3d(c1, c1, 3, bias=False, indice_key="subm1"), *bn_relu(c1))
        self.down = nn.ModuleDict()
        self.blocks = nn.ModuleDict()
        for i, (cin, cout) in zip((2, 3, 4), ((c1, c2), (c2, c3), (c3, c4))):
            self.down[str(i)] = SparseSequential(
                SparseConv3d(cin, cout, *STAGE_LAYERS[i], bias=False, indice_key=f"spconv{i}"),
                *bn_relu(cout))
            self.blocks[str(i)] = SparseSequential(
                SubMConv3d(cout + occ[i], cout, 3, bias=False, indice_key=f"subm{i}"), *bn_relu(cout),
                SubMConv3d(cout, cout, 3, bias=False, indice_key=f"subm{i}"), *bn_relu(cout))
        self.conv_out = SparseSequential(
            SparseConv3d(c4, out_channels, *OUT_LAYER, bias=False, indice_key="spconv_down2"), *bn_relu(out_channels))
        self.out_channels = out_channels

    def forward(self, voxels: SparseTensor, occupancy: SparseTensor | None = None) -> BackboneOutput:
        if self.fuse_layers and occupancy is None:
            raise ValueError(f"this backbone fuses occupancy into layers {self.fuse_layers}: pass the occupancy map")
        fused: list[SparseTensor | None] = [None] * 4
        x = voxels
        if 1 in self.fuse_layers:
            x = merge_into_input(voxels, occupancy, self.voxel_grid)
            fused[0] = occupancy
        x = self.layer1(x)
        stages = [x]
        for i in (2, 3, 4):
            x = self.down[str(i)](x)
            if i in self.fuse_layers:
                pooled = max_pool_occupancy(occupancy, [STAGE_PADDING[j] for j in range(2, i + 1)])
                fused[i - 1] = pooled
                x = x.replace_feature(torch.cat([x.features, gather_at(x.indices, pooled)], dim=1))
            x = self.blocks[str(i)](x)
            stages.append(x)
        return BackboneOutput(stages=stages, out=self.conv_out(x), occupancy_per_stage=fused)
