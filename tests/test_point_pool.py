"""Point branches of the ROI head: ball query against brute force, grid centres, frame rotation, the module."""

from __future__ import annotations

import math

import pytest
import torch

from btc_model import point_pool
from btc_model.point_pool import PointBranch, PointSet, ball_query, grid_centres
from btc_model.roi_pool import GRID_SHIFTS, local_grid_points
from btc_model.sync_count import SyncCounter, gpu_paths

pytestmark = pytest.mark.usefixtures("torch_one_thread")


def brute_ball_query(points, point_batch, centres, centre_batch, radius, k):
    """The pointnet2 rule, one centre at a time: first k in-ball points in index order, rest = the first."""
    idx = torch.zeros(*centres.shape[:2], k, dtype=torch.long)
    found = torch.zeros(centres.shape[:2], dtype=torch.long)
    for r in range(centres.shape[0]):
        for s in range(centres.shape[1]):
            hits = [p for p in range(len(points)) if point_batch[p] == centre_batch[r]
                    and float(((points[p] - centres[r, s]) ** 2).sum()) < radius * radius]
            found[r, s] = min(len(hits), k)
            if hits:
                chosen = hits[:k] + [hits[0]] * (k - len(hits[:k]))
                idx[r, s] = torch.tensor(chosen)
    return idx, found


RADII, NSAMPLES = (0.3, 0.6, 1.2), (4, 8, 20)


def two_sample_query(seed: int) -> tuple:
    """ball_query's arguments for two samples' random points and three RoIs (the samples interleaved; the last
    RoI has no point near)."""
    g = torch.Generator().manual_seed(seed)
    points = torch.rand(300, 3, generator=g, dtype=torch.float64) * torch.tensor([6.0, 4.0, 2.0], dtype=torch.float64)
    point_batch = (torch.rand(300, generator=g) < 0.4).long()
    rois = torch.tensor([[2.0, 2.0, 1.0, 2.0, 1.0, 1.0, 0.4], [4.0, 1.0, 1.0, 1.5, 1.0, 0.8, -1.0],
                         [30.0, 30.0, 1.0, 1.0, 1.0, 1.0, 0.0]], dtype=torch.float64)
    roi_batch = torch.tensor([0, 1, 0])
    centres = grid_centres(rois, 0.25)
    spread = (centres - rois[:, None, :3]).norm(dim=-1).amax(1)
    return points, point_batch, centres, roi_batch, rois[:, :3], spread + max(RADII), RADII, NSAMPLES


@pytest.mark.parametrize("kernel", [True, False], ids=["cpu-kernel", "torch-ops"])
@pytest.mark.parametrize("seed", [0, 1])
def test_ball_query_matches_brute_force(monkeypatch, seed, kernel):
    """Both paths (the CPU kernel and the torch ops other devices run) against brute force."""
    monkeypatch.setattr(point_pool, "uses_numba_kernels", lambda tensor: kernel)
    query = two_sample_query(seed)
    points, point_batch, centres, roi_batch = query[:4]
    got = ball_query(*query)
    for (idx, found), radius, k in zip(got, RADII, NSAMPLES):
        ref_idx, ref_found = brute_ball_query(points, point_batch, centres, roi_batch, radius, k)
        assert torch.equal(found, ref_found)
        assert torch.equal(idx, ref_idx)
    assert int(got[2][1][:2].min()) > 0 and int(got[2][1][2].max()) == 0  # balls hit; far RoI's are empty
    assert int((got[2][1] == 20).sum()) > 0  # some 1.2 m balls are full: the k cap is exercised


def test_ball_query_on_the_gpu_ops_waits_once():
    """On the ops a GPU runs, the whole batch's query waits for the host once: the candidate count and width."""
    query, rois = two_sample_query(0), torch.rand(2, 7)  # made outside the counter: device tensors to it
    with gpu_paths(), SyncCounter() as counter:
        ball_query(*query)
        grid_centres(rois, 0.25)
    assert counter.total == 1, dict(counter.sites)


