"""BtcDet: wires the stages (Omega -> P(O_S)_perp -> Psi -> BEV -> RPN) and returns outputs and a loss dict.

Stage by stage (paper Sec. 3):
1. Omega on the spherical voxels of the scan predicts P(O_S) logits; only sites in R_OC u R_SM count.
2. The sites with P >= fusion_min_probability (at most max_fused_voxels per sample, the most probable)
   are mapped to Cartesian voxels by their centres, max-pooled per voxel (Eq. 9): P(O_S)_perp.
3. Psi takes the Cartesian point voxels and concatenates P(O_S)_perp at the configured layers (Eq. 10).
4. Height compression, the 2-D BEV network and the anchor head give proposals.
5. The ROI head refines them on f_geo (Psi's stages 2-4 and P(O_S)_perp) with 27 shifted local grids.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from btc_prep.spherical import SphericalGrid

from .backbone import BackboneOutput, SparseBackbone
from .bev import BEVBackbone, HeightCompression
from .boxes import Boxes
from .config import BtcDetConfig
from .data.collate import Batch
from .data.voxelize import VoxelGrid
from .fusion import CartesianRegionSites, spherical_index_of_sites, spherical_to_cartesian_max
from .occupancy_net import (OccupancyNet, RegionSites, _keep, focal_loss_at_sites, occupancy_focal_loss,
                            spherical_input, spherical_sparse_shape)
from .roi_head import RoiHead, RoiOutput, RoiTargets
from .rpn import AnchorHead, RPNOutput
from .sparse import SparseTensor
from .timing import no_timer


@dataclass
class DetectorOutput:
    rpn: RPNOutput
    backbone: BackboneOutput
    proposals: list[Boxes]  # the RPN's boxes after NMS (train or test counts)
    roi: RoiOutput | None  # refinement of the (sampled, in training) proposals; None without a ROI head
    roi_targets: RoiTargets | None  # training only
    occupancy_logits: SparseTensor | None  # Omega's output at its sites inside R_OC u R_SM (spherical, or Cartesian for BtcDet_3)
    occupancy_cartesian: SparseTensor | None  # P(O_S)_perp: (probability, has-value) on Cartesian sites


def _top_sites(prob: torch.Tensor, batch_index: torch.Tensor, min_probability: float, max_per_sample: int,
               batch_size: int) -> torch.Tensor:
    """Indices of the sites fused into Psi: P >= min_probability, at most max_per_sample per sample."""
    keep = torch.nonzero(prob >= min_probability).squeeze(1)
    chosen = []
    for b in range(batch_size):
        mine = keep[batch_index[keep] == b]
        if mine.numel() > max_per_sample:
            mine = mine[torch.topk(prob[mine], max_per_sample, sorted=False).indices]
        chosen.append(torch.sort(mine).values)
    return torch.cat(chosen) if chosen else keep


class BtcDet(nn.Module):
    """The detector up to the RPN. `forward(batch)` gives a DetectorOutput; `loss(output, batch)` the
    loss dict (shape, rpn terms and their weighted total)."""

    def __init__(self, config: BtcDetConfig):
        super().__init__()
        self.config = config
        data, model = config.data, config.model
        occ = model.occupancy
        self.voxel_grid = VoxelGrid(tuple(data.point_cloud_range), tuple(data.voxel_size))
        self.spherical_grid = SphericalGrid.named(occ.grid)
        # BtcDet_3 (coords "cartesian"): Omega runs on the detection voxels and predicts P(O_S)_perp directly.
        self.cartesian_omega = occ.coords == "cartesian"
        omega_shape = (self.voxel_grid.spatial_shape if self.cartesian_omega
                       else spherical_sparse_shape(self.spherical_grid))
        self.occupancy_net = (OccupancyNet(omega_shape, 4, tuple(occ.channels), occ.up_mode)
                              if occ.source == "learned" else None)
        channels = tuple(model.backbone.channels)
        self.backbone = SparseBackbone(self.voxel_grid, 4, channels[:4], channels[4],
                                       tuple(occ.fusion_layers) if occ.source != "none" else ())
        depth = self._bev_depth()
        self.height_compression = HeightCompression()
        self.bev = BEVBackbone.from_config(channels[4] * depth, model.bev)
        self.rpn = AnchorHead.from_config(config, self.bev.out_channels)
        self.roi_head = RoiHead.from_config(config, channels[:4]) if model.roi.enabled else None
        for module in self.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.momentum = model.bn_momentum

    def _bev_depth(self) -> int:
        z = self.voxel_grid.spatial_shape[0]
        for pad in (1, 1, 0):  # strided convs of stages 2-4 (kernel 3, stride 2)
            z = (z + 2 * pad - 3) // 2 + 1
        depth = (z - 3) // 2 + 1  # output conv: kernel 3, stride 2, no padding along z
        if depth < 1:
            raise ValueError(f"the voxel grid has {self.voxel_grid.spatial_shape[0]} height cells; Psi needs at "
                             "least 25 (8x down-sampling plus the height-reducing output conv)")
        return depth

    # ---------------------------------------------------------------------------------------- stages
    def occupancy(self, batch: Batch, timer=no_timer) -> tuple[SparseTensor | None, SparseTensor | None]:
        """(Omega logits inside the region, P(O_S)_perp) for the configured occupancy source."""
        occ = self.config.model.occupancy
        if occ.source == "none":
            return None, None
        if occ.source == "learned" and self.cartesian_omega:
            with timer("omega"):
                region = CartesianRegionSites(batch.regions, self.voxel_grid, self.spherical_grid, batch.rotation)
                logits = _keep(self.occupancy_net(self._voxels(batch), region), region.fine)
            with timer("fusion"):
                prob = torch.sigmoid(logits.features[:, 0])
                prob = prob.detach() if occ.detach else prob
                chosen = _top_sites(prob, logits.indices[:, 0], occ.fusion_min_probability, occ.max_fused_voxels,
                                    batch.batch_size)
                prob = prob[chosen]
                if occ.integration == "hard":
                    prob = (prob >= occ.hard_threshold).to(prob.dtype)
                cartesian = SparseTensor(torch.stack([prob, torch.ones_like(prob)], dim=1), logits.indices[chosen],
                                         self.voxel_grid.spatial_shape, batch.batch_size)
            return logits, cartesian
        if occ.source == "learned":
            with timer("omega"):
                x = spherical_input(batch.spherical_coords, batch.spherical_features, self.spherical_grid,
                                    batch.batch_size)
                region = RegionSites(batch.regions)
                logits = _keep(self.occupancy_net(x, region), region.fine)
            prob = torch.sigmoid(logits.features[:, 0])
            sites = logits.indices
        else:  # region_map (BtcDet_2): the binary R_OC u R_SM map in place of P(O_S)
            logits = None
            region = torch.nonzero(batch.regions)  # (b, i_r, i_phi, i_theta)
            sites = torch.stack([region[:, 0], region[:, 3], region[:, 2], region[:, 1]], dim=1)
            prob = torch.ones(len(sites), device=batch.regions.device)
        with timer("fusion"):
            if occ.detach:
                prob = prob.detach()
            chosen = _top_sites(prob, sites[:, 0], occ.fusion_min_probability, occ.max_fused_voxels,
                                batch.batch_size)
            prob, sites = prob[chosen], sites[chosen]
            if occ.integration == "hard":
                prob = (prob >= occ.hard_threshold).to(prob.dtype)
            cartesian = spherical_to_cartesian_max(prob, sites, self.spherical_grid, batch.rotation,
                                                   self.voxel_grid, batch.batch_size)
        return logits, cartesian

    def _voxels(self, batch: Batch) -> SparseTensor:
        return SparseTensor(batch.voxel_features, batch.voxel_coords.to(torch.int32), self.voxel_grid.spatial_shape,
                            batch.batch_size)

    def forward(self, batch: Batch, timer=no_timer) -> DetectorOutput:
        """All stages; `timer` (e.g. a StageTimer) is entered around each one for benchmarks."""
        logits, cartesian = self.occupancy(batch, timer)
        with timer("psi"):
            features = self.backbone(self._voxels(batch), cartesian if self.backbone.fuse_layers else None)
        with timer("bev"):
            bev = self.bev(self.height_compression(features.out.dense()))
        with timer("rpn"):
            rpn = self.rpn(bev)
        with timer("proposals"):
            nms = self.config.model.rpn.nms_train if self.training else self.config.model.rpn.nms_test
            proposals = self.rpn.proposals(rpn, nms)
        roi = targets = None
        if self.roi_head is not None:
            with timer("roi"):
                rois = proposals
                if self.training:
                    rois, targets = self.roi_head.sample(proposals, batch.gt_boxes, batch.gt_labels)
                roi = self.roi_head(features, cartesian if self.config.model.occupancy.fuse_fgeo else None, rois,
                                    batch.points)
        return DetectorOutput(rpn, features, proposals, roi, targets, logits, cartesian)

    def loss(self, output: DetectorOutput, batch: Batch) -> dict[str, torch.Tensor]:
        """Loss terms and 'total' = occupancy.loss_weight * L_shape + L_rpn + L_pr (Eq. 18)."""
        terms = self.rpn.loss(output.rpn, batch.gt_boxes, batch.gt_labels)
        total = terms["rpn"]
        if output.roi is not None:
            if output.roi_targets is None:
                raise ValueError("the ROI loss needs the training-mode forward (sampled RoIs and their targets)")
            terms.update(self.roi_head.loss(output.roi, output.roi_targets))
            total = total + terms["roi"]
        if output.occupancy_logits is not None:
            if batch.occupancy_targets is None:
                raise ValueError("Omega is trained with occupancy labels: build the dataset with with_labels=True")
            occ = self.config.model.occupancy
            terms["shape"] = self._shape_loss(output.occupancy_logits, batch)
            total = total + occ.loss_weight * terms["shape"]
        terms["total"] = total
        return terms

    def _shape_loss(self, logits: SparseTensor, batch: Batch) -> torch.Tensor:
        occ, targets = self.config.model.occupancy, batch.occupancy_targets
        if not self.cartesian_omega:
            return occupancy_focal_loss(logits, targets, occ.focal_gamma)
        # BtcDet_3: each Cartesian site takes the target of the spherical voxel holding its centre.
        sph, valid = spherical_index_of_sites(logits.indices, self.voxel_grid, self.spherical_grid, batch.rotation)
        b, r, p, t = sph.unbind(dim=1)
        return focal_loss_at_sites(logits.features[:, 0], valid & targets.region[b, r, p, t], targets.label[b, r, p, t],
                                   targets.weight[b, r, p, t], targets.region.sum(), occ.focal_gamma)

    @torch.no_grad()
    def detect(self, output: DetectorOutput) -> list[Boxes]:
        """Final boxes per sample: the refined boxes (score threshold and per-class NMS of model.roi), or,
        without a ROI head, the proposals scoring at least model.roi.score_threshold (a low default, because
        R11 AP is very sensitive to a high cut: notes §5)."""
        if output.roi is not None:
            return self.roi_head.detections(output.roi)
        threshold = self.config.model.roi.score_threshold
        return [p.select(p.scores >= threshold) for p in output.proposals]
