"""Sparse conv engine vs dense torch ops (conv3d, conv_transpose3d, max_pool3d) read at the active sites."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch.func import functional_call

from btc_model.sparse import (
    SparseConv3d,
    SparseConvTranspose3d,
    SparseInverseConv3d,
    SparseMaxPool3d,
    SparseSequential,
    SparseTensor,
    SubMConv3d,
    build_conv,
    build_subm,
    build_transpose,
    decode_keys,
    flat_keys,
    cat_features,
    convert_spconv_state_dict,
    weight_from_spconv1,
    weight_from_spconv2,
    weight_to_spconv1,
    weight_to_spconv2,
)

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")),
]
SHAPE = (5, 6, 7)


@pytest.fixture(autouse=True, params=["direct", "torch-loop"])
def cpu_pair_loop(request, monkeypatch):
    """Every test runs with both CPU pair loops: the GIL-free numba kernels calling torch's BLAS, and the torch
    ops loop that builds without MKL use."""
    import btc_model.sparse.conv as conv_module
    from btc_model.sparse import cpu_pairs

    if request.param == "direct" and not cpu_pairs.available(torch.float32):
        pytest.skip("this torch build exports no MKL sgemm_/dgemm_; the torch loop runs instead")
    monkeypatch.setattr(conv_module, "_USE_DIRECT_KERNELS", request.param == "direct")
    return request.param


def random_sparse(seed: int, batch: int, per_sample: int, channels: int, shape=SHAPE, device="cpu",
                  dtype=torch.float32, shuffle: bool = True) -> SparseTensor:
    """Distinct random sites per sample, rows shuffled across samples (exercises the unsorted path), or with
    shuffle=False in canonical (b, z, y, x) order, as the voxelizer and every strided layer produce them."""
    g = torch.Generator().manual_seed(seed)
    volume = shape[0] * shape[1] * shape[2]
    coords = []
    for b in range(batch):
        flat = torch.randperm(volume, generator=g)[:per_sample]
        if not shuffle:
            flat = flat.sort().values
        z, rest = flat // (shape[1] * shape[2]), flat % (shape[1] * shape[2])
        coords.append(torch.stack([torch.full_like(flat, b), z, rest // shape[2], rest % shape[2]], 1))
    coords = torch.cat(coords) if coords else torch.zeros(0, 4, dtype=torch.int64)
    if shuffle:
        coords = coords[torch.randperm(len(coords), generator=g)]
    feats = torch.randn(len(coords), channels, generator=g, dtype=dtype)
    return SparseTensor.from_voxels(feats.to(device), coords.to(device), shape, batch)


def gather(dense: torch.Tensor, indices: torch.Tensor) -> torch.Tensor:
    """(B, C, Z, Y, X) read at (N, 4) sites -> (N, C)."""
    i = indices.long()
    return dense[i[:, 0], :, i[:, 1], i[:, 2], i[:, 3]]


def support(mask: torch.Tensor, op) -> set[tuple[int, ...]]:
    """Sites where a dense op applied to the 0/1 occupancy has non-zero support."""
    active = op(mask) > 0.5
    return {tuple(v) for v in active.nonzero()[:, [0, 2, 3, 4]].tolist()}


def site_set(indices: torch.Tensor) -> set[tuple[int, ...]]:
    return {tuple(v) for v in indices.tolist()}


def occupancy(x: SparseTensor) -> torch.Tensor:
    return x.replace_feature(torch.ones(x.num_sites, 1, dtype=torch.float64, device=x.features.device)).dense()


def assert_close(a: torch.Tensor, b: torch.Tensor, rtol: float = 1e-5) -> None:
    scale = max(float(b.detach().abs().max()) if b.numel() else 0.0, 1.0)
    torch.testing.assert_close(a, b, rtol=0, atol=rtol * scale)


def init_layer(layer: torch.nn.Module, seed: int) -> torch.nn.Module:
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in layer.parameters():
            p.copy_(torch.randn(p.shape, generator=g, dtype=p.dtype) * 0.3)
    return layer


def dense_conv_weight(layer) -> torch.Tensor:
    return layer.weight.permute(4, 3, 0, 1, 2)


def dense_transpose_weight(layer) -> torch.Tensor:
    return layer.weight.permute(3, 4, 0, 1, 2)


def check_against_dense(x: SparseTensor, layer, dense_op, out_indices_ref=None):
    """Forward at the output sites and gradients (features, weight, bias) against a dense op on x.dense()."""
    feats = x.features.clone().requires_grad_()
    out = layer(x.replace_feature(feats))
    g = torch.Generator().manual_seed(7)
    probe = torch.randn(out.features.shape, generator=g, dtype=out.features.dtype).to(out.features.device)
    (out.features * probe).sum().backward()

    feats_ref = x.features.clone().requires_grad_()
    params = [p for p in layer.parameters()]
    ref_params = [p.detach().clone().requires_grad_() for p in params]
    dense_out = dense_op(x.replace_feature(feats_ref).dense(), *ref_params)
    ref = gather(dense_out, out.indices)
    assert_close(out.features.detach(), ref.detach())
    (ref * probe).sum().backward()
    assert_close(feats.grad, feats_ref.grad)
    for p, rp in zip(params, ref_params):
        assert_close(p.grad, rp.grad)
    return out


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kernel", [3, (3, 1, 3), 5])
@pytest.mark.parametrize("bias", [False, True])
def test_subm_matches_dense(device, kernel, bias):
    x = random_sparse(1, batch=2, per_sample=40, channels=3, device=device)
    layer = init_layer(SubMConv3d(3, 4, kernel, bias=bias), 2).to(device)
    pad = tuple(k // 2 for k in layer.kernel_size)

    def op(d, w, b=None):
        return F.conv3d(d, w.permute(4, 3, 0, 1, 2), b, padding=pad)

    out = check_against_dense(x, layer, op)
    assert out.indices is x.indices


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(
    "kernel,stride,padding",
    [(3, 2, 1), (3, 1, 1), (2, 2, 0), ((3, 1, 1), (2, 1, 1), 0), (3, 2, (0, 1, 1)), ((1, 3, 2), (1, 2, 3), (0, 1, 1))],
)
def test_sparse_conv_sites_and_values_match_dense(device, kernel, stride, padding):
    x = random_sparse(3, batch=2, per_sample=30, channels=3, device=device)
    layer = init_layer(SparseConv3d(3, 5, kernel, stride, padding, bias=True), 4).to(device)
    k, s, p = layer.kernel_size, layer.stride, layer.padding

    def op(d, w, b):
        return F.conv3d(d, w.permute(4, 3, 0, 1, 2), b, stride=s, padding=p)

    out = check_against_dense(x, layer, op)
    ones = torch.ones(1, 1, *k, dtype=torch.float64, device=device)
    expected = support(occupancy(x), lambda m: F.conv3d(m, ones, stride=s, padding=p))
    assert site_set(out.indices) == expected and len(expected) == out.num_sites
    keys = [tuple(v) for v in out.indices.tolist()]
    assert keys == sorted(keys)  # canonical (b, z, y, x) order
    assert out.spatial_shape == tuple(F.conv3d(occupancy(x), ones, stride=s, padding=p).shape[2:])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize(
    "kernel,stride,padding,output_padding",
    [(3, 2, 1, 0), (3, 2, 1, 1), (2, 2, 0, 0), (3, 1, 1, 0), ((3, 1, 3), (2, 1, 2), (1, 0, 0), (1, 0, 0))],
)
def test_transpose_conv_generates_dense_support(device, kernel, stride, padding, output_padding):
    x = random_sparse(5, batch=2, per_sample=12, channels=3, shape=(3, 4, 4), device=device)
    layer = init_layer(SparseConvTranspose3d(3, 2, kernel, stride, padding, output_padding, bias=True), 6).to(device)
    k, s, p, op_ = layer.kernel_size, layer.stride, layer.padding, layer.output_padding

    def op(d, w, b):
        return F.conv_transpose3d(d, w.permute(3, 4, 0, 1, 2), b, stride=s, padding=p, output_padding=op_)

    out = check_against_dense(x, layer, op)
    ones = torch.ones(1, 1, *k, dtype=torch.float64, device=device)
    dense_support = lambda m: F.conv_transpose3d(m, ones, stride=s, padding=p, output_padding=op_)
    expected = support(occupancy(x), dense_support)
    assert site_set(out.indices) == expected and len(expected) == out.num_sites
    assert out.num_sites > x.num_sites  # new (empty-voxel) sites appear
    assert out.spatial_shape == tuple(dense_support(occupancy(x)).shape[2:])


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kernel,stride,padding", [(3, 2, 1), (2, 2, 0), ((3, 1, 1), (2, 1, 1), 0)])
def test_inverse_conv_restores_sites_and_matches_dense(device, kernel, stride, padding):
    x = random_sparse(8, batch=2, per_sample=30, channels=3, device=device)
    down = init_layer(SparseConv3d(3, 4, kernel, stride, padding, bias=False, indice_key="down"), 9).to(device)
    up = init_layer(SparseInverseConv3d(4, 2, kernel, indice_key="down", bias=True), 10).to(device)
    mid = down(x)
    mid = mid.replace_feature(mid.features.detach())
    k, s, p = down.kernel_size, down.stride, down.padding
    base = tuple((o - 1) * si - 2 * pi + ki for o, si, pi, ki in zip(mid.spatial_shape, s, p, k))
    out_pad = tuple(a - b for a, b in zip(x.spatial_shape, base))

    def op(d, w, b):
        return F.conv_transpose3d(d, w.permute(3, 4, 0, 1, 2), b, stride=s, padding=p, output_padding=out_pad)

    out = check_against_dense(mid, up, op)
    assert out.indices is x.indices and out.spatial_shape == x.spatial_shape


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("kernel,stride,padding", [(3, 2, 1), (2, 2, 0), (3, 1, 1)])
@pytest.mark.parametrize("ties", [False, True])
def test_maxpool_matches_dense_with_inactive_as_minus_inf(device, kernel, stride, padding, ties):
    x = random_sparse(11, batch=2, per_sample=40, channels=3, device=device)
    if ties:  # a few distinct values: the gradient must go where dense max_pool3d sends it
        x = x.replace_feature(torch.round(x.features * 1.5))
    pool = SparseMaxPool3d(kernel, stride, padding)
    k, s, p = pool.kernel_size, pool.stride, pool.padding

    def op(d):
        filled = torch.where(occupancy(x).to(d.dtype).expand_as(d) > 0, d, torch.full_like(d, float("-inf")))
        return F.max_pool3d(filled, k, s, p)

    out = check_against_dense(x, pool, op)
    ones = torch.ones(1, 1, *k, dtype=torch.float64, device=device)
    assert site_set(out.indices) == support(occupancy(x), lambda m: F.conv3d(m, ones, stride=s, padding=p))
    conv = SparseConv3d(3, 1, kernel, stride, padding).to(device)
    assert torch.equal(conv(x).indices, out.indices)  # lines up with a conv of the same geometry


@pytest.mark.parametrize("device", DEVICES)
def test_gradcheck_float64_every_layer(device):
    x = random_sparse(12, batch=2, per_sample=6, channels=2, shape=(3, 3, 4), device=device, dtype=torch.float64)
    down = SparseConv3d(2, 2, 3, 2, 1, bias=True, indice_key="k").double().to(device)
    mid = down(x)
    cases = [
        (SubMConv3d(2, 2, 3, bias=True), x),
        (down, x),
        (SparseConvTranspose3d(2, 2, 3, 2, 1, bias=True), x),
        (SparseInverseConv3d(2, 2, 3, indice_key="k", bias=True), mid),
    ]
    for layer, inp in cases:
        layer = layer.double().to(device)

        def fn(f, w, b, layer=layer, inp=inp):
            return functional_call(layer, {"weight": w, "bias": b}, (inp.replace_feature(f),)).features

        args = (inp.features.detach().clone().requires_grad_(), layer.weight.detach().clone().requires_grad_(),
                layer.bias.detach().clone().requires_grad_())
        assert not torch.allclose(fn(args[0], 2 * args[1], args[2]), fn(*args))  # w really is an input
        assert torch.autograd.gradcheck(fn, args)
    pool = SparseMaxPool3d(3, 2, 1)
    assert torch.autograd.gradcheck(lambda f: pool(x.replace_feature(f)).features,
                                    (x.features.clone().requires_grad_(),))


@pytest.mark.parametrize("device", DEVICES)
def test_batch_samples_stay_apart(device):
    x = random_sparse(13, batch=2, per_sample=40, channels=3, device=device)
    net = init_layer(SparseSequential(
        SubMConv3d(3, 4, 3, indice_key="s1"), torch.nn.ReLU(),
        SparseConv3d(4, 4, 3, 2, 1, indice_key="c2"), torch.nn.ReLU(),
        SparseConvTranspose3d(4, 2, 3, 2, 1),
    ), 14).to(device)
    both = net(x)
    for b in range(2):
        keep = x.indices[:, 0] == b
        idx = x.indices[keep].clone()
        idx[:, 0] = 0
        alone = net(SparseTensor(x.features[keep], idx, x.spatial_shape, 1))
        mine = both.indices[:, 0] == b
        expect_idx = both.indices[mine].clone()
        expect_idx[:, 0] = 0
        assert torch.equal(alone.indices, expect_idx)
        assert_close(alone.features, both.features[mine])


@pytest.mark.parametrize("device", DEVICES)
def test_empty_input_and_single_voxel(device):
    layers = [SubMConv3d(3, 2, 3), SparseConv3d(3, 2, 3, 2, 1), SparseConvTranspose3d(3, 2, 3, 2, 1),
              SparseMaxPool3d(3, 2, 1)]
    empty = random_sparse(0, batch=1, per_sample=0, channels=3, device=device)
    for layer in layers:
        layer = layer.to(device)
        feats = empty.features.clone().requires_grad_()
        out = layer(empty.replace_feature(feats))
        assert out.features.shape == (0, 2 if not isinstance(layer, SparseMaxPool3d) else 3)
        assert out.indices.shape == (0, 4)
        out.features.sum().backward()
        assert out.dense().abs().sum() == 0
    one = SparseTensor.from_voxels(torch.ones(1, 3, device=device), torch.tensor([[0, 2, 3, 4]]), SHAPE)
    sub = init_layer(SubMConv3d(3, 2, 3, bias=False), 1).to(device)
    assert_close(sub(one).features, (one.features @ sub.weight[1, 1, 1]).detach())  # only the centre tap
    conv = SparseConv3d(3, 2, 3, 2, 1).to(device)
    # k3 s2 p1: an even coordinate c reaches output c/2 only, an odd one (c±1)/2: z=2, y=3, x=4 -> 1*2*1 sites.
    assert site_set(conv(one).indices) == {(0, 1, 1, 2), (0, 1, 2, 2)}
    up = SparseConvTranspose3d(3, 2, 3, 2, 1).to(device)
    assert up(one).num_sites == 27  # an interior voxel spreads over the full 3x3x3 kernel


def test_rulebook_reuse_equals_recomputation():
    x = random_sparse(15, batch=2, per_sample=50, channels=4)
    a = init_layer(SubMConv3d(4, 4, 3, indice_key="subm1"), 16)
    b = init_layer(SubMConv3d(4, 4, 3, indice_key="subm1"), 17)
    b_fresh = init_layer(SubMConv3d(4, 4, 3), 17)
    y = a(x)
    cached = x.indice_dict["subm1"]
    z = b(y)
    assert x.indice_dict["subm1"] is cached and y.indice_dict is x.indice_dict
    assert torch.equal(z.features, b_fresh(SparseTensor(y.features, y.indices, SHAPE, 2)).features)
    fresh = build_subm(x.indices, x.spatial_shape, (3, 3, 3))
    assert torch.equal(fresh.pair_in, cached.pair_in) and torch.equal(fresh.pair_out, cached.pair_out)

    # A second strided conv with the key of the first reuses its output sites: branches concatenate exactly.
    c1 = SparseConv3d(4, 3, 3, 2, 1, indice_key="spconv2")
    c2 = SparseConv3d(4, 5, 3, 2, 1, indice_key="spconv2")
    pool = SparseMaxPool3d(3, 2, 1, indice_key="spconv2")
    o1, o2, o3 = c1(x), c2(x), pool(x)
    assert o1.indices is o2.indices is o3.indices
    assert cat_features(o1, o2, o3).features.shape == (o1.num_sites, 3 + 5 + 4)
    with pytest.raises(ValueError, match="different index sets"):
        cat_features(o1, x)
    with pytest.raises(ValueError, match="does not fit"):
        SparseConv3d(4, 3, 2, 2, 0, indice_key="spconv2")(x)
    with pytest.raises(ValueError, match="does not fit"):
        SubMConv3d(3, 3, 3, indice_key="subm1")(o1)


def test_weight_loaders_round_trip_and_convert_state_dict():
    g = torch.Generator().manual_seed(20)
    ours = torch.randn(3, 1, 5, 4, 6, generator=g)
    assert torch.equal(weight_from_spconv2(weight_to_spconv2(ours)), ours)
    assert torch.equal(weight_from_spconv1(weight_to_spconv1(ours)), ours)
    w2 = weight_to_spconv2(ours)
    assert w2.shape == (6, 3, 1, 5, 4)
    # Element-wise meaning: spconv 2.x [cout, kz, ky, kx, cin] == ours [kz, ky, kx, cin, cout].
    assert w2[5, 2, 0, 3, 1] == ours[2, 0, 3, 1, 5]

    model = SparseSequential(SubMConv3d(4, 6, (3, 1, 5), bias=False), torch.nn.BatchNorm1d(6))
    sd2 = {k: (weight_to_spconv2(v) if v.dim() == 5 else v) for k, v in model.state_dict().items()}
    converted = convert_spconv_state_dict(sd2, model, 2)
    for k, v in model.state_dict().items():
        assert torch.equal(converted[k], v)
    with pytest.raises(ValueError, match="expects"):
        convert_spconv_state_dict(sd2, model, 1)


def test_dense_writes_channels_first():
    x = random_sparse(21, batch=2, per_sample=30, channels=3)
    d = x.dense()
    ref = torch.zeros(2, 3, *SHAPE)
    for (b, z, y, xx), f in zip(x.indices.tolist(), x.features):
        ref[b, :, z, y, xx] = f
    assert torch.equal(d, ref)


def test_from_voxels_rejects_bad_coordinates():
    with pytest.raises(ValueError, match="duplicate"):
        SparseTensor.from_voxels(torch.ones(2, 1), torch.tensor([[0, 1, 1, 1], [0, 1, 1, 1]]), SHAPE)
    with pytest.raises(ValueError, match="outside"):
        SparseTensor.from_voxels(torch.ones(1, 1), torch.tensor([[0, 5, 0, 0]]), SHAPE)
    with pytest.raises(ValueError, match="rows"):
        SparseTensor(torch.ones(2, 1), torch.zeros(1, 4, dtype=torch.int32), SHAPE, 1)


SPLIT_MODES = {  # (pairs per offset to cut rows, numbers to cut offsets) that force each CPU plan
    "whole": (10**12, 10**18),
    "rows": (0, 10**18),
    "offsets": (10**12, 0),
}


def force_split(monkeypatch, mode: str) -> None:
    import btc_model.sparse.conv as conv_module

    rows, offsets = SPLIT_MODES[mode]
    monkeypatch.setattr(conv_module, "_MIN_PAIRS_PER_OFFSET_TO_SPLIT_ROWS", rows)
    monkeypatch.setattr(conv_module, "_MIN_NUMBERS_TO_SPLIT_OFFSETS", offsets)


@pytest.mark.parametrize("mode", ["rows", "offsets"])
def test_two_thread_split_equals_single_pass(monkeypatch, mode):
    """The CPU paths that cut a layer in two parts (one per thread), by result rows or by kernel offsets, give
    the dense results and the unsplit ones, forward and backward, for every conv kind. Key-sorted sites are what
    make the row cut possible; unsorted ones fall back to the offset cut."""
    import btc_model.sparse.conv as conv_module
    from btc_model.sparse import threads as threads_module

    plans = []
    plan = conv_module._plan_parts

    def recording_plan(*args):
        parts = plan(*args)
        plans.append("whole" if len(parts) == 1 else "offsets" if parts[1].private else "rows")
        return parts

    monkeypatch.setattr(conv_module, "_plan_parts", recording_plan)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        x = random_sparse(30, batch=2, per_sample=60, channels=3, shuffle=False)
        down = init_layer(SparseConv3d(3, 4, 3, 2, 1, bias=True, indice_key="down"), 32)
        x_down = down(x)
        cases = (
            (x, init_layer(SubMConv3d(3, 4, 3, bias=True), 31),
             lambda d, w, b: F.conv3d(d, w.permute(4, 3, 0, 1, 2), b, padding=1)),
            (x, down, lambda d, w, b: F.conv3d(d, w.permute(4, 3, 0, 1, 2), b, stride=2, padding=1)),
            (x, init_layer(SparseConvTranspose3d(3, 2, 3, 2, 1, bias=True), 33),
             lambda d, w, b: F.conv_transpose3d(d, w.permute(3, 4, 0, 1, 2), b, stride=2, padding=1)),
        )
        for inp, layer, op in cases:
            force_split(monkeypatch, "whole")
            whole = layer(inp).features.detach()
            force_split(monkeypatch, mode)
            plans.clear()
            split = check_against_dense(inp, layer, op).features.detach()
            assert plans == [mode, mode]  # forward and backward both ran in two parts
            torch.testing.assert_close(split, whole, rtol=1e-6, atol=1e-6)
            assert torch.get_num_threads() == 2 and threads_module.helper_started()  # restored; helper ran
        inverse = init_layer(SparseInverseConv3d(4, 3, 3, indice_key="down", bias=True), 34)
        force_split(monkeypatch, "whole")
        whole = inverse(x_down).features.detach()
        force_split(monkeypatch, mode)
        torch.testing.assert_close(inverse(x_down).features.detach(), whole, rtol=1e-6, atol=1e-6)

        shuffled = random_sparse(30, batch=2, per_sample=60, channels=3, shuffle=True)
        layer = init_layer(SubMConv3d(3, 4, 3, bias=True), 31)
        plans.clear()
        check_against_dense(shuffled, layer, lambda d, w, b: F.conv3d(d, w.permute(4, 3, 0, 1, 2), b, padding=1))
        # unsorted sites: pairs out of row order, so no row cut; the offset cut does not need the order
        assert plans == (["whole", "whole"] if mode == "rows" else ["offsets", "offsets"])
    finally:
        torch.set_num_threads(threads)


@pytest.mark.parametrize("shares", [(1, 1), (7, 3, 3, 7)])
def test_row_blocks_do_not_depend_on_thread_timing(monkeypatch, shares):
    """The two threads take the row blocks from either end; whichever thread starts late, the other takes more
    of them (at the extremes: all of them), and the outputs and all gradients stay bitwise the same. The extremes
    are made by events: one thread starts its share only once the other has finished its own."""
    import threading

    import btc_model.sparse.conv as conv_module

    monkeypatch.setattr(conv_module, "_ROW_BLOCK_SHARES", shares)

    x = random_sparse(70, batch=2, per_sample=150, channels=5, shuffle=False)
    layer = init_layer(SubMConv3d(5, 6, 3, bias=True), 71)
    probe = torch.randn(x.num_sites, 6, generator=torch.Generator().manual_seed(72))
    force_split(monkeypatch, "rows")
    run_two, run_parts = conv_module.run_two, conv_module._run_parts
    runners = []  # the thread of every part run

    def one_after_the_other(caller_first: bool):
        """run_two where one thread waits until the other has run every block it could take."""
        def ordered(first, second):
            done = threading.Event()

            def leading(fn):
                def run():
                    try:
                        return fn()
                    finally:
                        done.set()
                return run

            def following(fn):
                def run():
                    assert done.wait(timeout=120), "the leading thread never finished"
                    return fn()
                return run
            if caller_first:
                return run_two(leading(first), following(second))
            return run_two(following(first), leading(second))
        return ordered

    def recording_run_parts(work, parts):
        def logged(part):
            runners.append(threading.get_ident())
            return work(part)
        return run_parts(logged, parts)

    monkeypatch.setattr(conv_module, "_run_parts", recording_run_parts)
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    results = []
    me = threading.get_ident()
    try:
        # as timed, the helper late (this thread runs every block), this thread late (the helper runs them all)
        for runner, blocks_here in ((run_two, None), (one_after_the_other(True), 2 * len(shares)),
                                    (one_after_the_other(False), 0)):
            monkeypatch.setattr(conv_module, "run_two", runner)
            runners.clear()
            layer.zero_grad()
            feats = x.features.clone().requires_grad_(True)
            out = layer(x.replace_feature(feats)).features
            (out * probe).sum().backward()
            results.append([out.detach(), feats.grad, layer.weight.grad.clone(), layer.bias.grad.clone()])
            assert len(runners) == 2 * len(shares)  # every block, forward and backward
            if blocks_here is not None:
                assert runners.count(me) == blocks_here, runners
    finally:
        torch.set_num_threads(threads)
    for timed, *ordered in zip(*results):
        for other in ordered:
            assert torch.equal(timed, other)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_direct_kernels_equal_the_torch_loop(monkeypatch, cpu_pair_loop, dtype):
    """The GIL-free kernels call the BLAS that torch.mm calls, on the same steps in the same order: outputs and
    all gradients equal the torch-ops loop's bitwise, for SubM (centre offset), strided and transposed layers."""
    import btc_model.sparse.conv as conv_module

    if cpu_pair_loop != "direct":
        pytest.skip("compares the direct kernels with the torch loop once")
    x = random_sparse(80, batch=2, per_sample=120, channels=5, shuffle=False, dtype=dtype)
    layers = [SubMConv3d(5, 7, 3, bias=True), SparseConv3d(5, 7, 3, 2, 1, bias=True),
              SparseConvTranspose3d(5, 7, 3, 2, 1, bias=False)]
    for seed, layer in enumerate(layers):
        layer = init_layer(layer.to(dtype), 81 + seed)
        results = []
        for direct in (True, False):
            monkeypatch.setattr(conv_module, "_USE_DIRECT_KERNELS", direct)
            layer.zero_grad()
            feats = x.features.clone().requires_grad_(True)
            out = layer(x.replace_feature(feats)).features
            (out * torch.sin(torch.arange(out.numel(), dtype=dtype)).view(out.shape)).sum().backward()
            results.append([out.detach(), feats.grad] + [p.grad for p in layer.parameters()])
        for a, b in zip(*results):
            assert torch.equal(a, b)


