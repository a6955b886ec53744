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

from .backbone import BackboneOutput, SparseBackbone
from .bev import BEVBackbone, HeightCompression
from .boxes import Boxes
from .config import BtcDetConfig
from .data.collate import Batch
from .occupancy_sources import OccupancyOutput, occupancy_source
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


class BtcDet(nn.Module):
    """The detector up to the RPN. `forward(batch)` gives a DetectorOutput; `loss(output, batch)` the
    loss dict (shape, rpn terms and their weighted total)."""

    def __init__(self, config: BtcDetConfig):
        super().__init__()
        self.config = config
        data, model = config.data, config.model
        occ = model.occupancy
        self.voxel_grid = data.voxel_grid()
        self.occupancy_source = occupancy_source(occ, self.voxel_grid)
        # Registered here, not inside the source: the parameter names ("occupancy_net.") pick Omega's optimiser.
        self.occupancy_net = self.occupancy_source.network
        channels = tuple(model.backbone.channels)
        self.backbone = SparseBackbone(self.voxel_grid, 4, channels[:4], channels[4],
                                       tuple(occ.fusion_layers) if self.occupancy_source.fuses else ())
        depth = data.stage_shapes().out[0]
        if depth < 1:
            raise ValueError(f"the voxel grid has {self.voxel_grid.shape_xyz[2]} height layers (sparse grid "
                             f"{self.voxel_grid.spatial_shape[0]} cells with its empty top one); Psi needs at least "
                             "25 cells (8x down-sampling plus the height-reducing output conv)")
        self.height_compression = HeightCompression()
        self.bev = BEVBackbone.from_config(channels[4] * depth, model.bev)
        self.rpn = AnchorHead.from_config(config, self.bev.out_channels)
        self.roi_head = RoiHead.from_config(config, channels[:4]) if model.roi.enabled else None
        for module in self.modules():
            if isinstance(module, nn.modules.batchnorm._BatchNorm):
                module.momentum = model.bn_momentum

    # ---------------------------------------------------------------------------------------- stages
    def occupancy(self, batch: Batch, timer=no_timer) -> OccupancyOutput:
        """Omega's logits inside the region and P(O_S)_perp, from the configured occupancy source."""
        return self.occupancy_source.forward(batch, self._voxels(batch), timer)

    def _voxels(self, batch: Batch) -> SparseTensor:
        return SparseTensor(batch.voxel_features, batch.voxel_coords.to(torch.int32), self.voxel_grid.spatial_shape,
                            batch.batch_size)

    def forward(self, batch: Batch, timer=no_timer) -> DetectorOutput:
        """All stages; `timer` (e.g. a StageTimer) is entered around each one for benchmarks."""
        occupancy = self.occupancy(batch, timer)
        cartesian = occupancy.cartesian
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
        return DetectorOutput(rpn, features, proposals, roi, targets, occupancy.logits, cartesian)

    def loss(self, output: DetectorOutput, batch: Batch) -> dict[str, torch.Tensor]:
        """Loss terms and 'total' = occupancy.loss_weight * L_shape + L_rpn + L_pr (Eq. 18)."""
        terms = self.rpn.loss(output.rpn, batch.gt_boxes, batch.gt_labels)
        total = terms["rpn"]
        if output.roi is not None:
            if output.roi_targets is None:
                raise ValueError("the ROI loss needs the training-mode forward (sampled RoIs and their targets)")
            terms.update(self.roi_head.loss(output.roi, output.roi_targets))
            total = total + terms["roi"]
        shape = self.occupancy_source.loss(output.occupancy_logits, batch)
        if shape is not None:
            terms["shape"] = shape
            total = total + self.config.model.occupancy.loss_weight * shape
        terms["total"] = total
        return terms

    @staticmethod
    def loss_values(terms: dict[str, torch.Tensor]) -> dict[str, float]:
        """The loss terms as floats, copied to the host together: one synchronisation per step on a GPU, where a
        float() per term waits for the device once per term."""
        values = torch.stack([t.detach().reshape(()) for t in terms.values()]).tolist()
        return dict(zip(terms, values))

    @torch.no_grad()
    def detect(self, output: DetectorOutput) -> list[Boxes]:
        """Final boxes per sample: the refined boxes (score threshold and per-class NMS of model.roi), or,
        without a ROI head, the proposals scoring at least model.roi.score_threshold (a low default, because
        R11 AP is very sensitive to a high cut: reference notes sec. 5
        (../shared/reference/original_implementation_notes.md))."""
        if output.roi is not None:
            return self.roi_head.detections(output.roi)
        threshold = self.config.model.roi.score_threshold
        return [p.select(p.scores >= threshold) for p in output.proposals]
