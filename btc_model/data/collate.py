"""Batching of FrameSamples into torch tensors with a leading batch index on every sparse coordinate."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from btc_prep.kitti import Calib
from ..occupancy_net import OccupancyTargets
from .dataset import FrameSample


@dataclass
class Batch:
    frame_ids: list[str]
    voxel_coords: torch.Tensor  # (V, 4) int64 (batch, z, y, x)
    voxel_features: torch.Tensor  # (V, 4) float32 mean x, y, z, intensity
    spherical_coords: torch.Tensor  # (S, 4) int64 (batch, i_r, i_phi, i_theta), pre-rotation frame
    spherical_features: torch.Tensor  # (S, 4) float32
    gt_boxes: list[torch.Tensor]  # per sample (M_i, 7) float32, detection frame
    gt_labels: list[torch.Tensor]  # per sample (M_i,) int64, 1-based class index
    rotation: torch.Tensor  # (B,) float32 radians
    regions: torch.Tensor  # (B, n_r, n_phi, n_theta) bool R_OC u R_SM
    occupancy_label: torch.Tensor | None  # (B, n_r, n_phi, n_theta) float 0/1 O_S-bar; None without labels
    occupancy_weight: torch.Tensor | None  # (B, n_r, n_phi, n_theta) float w_v, 0 outside the region
    calibs: list[Calib | None]  # None for datasets without a camera calib (Waymo)
    points: list[torch.Tensor]  # per sample (N_i, 4) raw points, detection frame

    @property
    def batch_size(self) -> int:
        return len(self.frame_ids)

    @property
    def occupancy_targets(self) -> OccupancyTargets | None:
        """L_shape's dense targets; None without labels. The labels' region is the frame's R_OC u R_SM
        (`regions`)."""
        if self.occupancy_label is None or self.occupancy_weight is None:
            return None
        return OccupancyTargets(self.regions, self.occupancy_label, self.occupancy_weight)

    def to(self, device: torch.device | str) -> Batch:
        return self._map(lambda t: t.to(device, non_blocking=True))

    def pin_memory(self) -> Batch:
        """Page-locked copies of the tensors. A DataLoader with pin_memory=True calls this (a type it does not
        know is returned unpinned otherwise), so that `to` a CUDA device copies asynchronously."""
        return self._map(torch.Tensor.pin_memory)

    def _map(self, move) -> Batch:
        maybe = lambda t: None if t is None else move(t)
        return Batch(self.frame_ids, move(self.voxel_coords), move(self.voxel_features),
                     move(self.spherical_coords), move(self.spherical_features),
                     [move(b) for b in self.gt_boxes], [move(l) for l in self.gt_labels], move(self.rotation),
                     move(self.regions), maybe(self.occupancy_label), maybe(self.occupancy_weight), self.calibs,
                     [move(p) for p in self.points])


def _with_batch_index(arrays: list[np.ndarray]) -> torch.Tensor:
    parts = [np.column_stack([np.full(len(a), b, np.int64), a.astype(np.int64)]) for b, a in enumerate(arrays)]
    return torch.from_numpy(np.concatenate(parts) if parts else np.zeros((0, 4), np.int64))


def _label_and_weight(samples: list[FrameSample]) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """Dense O_S-bar and w_v; their region mask is each sample's `regions` (dataset.py), batched once."""
    if any(s.occupancy is None for s in samples):
        return None, None
    dense = [s.occupancy.dense() for s in samples]
    return (torch.from_numpy(np.stack([d[1] for d in dense]).astype(np.float32)),
            torch.from_numpy(np.stack([d[2] for d in dense])))


def collate(samples: list[FrameSample]) -> Batch:
    label, weight = _label_and_weight(samples)
    return Batch(
        frame_ids=[s.frame_id for s in samples],
        voxel_coords=_with_batch_index([s.voxels.coords for s in samples]),
        voxel_features=torch.from_numpy(np.concatenate([s.voxels.features for s in samples])),
        spherical_coords=_with_batch_index([s.spherical.coords for s in samples]),
        spherical_features=torch.from_numpy(np.concatenate([s.spherical.features for s in samples])),
        gt_boxes=[torch.from_numpy(s.boxes) for s in samples],
        gt_labels=[torch.from_numpy(s.labels) for s in samples],
        rotation=torch.tensor([s.rotation for s in samples], dtype=torch.float32),
        regions=torch.from_numpy(np.stack([s.regions.mask for s in samples])),
        occupancy_label=label,
        occupancy_weight=weight,
        calibs=[s.calib for s in samples],
        points=[torch.from_numpy(s.points) for s in samples],
    )
