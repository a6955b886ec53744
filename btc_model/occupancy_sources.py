"""Occupancy sources: what BtcDet fuses into Psi and f_geo as P(O_S)_perp (paper Sec. 3.2; Tables 4 and 5).

model.occupancy.source and .coords pick one class from SOURCES:
- SphericalOmega (BtcDet main): Omega on the spherical voxels; its probabilities are mapped to Cartesian voxels
  by their centres and max-pooled per voxel (Eq. 9).
- CartesianOmega (BtcDet_3): Omega on the detection voxels predicts P(O_S)_perp directly.
- RegionMap (BtcDet_2): the binary R_OC u R_SM map in place of P(O_S), mapped as Omega's output would be.
- NoOccupancy (BtcDet_1): nothing is fused.
Whatever the source, the fused voxels are chosen the same way (`OccupancySource.fused`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from btc_prep.spherical import SphericalGrid

from .config import OccupancyConfig
from .data.collate import Batch
from .data.voxelize import VoxelGrid
from .fusion import CartesianRegionSites, spherical_index_of_sites, spherical_to_cartesian_max
from .occupancy_net import (OccupancyNet, OccupancyTargets, RegionSites, keep_sites, focal_loss_at_sites,
                            occupancy_focal_loss, spherical_input, spherical_sparse_shape)
from .sparse import SparseTensor
from .timing import no_timer


@dataclass
class OccupancyOutput:
    # Omega's output at its sites inside R_OC u R_SM (spherical, or Cartesian for BtcDet_3): what L_shape
    # trains; None without Omega.
    logits: SparseTensor | None
    # P(O_S)_perp: (probability, has-value) on Cartesian sites, for Psi and f_geo; None when nothing is fused.
    cartesian: SparseTensor | None


def _top_sites(prob: torch.Tensor, batch_index: torch.Tensor, min_probability: float,
               max_per_sample: int) -> torch.Tensor:
    """Indices of the sites fused into Psi: P >= min_probability, at most max_per_sample per sample (the most
    probable; of equal probabilities the lower index), by sample and ascending within each.

    All samples at once, with one data-dependent size (the chosen count): a rank within the sample, in order
    of probability, instead of a selection and a top-k per sample."""
    n = prob.shape[0]
    rows = torch.arange(n, device=prob.device)
    # below the threshold sorts after every kept site (probabilities and the threshold are >= 0)
    key = torch.where(prob >= min_probability, prob, -1.0)
    by_key = torch.sort(key, descending=True, stable=True).indices
    order = by_key[torch.sort(batch_index[by_key], stable=True).indices]
    in_order = batch_index[order].contiguous()
    rank = rows - torch.searchsorted(in_order, in_order)  # place within the sample, most probable first
    chosen = torch.zeros_like(key, dtype=torch.bool)
    chosen[order] = (key[order] >= 0) & (rank < max_per_sample)
    picked = torch.nonzero(chosen).squeeze(1)
    return picked[torch.sort(batch_index[picked], stable=True).indices]


class OccupancySource:
    """One way of producing P(O_S)_perp. `forward` gives the fused map and the logits L_shape needs, `loss` gives
    L_shape (None when the source learns nothing).

    `network` is Omega for the learned sources. It is not a submodule of the source: BtcDet registers it as its
    own `occupancy_net`, which keeps the parameter names of checkpoints and the separate Omega optimiser."""

    network: OccupancyNet | None = None
    fuses = True  # whether forward gives a map to fuse

    def __init__(self, config: OccupancyConfig, voxel_grid: VoxelGrid):
        self.config = config
        self.voxel_grid = voxel_grid
        self.spherical_grid = SphericalGrid.named(config.grid)

    def forward(self, batch: Batch, voxels: SparseTensor, timer=no_timer) -> OccupancyOutput:
        """voxels: the batch's Cartesian point voxels (Psi's input)."""
        raise NotImplementedError

    def loss(self, logits: SparseTensor | None, batch: Batch) -> torch.Tensor | None:
        return None

    def fused(self, prob: torch.Tensor, sites: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The sites (N, 4), and their values, that are fused: P >= fusion_min_probability, at most
        max_fused_voxels per sample (the most probable), as 1(P >= hard_threshold) under hard integration."""
        occ = self.config
        if occ.detach:
            prob = prob.detach()
        chosen = _top_sites(prob, sites[:, 0], occ.fusion_min_probability, occ.max_fused_voxels)
        prob, sites = prob[chosen], sites[chosen]
        if occ.integration == "hard":
            prob = (prob >= occ.hard_threshold).to(prob.dtype)
        return prob, sites

    def _spherical_to_cartesian(self, prob: torch.Tensor, sites: torch.Tensor, batch: Batch) -> SparseTensor:
        """Eq. 9 on the fused spherical sites (b, i_theta, i_phi, i_r)."""
        prob, sites = self.fused(prob, sites)
        return spherical_to_cartesian_max(prob, sites, self.spherical_grid, batch.rotation, self.voxel_grid,
                                          batch.batch_size)


