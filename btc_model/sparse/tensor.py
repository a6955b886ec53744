"""SparseTensor: active sites of a batched 3-D grid and their features."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch

from ..grid import Shape3


@dataclass(eq=False)
class SparseTensor:
    """Features at the active sites of a (batch, z, y, x) grid.

    features: (N, C) float; indices: (N, 4) int32 = (batch, z, y, x); spatial_shape: (Z, Y, X).
    indice_dict maps an indice_key to the Rulebook built for it. Every tensor derived from another in one
    forward pass carries the same dict object, so a later layer with the same key reuses the index structure
    (and, for SparseConv3d, the exact output index set and order) instead of rebuilding it.
    """

    features: torch.Tensor
    indices: torch.Tensor
    spatial_shape: Shape3
    batch_size: int
    indice_dict: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.spatial_shape = tuple(int(s) for s in self.spatial_shape)
        if len(self.spatial_shape) != 3:
            raise ValueError(f"spatial_shape must be (Z, Y, X), got {self.spatial_shape}")
        if self.features.dim() != 2:
            raise ValueError(f"features must be (N, C), got shape {tuple(self.features.shape)}")
        if self.indices.dim() != 2 or self.indices.shape[1] != 4:
            raise ValueError(f"indices must be (N, 4) = (batch, z, y, x), got shape {tuple(self.indices.shape)}")
        if self.features.shape[0] != self.indices.shape[0]:
            raise ValueError(f"{self.features.shape[0]} feature rows but {self.indices.shape[0]} index rows")
        if self.indices.dtype.is_floating_point or self.indices.dtype == torch.bool:
            raise ValueError(f"indices must be an integer tensor, got {self.indices.dtype}")
        if self.features.device != self.indices.device:
            raise ValueError(f"features on {self.features.device} but indices on {self.indices.device}")

    @classmethod
    def from_voxels(
        cls,
        features: torch.Tensor,
        coords: torch.Tensor,
        spatial_shape: Shape3,
        batch_size: int | None = None,
    ) -> SparseTensor:
        """Checked construction from voxel features (N, C) and coords (N, 4) = (batch, z, y, x).

        Coordinates must lie inside the grid and be unique; the row order is kept as given.
        batch_size defaults to max(batch) + 1.
        """
        coords = torch.as_tensor(coords)
        if coords.dim() != 2 or coords.shape[1] != 4:
            raise ValueError(f"coords must be (N, 4) = (batch, z, y, x), got shape {tuple(coords.shape)}")
        coords = coords.to(device=features.device, dtype=torch.int32).contiguous()
        n = coords.shape[0]
        if batch_size is None:
            batch_size = int(coords[:, 0].max()) + 1 if n else 1
        if n:
            lo = coords.min(dim=0).values.tolist()
            hi = coords.max(dim=0).values.tolist()
            limits = (batch_size, *spatial_shape)
            for axis, name in enumerate(("batch", "z", "y", "x")):
                if lo[axis] < 0 or hi[axis] >= limits[axis]:
                    raise ValueError(f"{name} coordinates span [{lo[axis]}, {hi[axis]}], outside [0, {limits[axis]})")
            keys = flat_keys(coords, spatial_shape)
            if torch.unique(keys).numel() != n:
                raise ValueError("duplicate voxel coordinates: each (batch, z, y, x) may appear once")
        return cls(features, coords, tuple(spatial_shape), int(batch_size))

    def replace_feature(self, features: torch.Tensor) -> SparseTensor:
        """Same sites (and shared indice_dict), new features (N, C')."""
        return SparseTensor(features, self.indices, self.spatial_shape, self.batch_size, self.indice_dict)

    def dense(self) -> torch.Tensor:
        """Channels-first dense grid (B, C, Z, Y, X), zeros at inactive sites; differentiable."""
        z, y, x = self.spatial_shape
        channels = self.features.shape[1]
        out = self.features.new_zeros(self.batch_size, channels, z * y * x)
        idx = self.indices.long()
        flat = (idx[:, 1] * y + idx[:, 2]) * x + idx[:, 3]
        # Indices separated by a slice put the indexed dims first, so the target view is (N, C):
        # each site's channel column is written in place, no permute of the big grid afterwards.
        out[idx[:, 0], :, flat] = self.features
        return out.view(self.batch_size, channels, z, y, x)

    @property
    def num_sites(self) -> int:
        return self.indices.shape[0]


def flat_keys(indices: torch.Tensor, spatial_shape: Shape3, pad: Shape3 = (0, 0, 0)) -> torch.Tensor:
    """int64 key of each site in the grid padded by `pad` on every side; keys order sites as (b, z, y, x)."""
    zp, yp, xp = (s + 2 * p for s, p in zip(spatial_shape, pad))
    idx = indices.long()
    return ((idx[:, 0] * zp + idx[:, 1] + pad[0]) * yp + idx[:, 2] + pad[1]) * xp + idx[:, 3] + pad[2]


def decode_keys(keys: torch.Tensor, spatial_shape: Shape3) -> torch.Tensor:
    """The (K, 4) int32 (b, z, y, x) indices of flat_keys' keys (unpadded grid)."""
    z, y, x = spatial_shape
    xs = keys % x
    rest = keys // x
    ys = rest % y
    rest = rest // y
    zs = rest % z
    return torch.stack([rest // z, zs, ys, xs], dim=1).to(torch.int32)


def cat_features(*tensors: SparseTensor) -> SparseTensor:
    """Concatenate the channels of tensors that share one index set (same sites in the same order)."""
    if not tensors:
        raise ValueError("cat_features needs at least one tensor")
    first = tensors[0]
    for t in tensors[1:]:
        if t.indices is not first.indices and not (
            t.indices.shape == first.indices.shape and torch.equal(t.indices, first.indices)
        ):
            raise ValueError("cat_features: tensors have different index sets; build them with a shared indice_key")
        if t.spatial_shape != first.spatial_shape:
            raise ValueError(f"cat_features: spatial shapes differ: {first.spatial_shape} vs {t.spatial_shape}")
    return first.replace_feature(torch.cat([t.features for t in tensors], dim=1))