def test_direct_kernels_refuse_a_blas_that_disagrees_with_torch(monkeypatch, cpu_pair_loop):
    """available() runs a small conv through the kernels and compares it with torch ops: a BLAS that computes
    something else (wrong integer width, say) turns the direct path off instead of giving wrong features."""
    from btc_model.sparse import cpu_pairs

    if cpu_pair_loop != "direct":
        pytest.skip("checks the direct kernels' self-test once")

    def wrong_forward(*args):
        args[5].fill(1.0)  # dst

    monkeypatch.setattr(cpu_pairs, "_kernels", lambda dtype: (wrong_forward, None))
    cpu_pairs.available.cache_clear()
    try:
        assert not cpu_pairs.available(torch.float32)
    finally:
        monkeypatch.undo()
        cpu_pairs.available.cache_clear()
    assert cpu_pairs.available(torch.float32)


def test_non_contiguous_weight_matches_dense():
    """A weight parameter stored (kz, ky, kx, Cout, Cin) and transposed into place still runs right: its
    (K, Cin, Cout) reshape is a view with swapped strides, and the CPU kernels index the weight densely, so
    the layer hands them a copy."""
    x = random_sparse(90, batch=1, per_sample=80, channels=3, shuffle=False)
    layer = SubMConv3d(3, 4, 3, bias=True)
    g = torch.Generator().manual_seed(91)
    layer.weight = torch.nn.Parameter(torch.randn(3, 3, 3, 4, 3, generator=g).transpose(3, 4))
    assert not layer.weight.reshape(27, 3, 4).is_contiguous()
    check_against_dense(x, layer, lambda d, w, b: F.conv3d(d, w.permute(4, 3, 0, 1, 2), b, padding=1))


