"""Omega, the spherical -> Cartesian max transform and backbone fusion, against brute force and dense ops."""

from __future__ import annotations

import contextlib
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from btc_model.backbone import SparseBackbone
from btc_model.data.voxelize import VoxelGrid
from btc_model.fusion import gather_at, max_pool_occupancy, merge_into_input, spherical_to_cartesian_max
from btc_model.occupancy_net import (OccupancyNet, OccupancyTargets, RegionSites, keep_sites, occupancy_focal_loss,
                                     spherical_input, spherical_sparse_shape)
from btc_model.sparse import SparseTensor
from btc_model.sync_count import SyncCounter
from btc_prep.spherical import SphericalGrid

SMALL = SphericalGrid(voxel_size=(0.5, 2.0, 2.0), r_range=(2.0, 20.0), phi_range=(-20.0, 20.0),
                      theta_range=(-10.0, 4.0), name="small")
CART = VoxelGrid((0.0, -8.0, -3.0, 20.0, 8.0, 1.0), (0.5, 0.5, 0.25))


def _random_sites(rng, shape, n, batch):
    flat = rng.choice(np.prod(shape) * batch, size=n, replace=False)
    b, rest = np.divmod(flat, np.prod(shape))
    z, rest = np.divmod(rest, shape[1] * shape[2])
    y, x = np.divmod(rest, shape[2])
    return torch.from_numpy(np.stack([b, z, y, x], 1).astype(np.int32))


def test_spherical_to_cartesian_max_against_brute_force():
    rng = np.random.default_rng(0)
    n_r, n_phi, n_theta = SMALL.shape
    idx = _random_sites(rng, (n_theta, n_phi, n_r), 600, 2)
    prob = torch.from_numpy(rng.uniform(size=600))
    rotation = torch.tensor([0.0, 0.4])
    out = spherical_to_cartesian_max(prob, idx, SMALL, rotation, CART, 2)
    r0, dr, p0, dp, t0, dt, *_ = SMALL.params
    ref: dict[tuple, float] = {}
    for (b, it, ip, ir), p in zip(idx.tolist(), prob.tolist()):
        r, phi, th = r0 + (ir + 0.5) * dr, p0 + (ip + 0.5) * dp, t0 + (it + 0.5) * dt
        x, y, z = r * math.cos(th) * math.cos(phi), r * math.cos(th) * math.sin(phi), r * math.sin(th)
        a = float(rotation[b])
        x, y = math.cos(a) * x - math.sin(a) * y, math.sin(a) * x + math.cos(a) * y
        cx, cy, cz = math.floor(x / 0.5), math.floor((y + 8) / 0.5), math.floor((z + 3) / 0.25)
        if 0 <= cx < 40 and 0 <= cy < 32 and 0 <= cz < 16:
            key = (b, cz, cy, cx)
            ref[key] = max(ref.get(key, -1.0), p)
    got = {tuple(i): f for i, f in zip(out.indices.tolist(), out.features[:, 0].tolist())}
    assert got == pytest.approx(ref)
    assert (out.features[:, 1] == 1).all()


def test_gather_and_merge():
    rng = np.random.default_rng(1)
    shape = CART.spatial_shape
    vox_idx = _random_sites(rng, shape, 300, 1)
    occ_idx = torch.cat([vox_idx[:100], _random_sites(rng, shape, 300, 1)[:150]])
    occ_idx = torch.unique(occ_idx, dim=0)
    vox = SparseTensor(torch.rand(300, 4), vox_idx, shape, 1)
    occ = SparseTensor(torch.stack([torch.rand(len(occ_idx)), torch.ones(len(occ_idx))], 1), occ_idx, shape, 1)
    dense_occ = occ.dense()[0]
    g = gather_at(vox.indices, occ)
    i = vox.indices.long()
    np.testing.assert_allclose(g.numpy(), dense_occ[:, i[:, 1], i[:, 2], i[:, 3]].T.numpy())
    merged = merge_into_input(vox, occ, CART)
    keys = {tuple(r) for r in vox_idx.tolist()} | {tuple(r) for r in occ_idx.tolist()}
    assert merged.num_sites == len(keys) and merged.features.shape[1] == 6
    dense_vox = vox.dense()[0]
    for row, f in zip(merged.indices.tolist()[:200], merged.features):
        b, z, y, x = row
        if tuple(row) in {tuple(r) for r in vox_idx.tolist()}:
            np.testing.assert_allclose(f[:4].numpy(), dense_vox[:, z, y, x].numpy())
        else:
            np.testing.assert_allclose(f[:3].numpy(), [(x + 0.5) * 0.5, -8 + (y + 0.5) * 0.5, -3 + (z + 0.5) * 0.25])
        np.testing.assert_allclose(f[4:].numpy(), dense_occ[:, z, y, x].numpy())