class _Omega(OccupancySource):
    """A source with a learned Omega, trained by L_shape on the occupancy labels."""

    def __init__(self, config: OccupancyConfig, voxel_grid: VoxelGrid):
        super().__init__(config, voxel_grid)
        self.network = OccupancyNet(self.omega_shape(), 4, tuple(config.channels), config.up_mode)

    def omega_shape(self) -> tuple[int, int, int]:
        """The sparse spatial shape of the grid Omega runs on."""
        raise NotImplementedError

    def loss(self, logits: SparseTensor | None, batch: Batch) -> torch.Tensor | None:
        targets = batch.occupancy_targets
        if targets is None:
            raise ValueError("Omega is trained with occupancy labels: build the dataset with with_labels=True")
        return self._shape_loss(logits, targets, batch)

    def _shape_loss(self, logits: SparseTensor, targets: OccupancyTargets, batch: Batch) -> torch.Tensor:
        raise NotImplementedError


class SphericalOmega(_Omega):
    """BtcDet (main): Omega on the spherical voxels of the scan; P(O_S) of its region sites, mapped by Eq. 9."""

    def omega_shape(self) -> tuple[int, int, int]:
        return spherical_sparse_shape(self.spherical_grid)

    def forward(self, batch: Batch, voxels: SparseTensor, timer=no_timer) -> OccupancyOutput:
        with timer("omega"):
            x = spherical_input(batch.spherical_coords, batch.spherical_features, self.spherical_grid,
                                batch.batch_size)
            region = RegionSites(batch.regions)
            # Omega's output lies in region.fine already (its last layers are SubM); a tensor of its own lets
            # Omega's rulebooks go.
            logits = keep_sites(self.network(x, region), None)
        prob = torch.sigmoid(logits.features[:, 0])
        with timer("fusion"):
            cartesian = self._spherical_to_cartesian(prob, logits.indices, batch)
        return OccupancyOutput(logits, cartesian)

    def _shape_loss(self, logits: SparseTensor, targets: OccupancyTargets, batch: Batch) -> torch.Tensor:
        return occupancy_focal_loss(logits, targets, self.config.focal_gamma)


class CartesianOmega(_Omega):
    """BtcDet_3: Omega on the detection voxels predicts P(O_S)_perp directly, at the sites whose centres lie in
    R_OC u R_SM."""

    def omega_shape(self) -> tuple[int, int, int]:
        return self.voxel_grid.spatial_shape

    def forward(self, batch: Batch, voxels: SparseTensor, timer=no_timer) -> OccupancyOutput:
        with timer("omega"):
            region = CartesianRegionSites(batch.regions, self.voxel_grid, self.spherical_grid, batch.rotation)
            logits = keep_sites(self.network(voxels, region), None)  # as SphericalOmega's
        with timer("fusion"):
            prob, sites = self.fused(torch.sigmoid(logits.features[:, 0]), logits.indices)
            cartesian = SparseTensor(torch.stack([prob, torch.ones_like(prob)], dim=1), sites,
                                     self.voxel_grid.spatial_shape, batch.batch_size)
        return OccupancyOutput(logits, cartesian)

    def _shape_loss(self, logits: SparseTensor, targets: OccupancyTargets, batch: Batch) -> torch.Tensor:
        # Each Cartesian site takes the target of the spherical voxel holding its centre.
        sph, valid = spherical_index_of_sites(logits.indices, self.voxel_grid, self.spherical_grid, batch.rotation)
        b, r, p, t = sph.unbind(dim=1)
        return focal_loss_at_sites(logits.features[:, 0], valid & targets.region[b, r, p, t],
                                   targets.label[b, r, p, t], targets.weight[b, r, p, t], targets.region.sum(),
                                   self.config.focal_gamma)


class RegionMap(OccupancySource):
    """BtcDet_2: the binary R_OC u R_SM map (probability 1 on every region voxel) in place of P(O_S); no Omega."""

    def forward(self, batch: Batch, voxels: SparseTensor, timer=no_timer) -> OccupancyOutput:
        region = torch.nonzero(batch.regions)  # (b, i_r, i_phi, i_theta)
        sites = torch.stack([region[:, 0], region[:, 3], region[:, 2], region[:, 1]], dim=1)
        prob = torch.ones(len(sites), device=batch.regions.device)
        with timer("fusion"):
            cartesian = self._spherical_to_cartesian(prob, sites, batch)
        return OccupancyOutput(None, cartesian)


class NoOccupancy(OccupancySource):
    """BtcDet_1, the base detector: nothing is fused."""

    fuses = False

    def forward(self, batch: Batch, voxels: SparseTensor, timer=no_timer) -> OccupancyOutput:
        return OccupancyOutput(None, None)


# (model.occupancy.source, model.occupancy.coords) -> source; coords only matter where Omega learns.
SOURCES: dict[tuple[str, str], type[OccupancySource]] = {
    ("learned", "spherical"): SphericalOmega,
    ("learned", "cartesian"): CartesianOmega,
    ("region_map", "spherical"): RegionMap,
    ("region_map", "cartesian"): RegionMap,
    ("none", "spherical"): NoOccupancy,
    ("none", "cartesian"): NoOccupancy,
}


def occupancy_source(config: OccupancyConfig, voxel_grid: VoxelGrid) -> OccupancySource:
    return SOURCES[config.source, config.coords](config, voxel_grid)