@pytest.mark.parametrize("seed", range(6))
def test_balanced_cuts_match_brute_force(seed):
    """The rows where a SubM layer's work (a pair each, plus one per row for the centre offset) is cut into
    blocks of given shares of the work, and each offset's cut positions, against counting every candidate row."""
    from btc_model.sparse.conv import _segments
    from btc_model.sparse.cpu_kernels import balanced_cuts

    x = random_sparse(50 + seed, batch=1 + seed % 2, per_sample=[200, 40, 3, 120, 2, 80][seed], channels=1,
                      shuffle=False)
    rb = build_subm(x.indices, x.spatial_shape, (3, 3, 3))
    segs = _segments(rb.counts)
    rows = rb.pair_out
    n = x.num_sites
    for weight in (0, 1):
        cost = [int((rows < m).sum()) + weight * m for m in range(n + 1)]
        for shares in ((1, 1), (7, 3, 3, 7), (1, 2, 3, 4, 5)):
            if len(shares) > n:
                continue
            bounds, cuts = balanced_cuts(rows, segs, n, weight, shares)
            expected = [0]
            for j in range(1, len(shares)):  # the first row reaching the shares before block j; all keep a row
                lo, hi = expected[-1] + 1, n - (len(shares) - j)
                target = cost[n] * sum(shares[:j]) // sum(shares)
                expected.append(next((m for m in range(lo, hi) if cost[m] >= target), hi))
            assert bounds == expected + [n]
            assert cuts == [[start + int((rows[start:end] < b).sum()) for _, start, end in segs] for b in bounds]
    longest = max(segs, key=lambda seg: seg[2] - seg[1], default=(0, 0, 0))
    if longest[2] - longest[1] > 1:
        unsorted = rows.clone()
        unsorted[longest[1]:longest[2]] = unsorted[longest[1]:longest[2]].flip(0)
        assert balanced_cuts(unsorted, segs, n, 1, (1, 1)) is None


