"""Spherical -> Cartesian occupancy (Eq. 9) and its fusion into the detection backbone (Eq. 10)."""

from __future__ import annotations

import math

import torch

from btc_prep.spherical import SphericalGrid

from .boxes import rotate_xy
from .data.voxelize import VoxelGrid
from .sparse import SparseMaxPool3d, SparseTensor, flat_keys
from .sync_count import device_constant


def voxel_centres(indices: torch.Tensor, voxel_grid: VoxelGrid, dtype: torch.dtype) -> torch.Tensor:
    """(x, y, z) metres of the centres of Cartesian sites (N, 4) = (b, z, y, x) on `voxel_grid`."""
    lo = device_constant(voxel_grid.point_range[:3], dtype, indices.device)
    vs = device_constant(voxel_grid.voxel_size, dtype, indices.device)
    return lo + (indices[:, 1:].flip(1).to(dtype) + 0.5) * vs  # (x, y, z); a list index would be a host copy


def spherical_centres(indices: torch.Tensor, grid: SphericalGrid) -> torch.Tensor:
    """Cartesian centres (S, 3) of spherical voxels given sparse indices (b, i_theta, i_phi, i_r)."""
    r0, dr, p0, dp, t0, dt, *_ = grid.params
    idx = indices.to(torch.float64)
    r = r0 + (idx[:, 3] + 0.5) * dr
    phi = p0 + (idx[:, 2] + 0.5) * dp
    theta = t0 + (idx[:, 1] + 0.5) * dt
    return torch.stack([r * torch.cos(theta) * torch.cos(phi), r * torch.cos(theta) * torch.sin(phi),
                        r * torch.sin(theta)], dim=1)


def spherical_to_cartesian_max(prob: torch.Tensor, indices: torch.Tensor, grid: SphericalGrid,
                               rotation: torch.Tensor, voxel_grid: VoxelGrid, batch_size: int) -> SparseTensor:
    """P(O_S)_perp: each spherical voxel's centre, rotated by its sample's augmentation angle, falls in one
    Cartesian voxel; a Cartesian voxel takes the max probability of the spherical voxels in it (Eq. 9).

    Returns 2 channels (probability, 1 = "has a value") at the Cartesian sites (b, z, y, x) that received
    at least one spherical voxel, sorted by site. Gradients flow to the maximal element of each voxel.
    """
    device = prob.device
    centres = spherical_centres(indices, grid)
    x, y = rotate_xy(centres[:, 0], centres[:, 1], rotation.to(torch.float64)[indices[:, 0].long()])
    xyz = torch.stack([x, y, centres[:, 2]], dim=1)
    lo = device_constant(voxel_grid.point_range[:3], torch.float64, device)
    vs = device_constant(voxel_grid.voxel_size, torch.float64, device)
    nx, ny, nz = voxel_grid.shape_xyz
    cell = torch.floor((xyz - lo) / vs).long()
    ok = (cell >= 0).all(dim=1) & (cell[:, 0] < nx) & (cell[:, 1] < ny) & (cell[:, 2] < nz)
    sites = torch.stack([indices[:, 0].long(), cell[:, 2], cell[:, 1], cell[:, 0]], dim=1)
    # Centres outside the grid share a key beyond every voxel's, and one more element always has it: the
    # last unique key is theirs and is dropped, so the one unique is the only data-dependent size.
    outside = torch.iinfo(torch.int64).max
    keys = torch.cat([torch.where(ok, flat_keys(sites, voxel_grid.spatial_shape), outside),
                      torch.full((1,), outside, device=device)])
    unique_keys, inverse = torch.unique(keys, return_inverse=True)
    inverse = inverse[:-1]
    num = len(unique_keys)
    out = prob.new_full((num,), -math.inf).scatter_reduce(0, inverse, prob, reduce="amax", include_self=True)
    first = torch.full((num,), len(keys), dtype=torch.long, device=device)
    first = first.scatter_reduce(0, inverse, torch.arange(len(inverse), device=device), reduce="amin")[:-1]
    out = out[:-1]
    features = torch.stack([out, torch.ones_like(out)], dim=1)
    return SparseTensor(features, sites[first].to(torch.int32), voxel_grid.spatial_shape, batch_size)


