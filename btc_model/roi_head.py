"""Occlusion-aware proposal refinement (paper Sec. 3.3, App. C.2 Eq. 14-17, App. D): f_geo, shifted local
grids with trilinear pooling, the aggregation network, proposal sampling, targets, L_pr and post-processing.

f_geo (LocalGeometry) has two layouts: the paper's 400 x 352 x 5 KITTI map (stage 3's x / y resolution, stage
4's z; the default) and the released `x_combine` on Psi's stride-8 grid (200 x 176 x 5). The branches reuse the
backbone's own conv geometry and indice keys ("spconv3", "spconv4"), so they land on exactly the base stage's
sites and can be concatenated.

Residuals (Eq. 15-16) are taken in the proposal's frame, as in the released ConvHead / PV-RCNN: the centre
offset is rotated by -yaw_p before dividing by d_p (the pooled features are in that frame too), and the
heading residual is folded into [-pi/2, pi/2): a GT facing the opposite way counts as turned by pi, so the
refinement never flips a proposal's direction (the RPN's direction bins decide it).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .backbone import BackboneOutput
from .boxes import Boxes, classwise_nms, iou3d, unrotate_xy
from .config import BtcDetConfig, RoiConfig
from .data.voxelize import VoxelGrid
from .fusion import gather_at, max_pool_occupancy, voxel_centres
from .grid import STAGE_LAYERS, STAGE_PADDING, conv_output_size
from .point_pool import PointBranch, PointSet, grid_centres
from .roi_pool import GRID_SHIFTS, MapFrame, local_grid_points, trilinear_sample, trilinear_sample_nonzero
from .rpn import smooth_l1, wrap_angle
from .sparse import (SparseConv3d, SparseInverseConv3d, SparseSequential, SparseTensor, SubMConv3d, bn_relu, decode_keys,
                     flat_keys)

# Paddings of the three stride-2 windows between Psi's input grid and its stage-4 (released f_geo) grid.
FGEO_PADDINGS = [STAGE_PADDING[i] for i in (2, 3, 4)]
FGEO_LAYOUTS = ("paper", "released")
# Psi's stages whose strided windows lie between its input grid and f_geo's base stage (3 or 4).
_FGEO_DOWN_STAGES = {"paper": (2, 3), "released": (2, 3, 4)}
# Paper layout: stage 3's x / y cells (two stride-2 windows), z reduced to stage 4's count by one z-only window.
_PAPER_Z_DOWN = ((3, 1, 1), (2, 1, 1), (0, 0, 0))  # kernel, stride, padding (z, y, x)


# ------------------------------------------------------------------------------------------------ f_geo


class LocalGeometry(nn.Module):
    """f_geo: Psi's stages 2-4 (and P(O_S)_perp) fused into one sparse map of `out_channels` channels.

    layout "paper" (App. D, 400 x 352 x 5 on KITTI): stage 2 goes down one stride-2 conv (Psi's "spconv3"
    geometry and key) and stage 4 up through the inverse of "spconv4", both onto exactly stage 3's sites
    (11 x 400 x 352); they are concatenated with stage 3 (and P(O_S)_perp max-pooled through Psi's first two
    stride-2 windows), and a z-only conv (kernel 3, stride 2, no padding) takes z from 11 to 5 cells; then a
    SubM conv. Cells of 0.2 x 0.2 x 0.8 m. The paper gives only the resolution and the three sources; this
    is our reading of it.
    layout "released" (x_combine, 200 x 176 x 5): stage 2 through two stride-2 convs, stage 3 through one,
    onto stage 4's sites; concatenated with stage 4 (and P(O_S)_perp pooled through all three windows);
    two SubM convs. Cells of 0.4 x 0.4 x 0.8 m.
    Either way the sites are those of the base stage plus the pooled occupancy's (an empty but likely
    occupied cell keeps its occupancy channels).
    """

    def __init__(self, stage_channels: tuple[int, int, int, int], out_channels: int = 128,
                 fuse_occupancy: bool = True, occupancy_channels: int = 2, layout: str = "paper"):
        super().__init__()
        if layout not in FGEO_LAYOUTS:
            raise ValueError(f"f_geo layout must be one of {FGEO_LAYOUTS}, got {layout!r}")
        _, c2, c3, c4 = stage_channels
        self.layout = layout
        self.fuse_occupancy = fuse_occupancy
        occ = occupancy_channels if fuse_occupancy else 0
        if layout == "paper":
            self.from_stage2 = SparseSequential(
                SparseConv3d(c2, c3, *STAGE_LAYERS[3], bias=False, indice_key="spconv3"), *bn_relu(c3))
            self.from_stage4 = SparseSequential(
                SparseInverseConv3d(c4, c4, 3, indice_key="spconv4", bias=False), *bn_relu(c4))
            cin = c3 + c3 + c4 + occ
            kernel, stride, padding = _PAPER_Z_DOWN
            self.fuse = SparseSequential(
                SparseConv3d(cin, out_channels, kernel, stride=stride, padding=padding, bias=False),
                *bn_relu(out_channels),
                SubMConv3d(out_channels, out_channels, 3, bias=False, indice_key="fgeo"), *bn_relu(out_channels))
        else:
            # Released x_combine: down2 32 -> 32 -> 64, down3 64 -> 64 (here c2 -> c2 -> c3 and c3 -> c3).
            self.from_stage2 = SparseSequential(
                SparseConv3d(c2, c2, *STAGE_LAYERS[3], bias=False, indice_key="spconv3"), *bn_relu(c2),
                SparseConv3d(c2, c3, *STAGE_LAYERS[4], bias=False, indice_key="spconv4"), *bn_relu(c3))
            self.from_stage3 = SparseSequential(
                SparseConv3d(c3, c3, *STAGE_LAYERS[4], bias=False, indice_key="spconv4"), *bn_relu(c3))
            cin = 2 * c3 + c4 + occ
            self.fuse = SparseSequential(
                SubMConv3d(cin, out_channels, 3, bias=False, indice_key="fgeo"), *bn_relu(out_channels),
                SubMConv3d(out_channels, out_channels, 3, bias=False, indice_key="fgeo"), *bn_relu(out_channels))
        self.in_channels = cin
        self.out_channels = out_channels

    def occupancy_windows(self) -> list[tuple[int, int, int]]:
        """Paddings of the stride-2 max-pool windows that take P(O_S)_perp onto the combined grid."""
        return [STAGE_PADDING[i] for i in _FGEO_DOWN_STAGES[self.layout]]

    def map_frame(self, voxel_grid: VoxelGrid) -> MapFrame:
        """Where f_geo's cells lie, for Psi's input grid `voxel_grid`."""
        layers = [STAGE_LAYERS[i] for i in _FGEO_DOWN_STAGES[self.layout]]
        if self.layout == "paper":
            layers.append(_PAPER_Z_DOWN)
        return MapFrame.after_layers(voxel_grid, layers)

    def combine(self, stages: Sequence[SparseTensor], occupancy: SparseTensor | None) -> SparseTensor:
        """The concatenation of the three stages (and pooled occupancy) on the base stage's grid, before the
        fusing convs: [stage 2 down, stage 3, stage 4 up] (paper) or [stage 2 down, stage 3 down, stage 4]."""
        if len(stages) != 4:
            raise ValueError(f"expected Psi's 4 stage outputs, got {len(stages)}")
        if self.layout == "paper":
            base = stages[2]
            parts = [self.from_stage2(stages[1]), base, self.from_stage4(stages[3])]
        else:
            base = stages[3]
            parts = [self.from_stage2(stages[1]), self.from_stage3(stages[2]), base]
        sites = base.indices
        if self.fuse_occupancy:
            if occupancy is None:
                raise ValueError("this f_geo fuses P(O_S)_perp (fuse_fgeo): pass the occupancy map")
            pooled = max_pool_occupancy(occupancy, self.occupancy_windows())
            parts.append(pooled)
            # Unique flat keys: the canonical (b, z, y, x) order of a row-wise unique, at a 1-D sort's cost.
            keys = torch.unique(flat_keys(torch.cat([sites, pooled.indices]), base.spatial_shape))
            sites = decode_keys(keys, base.spatial_shape)
        for part in parts:
            if part.spatial_shape != base.spatial_shape:
                raise ValueError(f"f_geo parts on different grids: {part.spatial_shape} vs the base stage's "
                                 f"{base.spatial_shape} (are the stages Psi's, with its STAGE_PADDING?)")
        features = torch.cat([gather_at(sites, part) for part in parts], dim=1)
        return SparseTensor(features, sites.to(torch.int32).contiguous(), base.spatial_shape, base.batch_size)

    def forward(self, stages: Sequence[SparseTensor], occupancy: SparseTensor | None) -> SparseTensor:
        return self.fuse(self.combine(stages, occupancy))


# ----------------------------------------------------------------------------------------- box coding


def fold_heading(angle: Tensor) -> Tensor:
    """Angle modulo pi, in [-pi/2, pi/2): the heading residual of a box that may face either way."""
    return torch.remainder(angle + math.pi / 2, math.pi) - math.pi / 2


def encode_residuals(gt: Tensor, rois: Tensor) -> Tensor:
    """Eq. 15-16 in the RoI's frame: ((dx, dy) rotated by -yaw_p) / d_p, dz / h_p, log size ratios and the
    folded heading residual. (K, 7), (K, 7) -> (K, 7)."""
    dx, dy, dz = (gt[:, :3] - rois[:, :3]).unbind(-1)
    lx, ly = unrotate_xy(dx, dy, rois[:, 6])
    diag = torch.sqrt(rois[:, 3] ** 2 + rois[:, 4] ** 2)
    return torch.stack([lx / diag, ly / diag, dz / rois[:, 5],
                        torch.log(gt[:, 3] / rois[:, 3]), torch.log(gt[:, 4] / rois[:, 4]),
                        torch.log(gt[:, 5] / rois[:, 5]), fold_heading(gt[:, 6] - rois[:, 6])], dim=-1)


def decode_residuals(residuals: Tensor, rois: Tensor) -> Tensor:
    """Inverse of encode_residuals (yaw wrapped to [-pi, pi)); equals the GT up to a turn by pi."""
    diag = torch.sqrt(rois[:, 3] ** 2 + rois[:, 4] ** 2)
    lx, ly = residuals[:, 0] * diag, residuals[:, 1] * diag
    c, s = torch.cos(rois[:, 6]), torch.sin(rois[:, 6])
    return torch.stack([rois[:, 0] + c * lx - s * ly, rois[:, 1] + s * lx + c * ly,
                        rois[:, 2] + residuals[:, 2] * rois[:, 5], rois[:, 3] * torch.exp(residuals[:, 3]),
                        rois[:, 4] * torch.exp(residuals[:, 4]), rois[:, 5] * torch.exp(residuals[:, 5]),
                        wrap_angle(rois[:, 6] + residuals[:, 6])], dim=-1)


def confidence_target(iou: Tensor, bg_threshold: float, fg_threshold: float) -> Tensor:
    """Eq. 14: 1 above fg_threshold, 0 at or below bg_threshold, linear between (2 IoU - 0.5 for 0.25 / 0.75)."""
    return ((iou - bg_threshold) / (fg_threshold - bg_threshold)).clamp(0.0, 1.0)


# ------------------------------------------------------------------------------------------- sampling


def _pick(n: int, count: int, replace: bool, generator: torch.Generator | None) -> Tensor:
    if replace:
        return torch.randint(0, n, (count,), generator=generator)
    return torch.randperm(n, generator=generator)[:count]


def subsample_rois(max_iou: Tensor, settings: RoiConfig, generator: torch.Generator | None = None) -> Tensor:
    """Indices (on the host, where the sampler draws them) of the RoIs kept for training one frame (OpenPCDet's
    PV-RCNN sampler).

    fg: IoU >= min(reg_fg, cls_fg) threshold, at most round(fg_ratio * rois_per_image), without replacement.
    bg fills the rest: hard bg IoU in [bg_low_threshold, fg threshold), easy bg below bg_low_threshold,
    hard_bg_ratio of them hard (as many as exist), drawn with replacement. With no bg at all the fg are drawn
    with replacement up to rois_per_image. Always rois_per_image indices unless there is no RoI.
    """
    total = settings.rois_per_image
    fg_threshold = min(settings.reg_fg_threshold, settings.cls_fg_threshold)
    cpu = max_iou.detach().cpu()
    fg = torch.nonzero(cpu >= fg_threshold).view(-1)
    easy = torch.nonzero(cpu < settings.bg_low_threshold).view(-1)
    hard = torch.nonzero((cpu < fg_threshold) & (cpu >= settings.bg_low_threshold)).view(-1)
    n_bg = hard.numel() + easy.numel()
    if fg.numel() and n_bg:
        fg = fg[_pick(fg.numel(), min(round(settings.fg_ratio * total), fg.numel()), False, generator)]
    elif fg.numel():
        fg = fg[_pick(fg.numel(), total, True, generator)]
    bg_count = total - fg.numel()
    if bg_count and hard.numel() and easy.numel():
        n_hard = min(int(bg_count * settings.hard_bg_ratio), hard.numel())
        bg = torch.cat([hard[_pick(hard.numel(), n_hard, True, generator)],
                        easy[_pick(easy.numel(), bg_count - n_hard, True, generator)]])
    elif bg_count and n_bg:
        pool = hard if hard.numel() else easy
        bg = pool[_pick(pool.numel(), bg_count, True, generator)]
    else:
        bg = fg[:0]
    return torch.cat([fg, bg])


def match_rois(rois: Tensor, roi_labels: Tensor, gt: Tensor, gt_labels: Tensor) -> tuple[Tensor, Tensor]:
    """(best 3-D IoU with a GT of the RoI's class (R,), that GT's index (R,), 0 where there is none)."""
    if gt.shape[0] == 0 or rois.shape[0] == 0:
        zeros = rois.new_zeros(rois.shape[0])
        return zeros, torch.zeros(rois.shape[0], dtype=torch.long, device=rois.device)
    iou = iou3d(rois, gt.to(rois.dtype))
    iou = torch.where(roi_labels[:, None] == gt_labels[None, :].to(roi_labels.device), iou, torch.zeros_like(iou))
    return iou.max(dim=1)


# --------------------------------------------------------------------------------------------- outputs


@dataclass
class RoiOutput:
    """Head outputs for all RoIs of a batch, concatenated sample by sample (R rows)."""

    rois: Tensor  # (R, 7) the proposals refined
    roi_labels: Tensor  # (R,) 1-based class labels of the proposals
    roi_scores: Tensor  # (R,) proposal (RPN) scores
    batch_index: Tensor  # (R,) int64 sample of each RoI
    confidence: Tensor  # (R,) confidence logits (sigmoid = predicted IoU-based score)
    residuals: Tensor  # (R, 7) predicted Eq. 15-16 residuals (decode_residuals)
    batch_size: int


@dataclass
class RoiTargets:
    """Training targets of sampled RoIs, row-aligned with the RoiOutput of the sampled proposals."""

    ious: Tensor  # (R,) 3-D IoU with the matched GT of the same class (0 if none)
    gt_boxes: Tensor  # (R, 7) the matched GT (the RoI itself where the frame has no GT)
    confidence: Tensor  # (R,) y_g of Eq. 14
    residuals: Tensor  # (R, 7) encode_residuals(gt_boxes, rois)
    reg_mask: Tensor  # (R,) bool: IoU >= reg_fg_threshold


# ------------------------------------------------------------------------------------------ aggregation


class SparseGridAggregation(nn.Module):
    """App. D's aggregation over the non-empty cells only, as the paper words it ("aggregates them by sparse
    3D convolutions") and the released ConvHead does (it drops all-zero samples): the three strided convs as
    sparse convs over a batch of N * 27 local grids. An empty cell stays empty instead of taking BatchNorm's
    shift as in the dense version; a grid with no active cell gives zeros."""

    def __init__(self, channels: int, grid_zyx: tuple[int, int, int], rest: tuple[int, int, int]):
        super().__init__()
        self.grid_zyx = tuple(grid_zyx)
        self.layers = SparseSequential(
            SparseConv3d(channels, channels, 3, stride=(1, 1, 2), padding=1, bias=False), *bn_relu(channels),
            SparseConv3d(channels, channels, 3, stride=(1, 2, 2), padding=1, bias=False), *bn_relu(channels),
            SparseConv3d(channels, channels, rest, stride=rest, padding=0, bias=False), *bn_relu(channels))

    def forward(self, cells: Tensor) -> Tensor:
        """(G, C, gz, gy, gx) cell features -> (G, C)."""
        grids, c = cells.shape[:2]
        flat = cells.permute(0, 2, 3, 4, 1).reshape(-1, c)
        active = torch.nonzero((flat != 0).any(dim=1), as_tuple=True)[0]  # canonical (grid, z, y, x) order
        return self.from_active(flat[active], active, grids)

    def from_active(self, features: Tensor, active: Tensor, grids: int) -> Tensor:
        """The same from the non-zero cells only: their features (A, C) and flat (grid, z, y, x) indices
        active (A,), ascending (trilinear_sample_nonzero's output) -> (grids, C)."""
        out = self.layers(SparseTensor(features, decode_keys(active, self.grid_zyx), self.grid_zyx, grids))
        result = features.new_zeros(grids, features.shape[1])
        return result.index_put((out.indices[:, 0].long(),), out.features)


class DenseGridAggregation(nn.Sequential):
    """App. D's aggregation as dense 3-D convs over every cell of the N * 27 local grids, empty ones included:
    (G, C, gz, gy, gx) -> (G, C). A Sequential, so its parameters keep the names `aggregate.0.weight`, ...

    It always computes in float32, also under autocast. With bf16 its spatial conv / BatchNorm pairs (layers
    0-1 and 3-4, channels-last) returned non-finite and 1e37-sized weight gradients on CPUs with native bf16
    kernels (AVX512-BF16), while their BatchNorms' own gradients and every data gradient stayed below 3: the
    fault lies in those reduced-precision backward kernels, not in the values. The layers are narrow (C
    channels on a few hundred cells each), so float32 costs little of the step.
    """

    def __init__(self, channels: int, rest: tuple[int, int, int]):
        super().__init__(
            nn.Conv3d(channels, channels, 3, stride=(1, 1, 2), padding=1, bias=False),
            nn.BatchNorm3d(channels, eps=1e-3, momentum=0.01), nn.ReLU(),
            nn.Conv3d(channels, channels, 3, stride=(1, 2, 2), padding=1, bias=False),
            nn.BatchNorm3d(channels, eps=1e-3, momentum=0.01), nn.ReLU(),
            nn.Conv3d(channels, channels, rest, stride=rest, padding=0, bias=False),
            nn.BatchNorm3d(channels, eps=1e-3, momentum=0.01), nn.ReLU(),
            nn.Flatten())
        # The pooled cells arrive channels-last (a view of (points, C)); channels-last weights let oneDNN
        # take them as they are instead of re-laying them out on every call.
        self.to(memory_format=torch.channels_last_3d)

    def forward(self, cells: Tensor) -> Tensor:
        with torch.autocast(cells.device.type, enabled=False):
            return super().forward(cells.float())


# ------------------------------------------------------------------------------------------------ head


class RoiHead(nn.Module):
    """Proposal refinement: f_geo -> 27 shifted local grids per RoI -> 3-D conv aggregation -> shared FC ->
    confidence (1 logit) and residuals (7).

    voxel_grid: Psi's input grid (f_geo's cell positions follow from it, STAGE_PADDING and fgeo_layout).
    stage_channels: channels of Psi's stages 1-4. fuse_occupancy: P(O_S)_perp enters f_geo (fuse_fgeo).
    settings: everything else (RoiConfig): the network (channels, point_branches, aggregation, fgeo_layout, the
    FC layers), proposal sampling and targets, the loss and the post-processing.
    """

    def __init__(self, voxel_grid: VoxelGrid, stage_channels: tuple[int, int, int, int], fuse_occupancy: bool = True,
                 settings: RoiConfig = RoiConfig()):
        super().__init__()
        self.settings = settings
        channels = settings.channels
        self.geometry = LocalGeometry(tuple(stage_channels), channels, fuse_occupancy, layout=settings.fgeo_layout)
        self.frame = self.geometry.map_frame(voxel_grid)
        self.voxel_grid = voxel_grid
        self.raw_points = self.occupancy_points = None
        per_grid = channels
        if settings.point_branches:
            self.raw_points = PointBranch(settings.raw_point_radii, settings.raw_point_samples, settings.point_mlp)
            per_grid += self.raw_points.out_channels
            if fuse_occupancy:
                self.occupancy_points = PointBranch(settings.occupancy_point_radii, settings.occupancy_point_samples,
                                                    settings.point_mlp)
                per_grid += self.occupancy_points.out_channels
        gx, gy, gz = settings.grid_size
        # App. D: strides (1,1,2), (1,2,2) with zero padding, then a window covering what is left, unpadded.
        y2 = conv_output_size(conv_output_size(gy, 3, 1, 1), 3, 2, 1)
        x2 = conv_output_size(conv_output_size(gx, 3, 2, 1), 3, 2, 1)
        rest = (gz, y2, x2)
        if settings.aggregation == "sparse":
            self.aggregate = SparseGridAggregation(channels, (gz, gy, gx), rest)
        elif settings.aggregation == "dense":
            self.aggregate = DenseGridAggregation(channels, rest)
        else:
            raise ValueError(f"aggregation must be 'dense' or 'sparse', got {settings.aggregation!r}")
        shared_fc, branch_fc, dropout = settings.shared_fc, settings.branch_fc, settings.dropout
        self.shared = self._fc(len(GRID_SHIFTS) * per_grid, shared_fc, dropout)
        width = shared_fc[-1] if shared_fc else len(GRID_SHIFTS) * per_grid
        self.cls_branch = nn.Sequential(self._fc(width, branch_fc, dropout),
                                        nn.Linear(branch_fc[-1] if branch_fc else width, 1))
        self.reg_branch = nn.Sequential(self._fc(width, branch_fc, dropout),
                                        nn.Linear(branch_fc[-1] if branch_fc else width, 7))
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_normal_(module.weight)
                if module.bias is not None:
                    nn.init.zeros_(module.bias)
        nn.init.normal_(self.reg_branch[-1].weight, mean=0.0, std=0.001)  # released: start at the proposals
        self.channels = channels

    @staticmethod
    def _fc(cin: int, widths: tuple[int, ...], dropout: float) -> nn.Sequential:
        layers: list[nn.Module] = []
        for width in widths:
            layers += [nn.Linear(cin, width, bias=False), nn.BatchNorm1d(width, eps=1e-3, momentum=0.01), nn.ReLU()]
            if dropout > 0:
                layers.append(nn.Dropout(dropout))
            cin = width
        return nn.Sequential(*layers)

    @classmethod
    def from_config(cls, config: BtcDetConfig, stage_channels: tuple[int, int, int, int]) -> RoiHead:
        return cls(config.data.voxel_grid(), stage_channels, config.model.occupancy.fuse_fgeo, config.model.roi)

    # ------------------------------------------------------------------------------------- forward
    def _cell_points(self, rois: Tensor, batch_index: Tensor) -> tuple[Tensor, Tensor]:
        """Centres of the local grids' cells (N * 27 * gz * gy * gx, 3), in (RoI, grid, z, y, x) order, and
        their samples."""
        s = self.settings
        points = local_grid_points(rois, s.grid_size, s.shift_lambda, s.size_factor)
        per_roi = points[0].numel() // 3
        return points.reshape(-1, 3), batch_index[:, None].expand(-1, per_roi).reshape(-1)

    def pool(self, fgeo: SparseTensor, rois: Tensor, batch_index: Tensor) -> Tensor:
        """f_geo at the cells of the 27 local grids: (N, 7) -> (N * 27, C, gz, gy, gx)."""
        gx, gy, gz = self.settings.grid_size
        feats = trilinear_sample(fgeo, self.frame, *self._cell_points(rois, batch_index))
        return feats.view(-1, gz, gy, gx, feats.shape[1]).permute(0, 4, 1, 2, 3)

    def pool_and_aggregate(self, fgeo: SparseTensor, rois: Tensor, batch_index: Tensor) -> Tensor:
        """The aggregated local grids (N * 27, C): the sparse aggregation reads only the non-zero cells
        (trilinear_sample_nonzero), never the (N * 27, C, gz, gy, gx) volume; the dense one the volume."""
        if isinstance(self.aggregate, SparseGridAggregation):
            feats, active = trilinear_sample_nonzero(fgeo, self.frame, *self._cell_points(rois, batch_index))
            return self.aggregate.from_active(feats, active, rois.shape[0] * len(GRID_SHIFTS))
        return self.aggregate(self.pool(fgeo, rois, batch_index))

    def occupancy_point_set(self, occupancy: SparseTensor) -> PointSet:
        """The fused P(O_S)_perp voxels as points: their centres and probabilities (feature channel 0)."""
        idx = occupancy.indices.long()
        coords = torch.promote_types(occupancy.features.dtype, torch.float32)  # as forward's positions
        return PointSet(voxel_centres(idx, self.voxel_grid, coords), occupancy.features[:, 0], idx[:, 0])

    def forward(self, backbone: BackboneOutput, occupancy: SparseTensor | None, proposals: Sequence[Boxes],
                points: Sequence[Tensor] | None = None) -> RoiOutput:
        """points: per-sample raw points (N_i, >= 4: x, y, z, intensity); needed with the point branches."""
        batch_size = backbone.stages[3].batch_size
        if len(proposals) != batch_size:
            raise ValueError(f"batch of {batch_size} samples but {len(proposals)} proposal sets")
        dev = backbone.stages[3].features.device
        rois = torch.cat([p.boxes.detach() for p in proposals]).to(dev)
        labels = torch.cat([p.labels for p in proposals]).to(dev).long()
        scores = torch.cat([p.scores.detach() for p in proposals]).to(dev)
        batch_index = torch.cat([torch.full((len(p),), b, dtype=torch.long, device=dev)
                                 for b, p in enumerate(proposals)])
        n = rois.shape[0]
        if n == 0:
            empty = backbone.stages[3].features.new_zeros(0)
            return RoiOutput(rois, labels, scores, batch_index, empty, empty.view(0, 7), batch_size)
        fgeo = self.geometry(backbone.stages, occupancy)
        # Positions stay in at least float32 whatever autocast gives the features: bf16 resolves a coordinate
        # 32 m out only to 0.25 m, against point-branch ball radii of 0.4 m.
        coords = torch.promote_types(fgeo.features.dtype, torch.float32)
        rois_f = rois.to(coords)
        x = self.pool_and_aggregate(fgeo, rois_f, batch_index).view(n, len(GRID_SHIFTS), -1)
        if self.raw_points is not None:
            if points is None or len(points) != batch_size:
                raise ValueError("the ROI head's point branches need the batch's raw points, one tensor per sample")
            centres = grid_centres(rois_f, self.settings.shift_lambda)
            parts = [x, self.raw_points(PointSet.from_samples([p.to(coords) for p in points]), rois_f, batch_index,
                                        centres)]
            if self.occupancy_points is not None:
                parts.append(self.occupancy_points(self.occupancy_point_set(occupancy), rois_f, batch_index, centres))
            x = torch.cat(parts, dim=-1)
        x = self.shared(x.reshape(n, -1))
        return RoiOutput(rois, labels, scores, batch_index, self.cls_branch(x).squeeze(1), self.reg_branch(x),
                         batch_size)

    # ----------------------------------------------------------------------------------- training
    @torch.no_grad()
    def sample(self, proposals: Sequence[Boxes], gt_boxes: Sequence[Tensor], gt_labels: Sequence[Tensor],
               generator: torch.Generator | None = None) -> tuple[list[Boxes], RoiTargets]:
        """Training RoIs per frame (GT boxes added first when add_gt_boxes) and their targets, concatenated in
        sample order; pass the returned proposals to forward."""
        if not (len(proposals) == len(gt_boxes) == len(gt_labels)):
            raise ValueError(f"{len(proposals)} proposal sets, {len(gt_boxes)} GT box and {len(gt_labels)} label tensors")
        s = self.settings
        frames, ious = [], []
        for props, gt, lab in zip(proposals, gt_boxes, gt_labels):
            rois, labels, scores = props.boxes.detach(), props.labels.long(), props.scores.detach()
            gt = gt.to(device=rois.device, dtype=rois.dtype)
            lab = lab.to(rois.device).long()
            if gt.dim() != 2 or gt.shape[1] != 7 or lab.shape != gt.shape[:1]:
                raise ValueError(f"GT boxes must be (G, 7) with labels (G,), got {tuple(gt.shape)}, {tuple(lab.shape)}")
            if s.add_gt_boxes:
                rois, labels = torch.cat([rois, gt]), torch.cat([labels, lab])
                scores = torch.cat([scores, scores.new_ones(gt.shape[0])])
            max_iou, assigned = match_rois(rois, labels, gt, lab)
            frames.append((rois, labels, scores, gt, assigned))
            ious.append(max_iou)
        # The batch's IoUs go to the sampler on the host, and the kept indices back, in one copy each.
        host_ious = torch.cat(ious).cpu().split([iou.shape[0] for iou in ious])
        keeps = [subsample_rois(iou, s, generator) for iou in host_ious]
        keeps = torch.cat(keeps).to(ious[0].device).split([k.shape[0] for k in keeps])
        out: list[Boxes] = []
        parts: list[tuple[Tensor, Tensor]] = []
        for (rois, labels, scores, gt, assigned), max_iou, keep in zip(frames, ious, keeps):
            out.append(Boxes(rois[keep], scores[keep], labels[keep]))
            matched = gt[assigned[keep]] if gt.shape[0] else rois[keep]
            parts.append((max_iou[keep], matched))
        ious = torch.cat([p[0] for p in parts])
        matched = torch.cat([p[1] for p in parts])
        rois = torch.cat([b.boxes for b in out])
        targets = RoiTargets(ious, matched, confidence_target(ious, s.cls_bg_threshold, s.cls_fg_threshold),
                             encode_residuals(matched, rois), ious >= s.reg_fg_threshold)
        return out, targets

    def loss(self, output: RoiOutput, targets: RoiTargets) -> dict[str, Tensor]:
        """Eq. 17: (1 / N_p) sum over the N_p sampled RoIs of BCE(confidence, y_g) plus, where IoU >= 0.55,
        the smooth-L1 of all 7 residuals (heading included). Returns roi_cls, roi_reg and their sum roi."""
        n = output.rois.shape[0]
        if targets.ious.shape[0] != n:
            raise ValueError(f"{n} RoI outputs but {targets.ious.shape[0]} targets: forward the sampled proposals")
        norm = max(n, 1)
        conf = targets.confidence.to(output.confidence)
        cls = F.binary_cross_entropy_with_logits(output.confidence, conf, reduction="sum") / norm
        diff = output.residuals - targets.residuals.to(output.residuals)
        reg = (smooth_l1(diff, self.settings.smooth_l1_beta).sum(dim=1) * targets.reg_mask.to(diff.dtype)).sum() / norm
        return {"roi_cls": cls, "roi_reg": reg, "roi": cls + reg}

    # ------------------------------------------------------------------------------------ inference
    @torch.no_grad()
    def detections(self, output: RoiOutput) -> list[Boxes]:
        """Refined boxes per sample: score = sigmoid(confidence), kept at >= score_threshold, per-class rotated
        NMS (nms_iou_threshold, nms_pre_max / nms_post_max per class), by decreasing score."""
        s = self.settings
        boxes = decode_residuals(output.residuals, output.rois.to(output.residuals.dtype))
        scores = torch.sigmoid(output.confidence)
        # Every sample's RoIs above the threshold from one read of the per-sample counts.
        samples = torch.arange(output.batch_size, device=scores.device)
        selected = (output.batch_index[None] == samples[:, None]) & (scores >= s.score_threshold)[None]
        counts = selected.sum(dim=1).tolist()
        per_sample = torch.nonzero_static(selected, size=sum(counts))[:, 1].split(counts)
        result = []
        for idx in per_sample:
            keep = idx[classwise_nms(boxes[idx], scores[idx], output.roi_labels[idx], s.nms_iou_threshold,
                                     s.nms_pre_max, s.nms_post_max)]
            result.append(Boxes(boxes[keep], scores[keep], output.roi_labels[keep]))
        return result