def test_steps_within_offsets_equal_whole_offsets(monkeypatch):
    """On CPU each offset's pairs run in steps of bounded size (cache-sized buffers); tiny steps (2 pairs)
    give the dense results, forward and backward, alone and with the two-thread split."""
    import btc_model.sparse.conv as conv_module

    monkeypatch.setattr(conv_module, "_STEP_BYTES", 1)
    monkeypatch.setattr(conv_module, "_MIN_STEP_PAIRS", 2)
    x = random_sparse(36, batch=2, per_sample=60, channels=3, shuffle=False)
    threads = torch.get_num_threads()
    try:
        for split in ("whole", "rows", "offsets"):
            torch.set_num_threads(1 if split == "whole" else 2)
            force_split(monkeypatch, split)
            check_against_dense(x, init_layer(SubMConv3d(3, 4, 3, bias=True), 37),
                                lambda d, w, b: F.conv3d(d, w.permute(4, 3, 0, 1, 2), b, padding=1))
            check_against_dense(x, init_layer(SparseConv3d(3, 4, 3, 2, 1, bias=False), 38),
                                lambda d, w: F.conv3d(d, w.permute(4, 3, 0, 1, 2), None, stride=2, padding=1))
    finally:
        torch.set_num_threads(threads)
    assert len(conv_module._size_steps([(0, 0, 5), (3, 5, 6)], 1)) == 4