def gather_at(sites: torch.Tensor, source: SparseTensor) -> torch.Tensor:
    """Features of `source` at the given sites (N, 4); zeros where source has no such site."""
    out = source.features.new_zeros(sites.shape[0], source.features.shape[1])
    if source.num_sites == 0 or sites.shape[0] == 0:
        return out
    src_keys = flat_keys(source.indices, source.spatial_shape)
    order = torch.argsort(src_keys)
    sorted_keys = src_keys[order]
    query = flat_keys(sites, source.spatial_shape)
    pos = torch.searchsorted(sorted_keys, query).clamp(max=len(sorted_keys) - 1)
    hit = sorted_keys[pos] == query
    return torch.where(hit[:, None], source.features[order[pos]], out)  # a bool-mask write would be a nonzero


def merge_into_input(voxels: SparseTensor, occupancy: SparseTensor, voxel_grid: VoxelGrid) -> SparseTensor:
    """Layer-1 fusion: the union of point voxels and occupancy voxels with features [point features, occ].

    A voxel that holds only occupancy gets its voxel centre as (x, y, z) and 0 intensity, so its point
    channels say where it is without claiming a LiDAR return.
    """
    keys_v = flat_keys(voxels.indices, voxels.spatial_shape)
    keys_o = flat_keys(occupancy.indices, occupancy.spatial_shape)
    only_occ = ~torch.isin(keys_o, keys_v)
    extra = occupancy.indices[only_occ].long()
    centre = voxel_centres(extra, voxel_grid, voxels.features.dtype)
    extra_point = torch.cat([centre, centre.new_zeros(len(extra), voxels.features.shape[1] - 3)], dim=1)
    indices = torch.cat([voxels.indices.long(), extra])
    point_feats = torch.cat([voxels.features, extra_point])
    order = torch.argsort(flat_keys(indices, voxels.spatial_shape))
    indices, point_feats = indices[order], point_feats[order]
    occ = gather_at(indices, occupancy)
    return SparseTensor(torch.cat([point_feats, occ], dim=1), indices.to(torch.int32).contiguous(),
                        voxels.spatial_shape, voxels.batch_size)


def max_pool_occupancy(occupancy: SparseTensor, paddings: list[tuple[int, int, int]]) -> SparseTensor:
    """maxpool^{i-1} of Eq. 10: one kernel-3 stride-2 max-pool per backbone stage passed, each with that
    stage's padding, so the pooled sites lie on the same grid as the stage's strided conv output."""
    x = SparseTensor(occupancy.features, occupancy.indices, occupancy.spatial_shape, occupancy.batch_size)
    for padding in paddings:
        x = SparseMaxPool3d(3, 2, padding)(x)
    return x


def spherical_index_of_sites(indices: torch.Tensor, voxel_grid: VoxelGrid, grid: SphericalGrid,
                             rotation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Spherical voxel (b, i_r, i_phi, i_theta) holding each Cartesian site's centre, taken back to the
    pre-rotation sensor frame the spherical grid lives in; and whether that voxel is inside the grid."""
    r0, dr, p0, dp, t0, dt, n_r, n_phi, n_theta, _ = grid.params
    idx = indices.long()
    centre = voxel_centres(idx, voxel_grid, torch.float64)
    x, y = rotate_xy(centre[:, 0], centre[:, 1], -rotation.to(torch.float64)[idx[:, 0]])
    rho = torch.hypot(x, y)
    ir = torch.floor((torch.hypot(rho, centre[:, 2]) - r0) / dr).long()
    ip = torch.floor((torch.atan2(y, x) - p0) / dp).long()
    it = torch.floor((torch.atan2(centre[:, 2], rho) - t0) / dt).long()
    valid = (ir >= 0) & (ir < n_r) & (ip >= 0) & (ip < n_phi) & (it >= 0) & (it < n_theta)
    out = torch.stack([idx[:, 0], ir.clamp(0, n_r - 1), ip.clamp(0, n_phi - 1), it.clamp(0, n_theta - 1)], dim=1)
    return out, valid


class CartesianRegionSites:
    """R_OC u R_SM seen from Cartesian sites (BtcDet_3's Omega): a site is in the region when its centre lies
    in a spherical region voxel. No half-resolution pruning (coarse is None)."""

    coarse = None

    def __init__(self, regions: torch.Tensor, voxel_grid: VoxelGrid, grid: SphericalGrid, rotation: torch.Tensor):
        self.regions, self.voxel_grid, self.grid, self.rotation = regions, voxel_grid, grid, rotation

    def lookup(self, indices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return spherical_index_of_sites(indices, self.voxel_grid, self.grid, self.rotation)

    def fine(self, indices: torch.Tensor) -> torch.Tensor:
        sph, valid = self.lookup(indices)
        return valid & self.regions[sph[:, 0], sph[:, 1], sph[:, 2], sph[:, 3]]
