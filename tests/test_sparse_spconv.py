"""Equality with spconv 2.x where it is installed (it is never a dependency; skipped otherwise).

spconv's CPU build is only correct at one torch thread and its backward needs its CUDA stream lookup
patched out on a CPU-only torch, so these tests run at one thread with that patch. They also pin down the
weight-layout conversion against the library that defines it.
"""

from __future__ import annotations

import pytest
import torch

from btc_model.sparse import (
    SparseConv3d,
    SparseConvTranspose3d,
    SparseInverseConv3d,
    SparseMaxPool3d,
    SparseTensor,
    SubMConv3d,
    weight_to_spconv2,
)
from btc_model.sparse.spconv_compat import spconv_forward

sp = pytest.importorskip("spconv.pytorch", reason="spconv not installed (optional reference)")
SHAPE = (6, 7, 8)


@pytest.fixture(autouse=True)
def one_thread_and_patched_stream(monkeypatch):
    import spconv.pytorch.ops as sp_ops

    monkeypatch.setattr(sp_ops, "get_current_stream", lambda: 0)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def random_input(seed: int, channels: int = 3) -> SparseTensor:
    g = torch.Generator().manual_seed(seed)
    volume = SHAPE[0] * SHAPE[1] * SHAPE[2]
    rows = []
    for b in range(2):
        flat = torch.randperm(volume, generator=g)[:60]
        z, rest = flat // (SHAPE[1] * SHAPE[2]), flat % (SHAPE[1] * SHAPE[2])
        rows.append(torch.stack([torch.full_like(flat, b), z, rest // SHAPE[2], rest % SHAPE[2]], 1))
    coords = torch.cat(rows)
    return SparseTensor.from_voxels(torch.randn(len(coords), channels, generator=g), coords, SHAPE, 2)


def by_site(indices: torch.Tensor, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    i = indices.long()
    order = torch.argsort(((i[:, 0] * 64 + i[:, 1]) * 64 + i[:, 2]) * 64 + i[:, 3])
    return i[order], feats[order]


def run_both(layer, ref, x: SparseTensor):
    fa = x.features.clone().requires_grad_()
    fb = x.features.clone().requires_grad_()
    a = layer(x.replace_feature(fa))
    b = ref(sp.SparseConvTensor(fb, x.indices.contiguous(), list(SHAPE), x.batch_size))
    ia, va = by_site(a.indices, a.features)
    ib, vb = by_site(b.indices, b.features)
    assert torch.equal(ia, ib)
    torch.testing.assert_close(va, vb, rtol=1e-5, atol=1e-5)
    probe = torch.randn(va.shape, generator=torch.Generator().manual_seed(3))
    (va * probe).sum().backward()
    (vb * probe).sum().backward()
    torch.testing.assert_close(fa.grad, fb.grad, rtol=1e-5, atol=1e-5)
    return a, b


@pytest.mark.parametrize("kind", ["subm", "conv", "conv_anisotropic", "transpose"])
def test_layers_equal_spconv(kind):
    x = random_input(1)
    if kind == "subm":
        ours, ref = SubMConv3d(3, 4, 3, bias=False), sp.SubMConv3d(3, 4, 3, bias=False)
    elif kind == "conv":
        ours, ref = SparseConv3d(3, 4, 3, 2, 1, bias=False), sp.SparseConv3d(3, 4, 3, 2, 1, bias=False)
    elif kind == "conv_anisotropic":
        ours = SparseConv3d(3, 4, (3, 1, 1), (2, 1, 1), (0, 1, 1), bias=False)
        ref = sp.SparseConv3d(3, 4, (3, 1, 1), (2, 1, 1), (0, 1, 1), bias=False)
    else:
        ours, ref = SparseConvTranspose3d(3, 4, 3, 2, 1, bias=False), sp.SparseConvTranspose3d(3, 4, 3, 2, 1, bias=False)
    with torch.no_grad():
        ref.weight.copy_(weight_to_spconv2(ours.weight))
    run_both(ours, ref, x)
    torch.testing.assert_close(weight_to_spconv2(ours.weight.grad), ref.weight.grad, rtol=1e-5, atol=1e-5)


def test_inverse_conv_and_maxpool_equal_spconv():
    x = random_input(2)
    down = SparseConv3d(3, 4, 3, 2, 1, bias=False, indice_key="d")
    inv = SparseInverseConv3d(4, 2, 3, indice_key="d", bias=False)
    sp_down = sp.SparseConv3d(3, 4, 3, 2, 1, bias=False, indice_key="d")
    sp_inv = sp.SparseInverseConv3d(4, 2, 3, indice_key="d", bias=False)
    with torch.no_grad():
        sp_down.weight.copy_(weight_to_spconv2(down.weight))
        sp_inv.weight.copy_(weight_to_spconv2(inv.weight))
    run_both(lambda t: inv(down(t)), lambda t: sp_inv(sp_down(t)), x)
    # spconv's max-pool starts from 0 (it assumes post-ReLU inputs); ours takes the max over the active inputs
    # (dense max_pool3d with inactive = -inf). They agree on non-negative features, and only there.
    run_both(SparseMaxPool3d(3, 2, 1), sp.SparseMaxPool3d(3, 2, 1), x.replace_feature(x.features.abs()))


def test_spconv_backend_adapter_matches_torch_engine():
    """The GPU backend's adapter code, exercised on CPU at one thread (it only dispatches there on CUDA)."""
    x = random_input(4)
    for layer in (SubMConv3d(3, 4, 3, bias=True, indice_key="s"), SparseConv3d(3, 4, 3, 2, 1, bias=True),
                  SparseConvTranspose3d(3, 4, 3, 2, 1, bias=True)):
        a = layer(x)
        b = spconv_forward(layer, SparseTensor(x.features, x.indices, SHAPE, 2))
        ia, va = by_site(a.indices, a.features)
        ib, vb = by_site(b.indices, b.features)
        assert torch.equal(ia, ib)
        torch.testing.assert_close(va, vb, rtol=1e-5, atol=1e-5)
        assert "_spconv_module" not in dict(layer.named_modules())  # borrowed weight, not a registered child
