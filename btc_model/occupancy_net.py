"""The shape occupancy network Omega (paper Sec. 3.1, App. D) and its focal loss (Eq. 7-8).

Omega runs on the spherical grid. Sparse indices are (batch, i_theta, i_phi, i_r): the grid's
(n_theta, n_phi, n_r) plays the role of (Z, Y, X), so elevation is the "vertical" axis of the convolutions.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from btc_prep.spherical import SphericalGrid

from .sparse import (SparseConv3d, SparseConvTranspose3d, SparseInverseConv3d, SparseSequential, SparseTensor,
                     SubMConv3d, bn_relu, conv_output_shape)

UP_MODES = ("transpose", "inverse")


def spherical_sparse_shape(grid: SphericalGrid) -> tuple[int, int, int]:
    n_r, n_phi, n_theta = grid.shape
    return n_theta, n_phi, n_r


def spherical_input(coords: torch.Tensor, features: torch.Tensor, grid: SphericalGrid, batch_size: int
                    ) -> SparseTensor:
    """SparseTensor from batched spherical voxels: coords (S, 4) = (batch, i_r, i_phi, i_theta)."""
    idx = torch.stack([coords[:, 0], coords[:, 3], coords[:, 2], coords[:, 1]], dim=1)
    return SparseTensor(features, idx.to(torch.int32).contiguous(), spherical_sparse_shape(grid), batch_size)


class OccupancyNet(nn.Module):
    """Omega: conv (c0) -> [strided conv + SubM] (c1) -> [strided conv + SubM] (c2) -> [up + SubM] (c3)
    -> [up + SubM] (c4) -> SubM head (1 logit of P(O_S)).

    The first layer is a regular (site-dilating) conv and, with up_mode "transpose", the up-sampling layers
    are transposed convs that create sites; both let Omega predict at empty voxels around the observed
    ones, which is where occluded shape lies. up_mode "inverse" restores the down-sampling layers' site sets
    instead (fewer sites, cheaper), as spconv's inverse convs do.
    """

    def __init__(self, spatial_shape: tuple[int, int, int], in_channels: int = 4,
                 channels: tuple[int, ...] = (16, 32, 64, 32, 32), up_mode: str = "transpose"):
        super().__init__()
        if len(channels) != 5:
            raise ValueError(f"OccupancyNet needs 5 channel counts, got {channels}")
        if up_mode not in UP_MODES:
            raise ValueError(f"up_mode must be one of {UP_MODES}, got {up_mode!r}")
        c0, c1, c2, c3, c4 = channels
        self.up_mode = up_mode
        s0 = tuple(int(v) for v in spatial_shape)
        s1 = conv_output_shape(s0, (3, 3, 3), (2, 2, 2), (1, 1, 1))
        s2 = conv_output_shape(s1, (3, 3, 3), (2, 2, 2), (1, 1, 1))
        self.spatial_shape = s0

        def up(cin: int, cout: int, coarse: tuple[int, int, int], fine: tuple[int, int, int], key: str) -> nn.Module:
            if up_mode == "inverse":
                return SparseInverseConv3d(cin, cout, 3, indice_key=key, bias=False)
            # output = 2 * in - 1 + output_padding for kernel 3, stride 2, padding 1
            out_pad = tuple(f - (2 * c - 1) for c, f in zip(coarse, fine))
            return SparseConvTranspose3d(cin, cout, 3, stride=2, padding=1, output_padding=out_pad, bias=False)

        self.conv0 = SparseSequential(SparseConv3d(in_channels, c0, 3, padding=1, bias=False), *bn_relu(c0))
        self.down1 = SparseSequential(SparseConv3d(c0, c1, 3, stride=2, padding=1, bias=False, indice_key="occ_down1"),
                                      *bn_relu(c1), SubMConv3d(c1, c1, 3, bias=False, indice_key="occ_subm1"),
                                      *bn_relu(c1))
        self.down2 = SparseSequential(SparseConv3d(c1, c2, 3, stride=2, padding=1, bias=False, indice_key="occ_down2"),
                                      *bn_relu(c2), SubMConv3d(c2, c2, 3, bias=False, indice_key="occ_subm2"),
                                      *bn_relu(c2))
        self.up1 = SparseSequential(up(c2, c3, s2, s1, "occ_down2"), *bn_relu(c3))
        self.refine1 = SparseSequential(SubMConv3d(c3, c3, 3, bias=False), *bn_relu(c3))
        self.up2 = SparseSequential(up(c3, c4, s1, s0, "occ_down1"), *bn_relu(c4))
        # refine2 and the head run on the same sites: one rulebook (189k sites on a KITTI frame).
        self.refine2 = SparseSequential(SubMConv3d(c4, c4, 3, bias=False, indice_key="occ_fine"), *bn_relu(c4))
        self.head = SubMConv3d(c4, 1, 3, bias=True, indice_key="occ_fine")
        nn.init.constant_(self.head.bias, -2.0)  # start near P = 0.12: most region voxels are empty

    def forward(self, x: SparseTensor, region: RegionSites | None = None) -> SparseTensor:
        """1-channel logits of P(O_S) at the output sites.

        region: where R_OC u R_SM lies in this network's index space. The sites an up-sampling layer creates
        outside it are dropped before the layers after it, since P(O_S) is only defined there; on KITTI this
        removes about 40 % of the full-resolution sites, and with them most of Omega's time.
        """
        x = self.down2(self.down1(self.conv0(x)))
        if region is not None and self.up_mode == "transpose":  # an inverse conv needs its forward conv's sites
            x = self.refine1(keep_sites(self.up1(x), region.coarse))
        else:
            x = self.refine1(self.up1(x))
        x = self.refine2(keep_sites(self.up2(x), region.fine if region is not None else None))
        return self.head(x)


class RegionSites:
    """R_OC u R_SM for Omega on the spherical grid: a dense mask in sparse index order (b, theta, phi, r)
    and its half-resolution footprint (a coarse site is kept when the fine sites its kernel-3, stride-2
    up-sampling reaches include a region voxel, so pruning there loses no region site)."""

    def __init__(self, region: torch.Tensor):
        self.mask = region.permute(0, 3, 2, 1)
        self.pooled = F.max_pool3d(self.mask[:, None].float(), 3, stride=2, padding=1)[:, 0] > 0

    def fine(self, indices: torch.Tensor) -> torch.Tensor:
        i = indices.long()
        return self.mask[i[:, 0], i[:, 1], i[:, 2], i[:, 3]]

    def coarse(self, indices: torch.Tensor) -> torch.Tensor:
        i = indices.long()
        return self.pooled[i[:, 0], i[:, 1], i[:, 2], i[:, 3]]


def keep_sites(x: SparseTensor, test) -> SparseTensor:
    """The sites of x for which test(indices) is True (all when test is None), in a tensor with its own
    indice_dict: the index set may change, so the rulebooks of later layers belong to the kept sites."""
    if test is None:
        return SparseTensor(x.features, x.indices, x.spatial_shape, x.batch_size)
    inside = torch.nonzero(test(x.indices), as_tuple=True)[0]  # one wait for the size, not one per mask index
    return SparseTensor(x.features[inside], x.indices[inside], x.spatial_shape, x.batch_size)


@dataclass
class OccupancyTargets:
    """Dense per-sample targets on the spherical grid, (B, n_r, n_phi, n_theta)."""

    region: torch.Tensor  # bool: R_OC u R_SM
    label: torch.Tensor  # float 0/1
    weight: torch.Tensor  # float w_v (0 outside the region)


def gather_sites(targets: OccupancyTargets, logits: SparseTensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(in_region, label, weight) at Omega's output sites (indices (b, i_theta, i_phi, i_r))."""
    idx = logits.indices.long()
    b, t, p, r = idx[:, 0], idx[:, 1], idx[:, 2], idx[:, 3]
    return targets.region[b, r, p, t], targets.label[b, r, p, t], targets.weight[b, r, p, t]


