"""The released ROI head's point branches (reference notes sec. 4.3,
../shared/reference/original_implementation_notes.md), an option of the refinement: at the centre of each of a
proposal's 27 shifted local grids, ball-query the nearby points, express them in the proposal's frame, run a
shared MLP and max-pool.

- raw points: radii 0.4, 0.8, 1.2, 2.4 m with 16, 16, 32, 64 samples; input (dx, dy, dz, intensity); 4 x 16
  channels.
- occupancy points (the centres of the fused P(O_S)_perp voxels with their probability): radii 0.8, 1.2, 2.4 m
  with 16, 16, 32 samples; input (dx, dy, dz, P); 3 x 16 channels.

Ball query as pointnet2's: the first `nsample` points within the radius in point order, the free slots
repeating the first; a ball with no point gives all-zero inputs. The points are first cut to the ones within
reach of each proposal (its grid centres plus the largest radius), so the distance work follows the points
near proposals, not (queries x points). Then, on CPU, a numba kernel scans each centre's candidates in
point order and stops when every radius is full; elsewhere torch ops rank the in-ball candidates. Both use
the same float32 squared distances, so they choose the same points.
"""

from __future__ import annotations

import itertools

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from btc_prep.jit import njit

from .boxes import rotate_xy, unrotate_xy
from .roi_pool import grid_shifts, uses_numba_kernels

# Candidate (proposal, point) distances computed at once: bounds the (R, 27, M) temporaries.
_DISTANCES_PER_CHUNK = 1 << 23


@dataclass(frozen=True)
class PointSet:
    """Points of a batch, sample by sample: xyz (P, 3), one feature (P,), sample index (P,)."""

    xyz: Tensor
    feature: Tensor
    batch: Tensor

    @classmethod
    def from_samples(cls, samples: Sequence[Tensor], feature_column: int = 3) -> PointSet:
        """From per-sample (N_i, >= 4) tensors whose columns 0-2 are x, y, z."""
        dev = samples[0].device if samples else torch.device("cpu")
        xyz = torch.cat([s[:, :3] for s in samples]) if samples else torch.zeros(0, 3, device=dev)
        feature = torch.cat([s[:, feature_column] for s in samples]) if samples else torch.zeros(0, device=dev)
        batch = torch.cat([torch.full((len(s),), b, dtype=torch.long, device=dev) for b, s in enumerate(samples)]
                          ) if samples else torch.zeros(0, dtype=torch.long, device=dev)
        return cls(xyz, feature, batch)


def grid_centres(rois: Tensor, shift_lambda: float) -> Tensor:
    """Centres of the 27 shifted local grids of each RoI (N, 7) -> (N, 27, 3), in GRID_SHIFTS order."""
    shifts = grid_shifts(rois.dtype, rois.device) * shift_lambda
    local = shifts[None] * rois[:, None, 3:6]
    x, y = rotate_xy(local[..., 0], local[..., 1], rois[:, 6:7])
    return torch.stack([x, y, local[..., 2]], dim=-1) + rois[:, None, :3]