def test_forked_child_gets_its_own_helper_thread(monkeypatch):
    """After fork the parent's helper thread does not exist in the child; the child must make a new one."""
    import os
    import signal

    force_split(monkeypatch, "offsets")
    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        x = random_sparse(40, batch=1, per_sample=40, channels=2)
        layer = SubMConv3d(2, 2, 3)
        expected = layer(x).features.detach()  # creates the helper in this process
        pid = os.fork()
        if pid == 0:  # child: exit code 0 only if the split path ran and matched
            signal.alarm(30)  # a child waiting on a helper thread that was not forked dies instead of hanging
            code = 1
            try:
                code = 0 if torch.allclose(layer(x).features.detach(), expected) else 1
            finally:
                os._exit(code)
        _, status = os.waitpid(pid, 0)
        assert os.waitstatus_to_exitcode(status) == 0
    finally:
        torch.set_num_threads(threads)


def assert_same_rulebook(a, b):
    assert a.counts == b.counts and a.identity_offset == b.identity_offset and a.out_shape == b.out_shape
    assert torch.equal(a.pair_in, b.pair_in) and torch.equal(a.pair_out, b.pair_out)
    assert torch.equal(a.out_indices, b.out_indices)


@pytest.mark.parametrize("shape", [(7, 9, 8), (300, 400, 16)])
@pytest.mark.parametrize("shuffle", [False, True])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_numba_rulebooks_equal_torch_rulebooks(seed, shuffle, shape):
    """The CPU (numba) builders give exactly the torch builders' pairs, counts and output sites, in the same order,
    for sorted and unsorted sites, every layer kind and several kernel / stride / padding geometries. The big
    grid holds so few sites that the strided builder sorts output keys by comparison instead of by grid row."""
    x = random_sparse(40 + seed, batch=2, per_sample=[90, 25, 1][seed], channels=1, shape=shape, shuffle=shuffle)
    for kernel in ((3, 3, 3), (3, 1, 3), (5, 5, 5), (1, 1, 1)):
        assert_same_rulebook(build_subm(x.indices, x.spatial_shape, kernel),
                             build_subm(x.indices, x.spatial_shape, kernel, cpu_builder=False))
    for kernel, stride, padding in (((3, 3, 3), (2, 2, 2), (1, 1, 1)), ((3, 3, 3), (1, 1, 1), (0, 0, 0)),
                                    ((2, 3, 1), (2, 1, 3), (0, 1, 0)), ((3, 3, 3), (2, 2, 2), (0, 1, 1))):
        assert_same_rulebook(build_conv(x.indices, x.spatial_shape, kernel, stride, padding),
                             build_conv(x.indices, x.spatial_shape, kernel, stride, padding, cpu_builder=False))
        assert_same_rulebook(build_transpose(x.indices, x.spatial_shape, kernel, stride, padding, (1, 0, 0)),
                             build_transpose(x.indices, x.spatial_shape, kernel, stride, padding, (1, 0, 0),
                                             cpu_builder=False))