def focal_loss_at_sites(logit: torch.Tensor, in_region: torch.Tensor, label: torch.Tensor, weight: torch.Tensor,
                        region_size: torch.Tensor, gamma: float = 2.0) -> torch.Tensor:
    """Eq. 7-8 given each site's logit and target: sum of w_v (1 - p_v)^gamma (-log p_v) over the sites in
    the region, divided by region_size."""
    # log p_v and log(1 - p_v) from the logit, numerically stable.
    log_p = torch.where(label > 0, F.logsigmoid(logit), F.logsigmoid(-logit))
    loss = weight * (1 - log_p.exp()).pow(gamma) * -log_p
    loss = torch.where(in_region, loss, torch.zeros_like(loss))
    return loss.sum() / region_size.clamp(min=1)


def occupancy_focal_loss(logits: SparseTensor, targets: OccupancyTargets, gamma: float = 2.0) -> torch.Tensor:
    """Eq. 7-8 on the spherical grid: normalised by |R_OC u R_SM|. Region voxels that Omega has no site for
    contribute no gradient; they are counted in the normaliser, as the paper's sum runs over the whole region."""
    in_region, label, weight = gather_sites(targets, logits)
    return focal_loss_at_sites(logits.features[:, 0], in_region, label, weight, targets.region.sum(), gamma)