def test_max_pool_occupancy_matches_dense():
    rng = np.random.default_rng(2)
    shape = CART.spatial_shape
    idx = _random_sites(rng, shape, 400, 2)
    occ = SparseTensor(torch.stack([torch.rand(400), torch.ones(400)], 1), idx, shape, 2)
    pooled = max_pool_occupancy(occ, [(1, 1, 1), (0, 1, 1)])
    dense = F.max_pool3d(F.max_pool3d(occ.dense(), 3, 2, (1, 1, 1)), 3, 2, (0, 1, 1))
    i = pooled.indices.long()
    np.testing.assert_allclose(pooled.features.numpy(), dense[i[:, 0], :, i[:, 1], i[:, 2], i[:, 3]].numpy())
    # every dense site with a value is a pooled site
    assert pooled.num_sites == int((dense[:, 1] > 0).sum())


def _spherical_batch(rng, n=300, batch=2):
    n_r, n_phi, n_theta = SMALL.shape
    flat = rng.choice(n_r * n_phi * n_theta * batch, size=n, replace=False)
    b, rest = np.divmod(flat, n_r * n_phi * n_theta)
    r, rest = np.divmod(rest, n_phi * n_theta)
    p, t = np.divmod(rest, n_theta)
    coords = torch.from_numpy(np.stack([b, r, p, t], 1))
    return spherical_input(coords, torch.randn(n, 4), SMALL, batch)


def test_occupancy_net_predicts_at_new_sites_and_backpropagates():
    torch.manual_seed(0)
    x = _spherical_batch(np.random.default_rng(3))
    for mode in ("transpose", "inverse"):
        net = OccupancyNet(spherical_sparse_shape(SMALL), channels=(4, 8, 8, 8, 8), up_mode=mode)
        out = net(x)
        assert out.spatial_shape == x.spatial_shape and out.features.shape[1] == 1
        inp = {tuple(r) for r in x.indices.tolist()}
        sites = {tuple(r) for r in out.indices.tolist()}
        assert inp <= sites and len(sites) > len(inp)  # dilation: empty voxels get predictions
        out.features.sum().backward()
        assert all(p.grad is not None for p in net.parameters())
        # With the region given, the output has exactly the unpruned output's sites inside the region
        n_r, n_phi, n_theta = SMALL.shape
        region = torch.from_numpy(np.random.default_rng(5).uniform(size=(2, n_r, n_phi, n_theta)) < 0.5)
        pruned = net(x, RegionSites(region))
        i = out.indices.long()
        expected = {tuple(r) for r, keep in zip(out.indices.tolist(), region[i[:, 0], i[:, 3], i[:, 2], i[:, 1]])
                    if keep}
        # (half-resolution pruning only drops sites whose up-sampled footprint misses the region)
        assert {tuple(r) for r in pruned.indices.tolist()} == expected and len(expected) < len(out.indices)


def test_keep_sites_keeps_the_passing_sites_in_order_with_one_wait():
    x = _spherical_batch(np.random.default_rng(4))
    passing = torch.from_numpy(np.random.default_rng(6).uniform(size=len(x.indices)) < 0.5)
    with SyncCounter() as counter:
        kept = keep_sites(x, lambda indices: passing)
    assert counter.total == 1, dict(counter.sites)  # the number kept, for features and indices both
    assert torch.equal(kept.indices, x.indices[passing]) and torch.equal(kept.features, x.features[passing])
    assert 0 < len(kept.indices) < len(x.indices)


def test_focal_loss_hand_computed():
    n_r, n_phi, n_theta = SMALL.shape
    region = torch.zeros(1, n_r, n_phi, n_theta, dtype=torch.bool)
    label = torch.zeros(1, n_r, n_phi, n_theta)
    weight = torch.zeros(1, n_r, n_phi, n_theta)
    region[0, 1, 2, 3] = region[0, 4, 5, 6] = region[0, 7, 8, 2] = True  # third voxel: no site
    label[0, 1, 2, 3] = 1
    weight[0, 1, 2, 3], weight[0, 4, 5, 6], weight[0, 7, 8, 2] = 0.2, 1.0, 1.0
    sites = torch.tensor([[0, 3, 2, 1], [0, 6, 5, 4], [0, 0, 0, 0]], dtype=torch.int32)  # (b, theta, phi, r)
    logits = torch.tensor([[0.5], [-1.0], [3.0]])
    st = SparseTensor(logits, sites, (n_theta, n_phi, n_r), 1)
    loss = occupancy_focal_loss(st, OccupancyTargets(region, label, weight), gamma=2.0)
    p1, p2 = 1 / (1 + math.exp(-0.5)), 1 - 1 / (1 + math.exp(1.0))
    expected = (0.2 * (1 - p1) ** 2 * -math.log(p1) + 1.0 * (1 - p2) ** 2 * -math.log(p2)) / 3
    assert loss.item() == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("fuse_layers", [(), (1,), (1, 2), (1, 2, 3)])