def test_numba_rulebooks_equal_torch_rulebooks_on_a_kitti_frame(kitti_root):
    """The same on a real scan, voxelized at 0.05 x 0.05 x 0.1 m: ~17k sites, 60k SubM and 58k strided pairs."""
    from btc_prep.kitti import read_velodyne

    points = read_velodyne(kitti_root / "training" / "velodyne" / "000000.bin")
    shape = (41, 1600, 1408)
    ijk = torch.from_numpy(((points[:, :3] - [0.0, -40.0, -3.0]) / [0.05, 0.05, 0.1]).astype("int64"))
    ijk = ijk[torch.from_numpy((points[:, :3] >= [0.0, -40.0, -3.0]).all(1)) & (ijk < torch.tensor(shape[::-1])).all(1)]
    zyx = torch.unique(ijk.flip(1), dim=0)
    indices = torch.cat([torch.zeros(len(zyx), 1, dtype=torch.int64), zyx], 1).int()
    assert len(indices) > 10000
    assert_same_rulebook(build_subm(indices, shape, (3, 3, 3)), build_subm(indices, shape, (3, 3, 3), cpu_builder=False))
    down = build_conv(indices, shape, (3, 3, 3), (2, 2, 2), (1, 1, 1))
    assert_same_rulebook(down, build_conv(indices, shape, (3, 3, 3), (2, 2, 2), (1, 1, 1), cpu_builder=False))
    assert_same_rulebook(build_transpose(down.out_indices, down.out_shape, (3, 3, 3), (2, 2, 2), (1, 1, 1), (0, 1, 1)),
                         build_transpose(down.out_indices, down.out_shape, (3, 3, 3), (2, 2, 2), (1, 1, 1), (0, 1, 1),
                                         cpu_builder=False))