def ball_query(points: Tensor, point_batch: Tensor, centres: Tensor, centre_batch: Tensor, reach_from: Tensor,
               reach: Tensor, radii: Sequence[float], nsamples: Sequence[int]) -> list[tuple[Tensor, Tensor]]:
    """For each radius: (indices (R, S, K) into `points`, found (R, S) = points in the ball, at most K).

    centres (R, S, 3) are grouped: group r's S centres all lie within reach[r] - max(radii) of reach_from[r]
    (R, 3), which bounds the candidate points. Slots beyond `found` repeat the first hit; an empty ball's
    slots hold 0.
    """
    num_groups, per_group = centres.shape[:2]
    dev = centres.device
    results = [(torch.zeros(num_groups, per_group, k, dtype=torch.long, device=dev),
                torch.zeros(num_groups, per_group, dtype=torch.long, device=dev)) for k in nsamples]
    if num_groups == 0 or points.shape[0] == 0:
        return results
    # Candidates: the points of the group's sample within its reach, in one (group, point) mask for the whole
    # batch, whose size is then read once instead of once per sample.
    step = max(1, _DISTANCES_PER_CHUNK // points.shape[0])
    mask = torch.cat([(torch.cdist(reach_from[lo:lo + step].double(), points.double(),
                                   compute_mode="donot_use_mm_for_euclid_dist") <= reach[lo:lo + step, None].double())
                      & (centre_batch[lo:lo + step, None] == point_batch[None])
                      for lo in range(0, num_groups, step)])
    if uses_numba_kernels(points):  # on the host nonzero waits for nothing, and beats nonzero_static there
        group, cand = torch.nonzero(mask, as_tuple=True)  # row-major: point order within each group
        offsets = torch.cat([group.new_zeros(1), torch.cumsum(torch.bincount(group, minlength=num_groups), 0)])
        kmax = max(nsamples)
        idx = torch.empty(len(nsamples), num_groups, per_group, kmax, dtype=torch.long)
        found = torch.empty(len(nsamples), num_groups, per_group, dtype=torch.long)
        radii2 = torch.tensor([r * r for r in radii], dtype=points.dtype)
        _ball_query_kernel(points.contiguous().numpy(), cand.numpy(), offsets.numpy(), centres.contiguous().numpy(),
                           radii2.numpy(), torch.tensor(nsamples).numpy(), idx.numpy(), found.numpy())
        return [(idx[r, :, :, :k], found[r]) for r, k in enumerate(nsamples)]
    counts = mask.sum(dim=1)
    total, width = torch.stack([counts.sum(), counts.max()]).tolist()
    if width == 0:
        return results
    group, cand = torch.nonzero_static(mask, size=total).unbind(1)
    table = torch.full((num_groups, width), -1, dtype=torch.long, device=dev)
    table[group, torch.arange(total, device=dev) - (torch.cumsum(counts, 0) - counts)[group]] = cand
    step = max(1, _DISTANCES_PER_CHUNK // max(1, per_group * width))
    for lo in range(0, num_groups, step):
        hi = min(num_groups, lo + step)
        rows = table[lo:hi]
        valid = rows >= 0
        cand_xyz = points[rows.clamp(min=0)]  # (G, M, 3)
        dist2 = (centres[lo:hi, :, None, :] - cand_xyz[:, None, :, :]).pow(2).sum(-1)  # (G, S, M)
        for (idx, found), radius, k in zip(results, radii, nsamples):
            # rank[..., m] counts the in-ball candidates up to m, so hit j is where it first reaches j + 1: a
            # search instead of a nonzero, whose size the host would wait for.
            rank = torch.cumsum((dist2 < radius * radius) & valid[:, None, :], dim=-1)
            hit = torch.searchsorted(rank, torch.arange(1, k + 1, device=dev).repeat(hi - lo, per_group, 1))
            got = hit < width
            chosen = torch.gather(rows[:, None, :].expand(-1, per_group, -1), 2, hit.clamp(max=width - 1))
            first = torch.where(got[..., :1], chosen[..., :1], 0)
            idx[lo:hi] = torch.where(got, chosen, first)
            found[lo:hi] = rank[..., -1].clamp(max=k)
    return results


@njit(nogil=True)
def _ball_query_kernel(points, cand, offsets, centres, radii2, nsamples, idx, found):
    """pointnet2's scan per centre: group g's candidates cand[offsets[g]:offsets[g + 1]] in point order, each
    radius r taking the first nsamples[r] with squared distance < radii2[r] into idx[r, g, s], until every
    radius is full; then the free slots repeat the first hit (0 for an empty ball), found[r, g, s] = hits.
    The squared distance is summed x, y, z in the points' dtype, as the torch path does."""
    num_radii = radii2.shape[0]
    count = np.zeros(num_radii, np.int64)
    for g in range(centres.shape[0]):
        for s in range(centres.shape[1]):
            count[:] = 0
            full = 0
            for t in range(offsets[g], offsets[g + 1]):
                p = cand[t]
                dx = centres[g, s, 0] - points[p, 0]
                dy = centres[g, s, 1] - points[p, 1]
                dz = centres[g, s, 2] - points[p, 2]
                d2 = dx * dx + dy * dy + dz * dz
                for r in range(num_radii):
                    if count[r] < nsamples[r] and d2 < radii2[r]:
                        idx[r, g, s, count[r]] = p
                        count[r] += 1
                        if count[r] == nsamples[r]:
                            full += 1
                if full == num_radii:
                    break
            for r in range(num_radii):
                first = idx[r, g, s, 0] if count[r] else 0
                for j in range(count[r], nsamples[r]):
                    idx[r, g, s, j] = first
                found[r, g, s] = count[r]


def _mlp(widths: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for cin, cout in itertools.pairwise(widths):
        layers += [nn.Linear(cin, cout, bias=False), nn.BatchNorm1d(cout, eps=1e-3, momentum=0.01), nn.ReLU()]
    return nn.Sequential(*layers)


class PointBranch(nn.Module):
    """Multi-radius grouping around the grid centres + shared MLP + max-pool: (R, 27, len(radii) * mlp[-1])."""

    def __init__(self, radii: Sequence[float], nsamples: Sequence[int], mlp: Sequence[int] = (16, 16)):
        super().__init__()
        if len(radii) != len(nsamples) or not radii:
            raise ValueError(f"need one nsample per radius, got radii {list(radii)} and nsamples {list(nsamples)}")
        self.radii = tuple(float(r) for r in radii)
        self.nsamples = tuple(int(k) for k in nsamples)
        self.mlps = nn.ModuleList([_mlp((4, *mlp)) for _ in self.radii])
        self.out_channels = len(self.radii) * mlp[-1]

    def forward(self, points: PointSet, rois: Tensor, roi_batch: Tensor, centres: Tensor) -> Tensor:
        n, per_roi = centres.shape[:2]
        # Every centre lies within the grid-centre spread of the RoI centre; add the largest ball.
        spread = (centres - rois[:, None, :3]).norm(dim=-1).amax(dim=1) if n else rois.new_zeros(0)
        groups = ball_query(points.xyz, points.batch, centres, roi_batch, rois[:, :3], spread + max(self.radii),
                            self.radii, self.nsamples)
        yaw = rois[:, 6, None, None]
        outs = []
        for (idx, found), mlp in zip(groups, self.mlps):
            if points.xyz.shape[0] == 0:
                grouped = centres.new_zeros(n, per_roi, idx.shape[2], 4)
            else:
                rel = points.xyz[idx] - centres[:, :, None, :]  # (R, 27, K, 3)
                # Into the RoI's frame (released POINT_ROT): rotate by -yaw.
                x, y = unrotate_xy(rel[..., 0], rel[..., 1], yaw)
                grouped = torch.stack([x, y, rel[..., 2], points.feature[idx]], dim=-1)
                grouped = grouped * (found > 0)[..., None, None].to(grouped.dtype)
            k = grouped.shape[2]
            feats = mlp(grouped.reshape(-1, 4)).view(n, per_roi, k, -1)
            outs.append(feats.amax(dim=2))
        return torch.cat(outs, dim=-1)