def test_backbone_fusion_shapes_and_gradients(fuse_layers):
    torch.manual_seed(1)
    grid = VoxelGrid((0.0, -6.4, -3.0, 12.8, 6.4, 1.0), (0.2, 0.2, 0.16))  # (25, 64, 64)
    rng = np.random.default_rng(4)
    vox = SparseTensor(torch.randn(500, 4), _random_sites(rng, grid.spatial_shape, 500, 2), grid.spatial_shape, 2)
    occ_idx = _random_sites(rng, grid.spatial_shape, 200, 2)
    order = torch.argsort(((occ_idx[:, 0] * 25 + occ_idx[:, 1]) * 64 + occ_idx[:, 2]) * 64 + occ_idx[:, 3])
    prob = torch.rand(200, requires_grad=True)
    occ = SparseTensor(torch.stack([prob, torch.ones(200)], 1)[order], occ_idx[order], grid.spatial_shape, 2)
    net = SparseBackbone(grid, channels=(8, 8, 16, 16), out_channels=16, fuse_layers=fuse_layers)
    out = net(vox, occ if fuse_layers else None)
    assert out.out.spatial_shape[1:] == (8, 8) and out.out.spatial_shape[0] >= 1
    assert [s.features.shape[1] for s in out.stages] == [8, 8, 16, 16]
    out.out.features.sum().backward()
    if fuse_layers:
        assert prob.grad is not None and prob.grad.abs().sum() > 0
    for i in fuse_layers:
        assert out.occupancy_per_stage[i - 1] is not None
    with pytest.raises(ValueError, match="pass the occupancy map") if fuse_layers else contextlib.nullcontext():
        net(vox, None)


def test_spherical_index_of_cartesian_sites_matches_numpy():
    from btc_model.fusion import spherical_index_of_sites
    from btc_prep.spherical import voxel_indices

    rng = np.random.default_rng(6)
    sites = _random_sites(rng, CART.spatial_shape, 500, 2)
    rotation = torch.tensor([0.0, -0.3])
    sph, valid = spherical_index_of_sites(sites, CART, SMALL, rotation)
    i = sites.numpy().astype(np.float64)
    centre = np.array(CART.point_range[:3]) + (i[:, [3, 2, 1]] + 0.5) * np.array(CART.voxel_size)
    a = -rotation.numpy().astype(np.float64)[sites[:, 0].numpy()]
    back = np.stack([np.cos(a) * centre[:, 0] - np.sin(a) * centre[:, 1],
                     np.sin(a) * centre[:, 0] + np.cos(a) * centre[:, 1], centre[:, 2]], axis=1)
    ref = voxel_indices(back, SMALL)
    ok = ref[:, 0] >= 0
    np.testing.assert_array_equal(valid.numpy(), ok)
    np.testing.assert_array_equal(sph[valid][:, 1:].numpy(), ref[ok])
    assert ok.sum() > 50 and (~ok).sum() > 50


@pytest.mark.parametrize("cap", [1, 4, 9, 1000])
def test_top_sites_match_a_per_sample_reference(cap):
    """P >= the threshold, at most `cap` per sample, most probable first (ties to the lower index), by sample and
    ascending within; coarse probabilities make ties at the cut, samples come interleaved."""
    from btc_model.occupancy_sources import _top_sites

    g = torch.Generator().manual_seed(3)
    prob = torch.randint(0, 6, (60,), generator=g).double() / 5
    batch = torch.randint(0, 3, (60,), generator=g).int()
    want = []
    for b in range(3):
        mine = [i for i in range(60) if batch[i] == b and prob[i] >= 0.4]
        want += sorted(sorted(mine, key=lambda i: (-float(prob[i]), i))[:cap])
    assert _top_sites(prob, batch, 0.4, cap).tolist() == want