@pytest.mark.parametrize("kind", ["subm", "conv", "transpose"])
def test_narrow_output_layers_match_dense(kind):
    """Layers with few output channels (Omega's 1-channel head) take the multiply-first path: every input row
    times all offsets' weights in one GEMM, then a per-pair gather-add of the product rows. Same results."""
    import btc_model.sparse.conv as conv_module

    x = random_sparse(50, batch=2, per_sample=70, channels=16, dtype=torch.float64)
    if kind == "subm":
        layer, op = SubMConv3d(16, 1, 3, bias=True), lambda d, w, b: F.conv3d(d, w.permute(4, 3, 0, 1, 2), b, padding=1)
    elif kind == "conv":
        layer = SparseConv3d(16, 1, 3, 2, 1, bias=True)
        op = lambda d, w, b: F.conv3d(d, w.permute(4, 3, 0, 1, 2), b, stride=2, padding=1)
    else:
        layer = SparseConvTranspose3d(16, 1, 3, 2, 1, bias=True)
        op = lambda d, w, b: F.conv_transpose3d(d, w.permute(3, 4, 0, 1, 2), b, stride=2, padding=1)
    layer = init_layer(layer, 51).double()
    assert conv_module._multiply_first(layer.weight.reshape(27, 16, 1))
    check_against_dense(x, layer, op)


def test_decode_keys_inverts_flat_keys_in_key_order():
    shape = (3, 5, 7)
    indices = torch.tensor([[b, z, y, x] for b in range(2) for z in range(3) for y in range(5) for x in range(7)],
                           dtype=torch.int32)
    keys = flat_keys(indices, shape)
    assert torch.equal(keys, torch.arange(len(indices)))  # (b, z, y, x) order, dense, by hand
    assert torch.equal(decode_keys(keys, shape), indices)