def test_ball_query_paths_agree_in_float32(monkeypatch):
    """float32 at KITTI scale (tens of metres), a ball radius that straddles many points: the kernel's squared
    distances are the torch path's, so the two choose the same points; two samples, one without points."""
    g = torch.Generator().manual_seed(4)
    points = torch.rand(3000, 3, generator=g) * torch.tensor([8.0, 6.0, 2.0]) + torch.tensor([30.0, -12.0, -1.5])
    point_batch = (torch.rand(3000, generator=g) < 0.5).long()
    rois = torch.tensor([[33.0, -9.0, -0.5, 3.9, 1.6, 1.5, 0.4], [35.0, -8.0, -0.7, 4.2, 1.7, 1.4, -2.0],
                         [34.0, -10.0, -0.5, 3.9, 1.6, 1.5, 1.0]])
    roi_batch = torch.tensor([0, 1, 2])
    centres = grid_centres(rois, 0.25)
    radii, ks = (0.4, 0.8, 2.4), (16, 16, 64)
    reach = (centres - rois[:, None, :3]).norm(dim=-1).amax(1) + max(radii)
    got = {}
    for kernel in (True, False):
        monkeypatch.setattr(point_pool, "uses_numba_kernels", lambda tensor: kernel)
        got[kernel] = ball_query(points, point_batch, centres, roi_batch, rois[:, :3], reach, radii, ks)
    for (idx, found), (ref_idx, ref_found) in zip(got[True], got[False]):
        assert torch.equal(found, ref_found) and torch.equal(idx, ref_idx)
    assert int((got[True][2][1] == 64).sum()) > 0 and int(got[True][0][1][2].max()) == 0

def test_grid_centres_are_the_local_grid_means():
    rois = torch.tensor([[10.0, 5.0, -1.0, 4.0, 2.0, 1.5, 0.6]], dtype=torch.float64)
    centres = grid_centres(rois, 0.25)
    cells = local_grid_points(rois, (12, 4, 2), 0.25, 1.05)
    torch.testing.assert_close(centres, cells.reshape(1, 27, -1, 3).mean(2))
    # Hand-worked: shift (+1, 0, 0) moves 0.25 * l = 1 m along the heading 0.6 rad.
    torch.testing.assert_close(centres[0, GRID_SHIFTS.index((1, 0, 0))],
                               torch.tensor([10.0 + math.cos(0.6), 5.0 + math.sin(0.6), -1.0], dtype=torch.float64))


def test_point_branch_sees_points_in_the_roi_frame():
    """Rotating the scene and the RoI together about the origin leaves the branch output unchanged (its inputs
    are offsets in the RoI frame); moving the points away changes it; an empty point set runs."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(3)
    pts = torch.cat([torch.rand(400, 3, generator=g) * torch.tensor([4.0, 2.0, 1.5]) + torch.tensor([3.0, 1.0, -1.5]),
                     torch.rand(400, 1, generator=g)], 1)
    rois = torch.tensor([[5.0, 2.0, -0.8, 3.9, 1.6, 1.5, 0.3]])
    branch = PointBranch((0.4, 0.8), (8, 16)).eval()
    out = branch(PointSet.from_samples([pts]), rois, torch.tensor([0]), grid_centres(rois, 0.25))
    assert out.shape == (1, 27, 32)
    a = 0.9
    rot = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    pts_r = torch.cat([pts[:, :3] @ rot.T, pts[:, 3:]], 1)
    rois_r = rois.clone()
    rois_r[:, :3] = rois[:, :3] @ rot.T
    rois_r[:, 6] += a
    out_r = branch(PointSet.from_samples([pts_r]), rois_r, torch.tensor([0]), grid_centres(rois_r, 0.25))
    torch.testing.assert_close(out_r, out, atol=1e-5, rtol=1e-5)
    far = pts.clone()
    far[:, 0] += 50.0
    out_far = branch(PointSet.from_samples([far]), rois, torch.tensor([0]), grid_centres(rois, 0.25))
    assert not torch.allclose(out_far, out)
    empty = branch(PointSet.from_samples([pts[:0]]), rois, torch.tensor([0]), grid_centres(rois, 0.25))
    torch.testing.assert_close(empty, out_far)  # no point near, or no point at all: the same all-empty balls
