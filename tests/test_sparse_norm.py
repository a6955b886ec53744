"""The fused BatchNorm1d + ReLU of the CPU engine against the two torch modules it replaces."""

from __future__ import annotations

import copy

import pytest
import torch
from torch import nn

from btc_model.sparse import SparseSequential, SparseTensor, SubMConv3d
from btc_model.sparse import norm as norm_module
from btc_model.sparse.norm import batch_norm_relu

VARIANTS = {
    "default": {},
    "no affine": {"affine": False},
    "cumulative momentum": {"momentum": None},
    "no running stats": {"track_running_stats": False},
}


def make_norm(channels: int, dtype: torch.dtype, training: bool, seed: int, **options) -> nn.BatchNorm1d:
    norm = nn.BatchNorm1d(channels, eps=1e-3, **{"momentum": 0.01, **options}).to(dtype)
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        if norm.affine:
            norm.weight.copy_(torch.rand(channels, generator=g, dtype=dtype) + 0.5)
            norm.bias.copy_(torch.rand(channels, generator=g, dtype=dtype) - 0.5)
        if norm.running_mean is not None:
            norm.running_mean.copy_(torch.rand(channels, generator=g, dtype=dtype) * 2 - 1)
            norm.running_var.copy_(torch.rand(channels, generator=g, dtype=dtype) + 0.5)
    return norm.train(training)


def compare(norm: nn.BatchNorm1d, x: torch.Tensor, rtol: float, atol: float) -> None:
    """Output, input gradient, parameter gradients and running statistics of the fused op vs relu(norm(x))."""
    norm.zero_grad(set_to_none=True)
    reference = copy.deepcopy(norm)
    x_fused = x.clone().requires_grad_(True)
    x_ref = x.clone().requires_grad_(True)
    probe = torch.randn(x.shape, generator=torch.Generator().manual_seed(3), dtype=x.dtype)
    out = batch_norm_relu(x_fused, norm)
    out_ref = torch.relu(reference(x_ref))
    (out * probe).sum().backward()
    (out_ref * probe).sum().backward()
    torch.testing.assert_close(out, out_ref, rtol=rtol, atol=atol)
    torch.testing.assert_close(x_fused.grad, x_ref.grad, rtol=rtol, atol=atol)
    if norm.affine:
        torch.testing.assert_close(norm.weight.grad, reference.weight.grad, rtol=rtol, atol=atol * x.shape[0])
        torch.testing.assert_close(norm.bias.grad, reference.bias.grad, rtol=rtol, atol=atol * x.shape[0])
    if norm.track_running_stats:
        torch.testing.assert_close(norm.running_mean, reference.running_mean, rtol=rtol, atol=atol)
        torch.testing.assert_close(norm.running_var, reference.running_var, rtol=rtol, atol=atol)
        assert int(norm.num_batches_tracked) == int(reference.num_batches_tracked)


@pytest.mark.parametrize("variant", list(VARIANTS))
@pytest.mark.parametrize("training", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_fused_equals_modules(variant, training, dtype):
    norm = make_norm(8, dtype, training, seed=1, **VARIANTS[variant])
    x = torch.randn(300, 8, generator=torch.Generator().manual_seed(2), dtype=dtype) * 3 + 5  # offset data
    tol = (1e-5, 1e-5) if dtype == torch.float32 else (1e-10, 1e-12)
    for _ in range(2):  # the second call sees the running statistics the first one updated
        compare(norm, x, *tol)


def test_two_thread_halves_equal_one_pass(monkeypatch):
    """The row halves on two threads (statistics summed over both) give the one-thread results."""
    x = torch.randn(500, 6, generator=torch.Generator().manual_seed(4), dtype=torch.float64) * 2 - 1
    threads = torch.get_num_threads()
    try:
        for training in (True, False):
            monkeypatch.setattr(norm_module, "_MIN_NUMBERS_TO_SPLIT", 0)
            torch.set_num_threads(2)
            compare(make_norm(6, torch.float64, training, seed=5), x, 1e-10, 1e-12)
            assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(threads)


def test_gradcheck_float64():
    """Analytic gradients against finite differences, batch statistics and running statistics."""
    for training in (True, False):
        norm = make_norm(3, torch.float64, training, seed=6, track_running_stats=not training)
        x = torch.randn(7, 3, generator=torch.Generator().manual_seed(7), dtype=torch.float64).requires_grad_(True)
        assert torch.autograd.gradcheck(lambda inp, w, b: batch_norm_relu(inp, norm), (x, norm.weight, norm.bias))


def test_variance_without_cancellation():
    """A common offset of 1e8 against a spread of 1e-2: sum(x^2) / n - mean^2 would lose the variance entirely
    in float64 (1e16 against 1e-4); the shifted sums keep it."""
    norm = make_norm(2, torch.float64, True, seed=8)
    x = 1e8 + 1e-2 * torch.randn(1000, 2, generator=torch.Generator().manual_seed(9), dtype=torch.float64)
    compare(norm, x, 1e-5, 1e-5)


def test_single_row_in_training_fails_like_the_module():
    with pytest.raises(ValueError, match="more than 1 value per channel"):
        batch_norm_relu(torch.ones(1, 4), nn.BatchNorm1d(4))
    eval_norm = nn.BatchNorm1d(4).eval()
    torch.testing.assert_close(batch_norm_relu(torch.ones(1, 4), eval_norm), torch.relu(eval_norm(torch.ones(1, 4))))


def test_sparse_sequential_fuses_norm_then_relu(monkeypatch):
    """SparseSequential runs BatchNorm1d -> ReLU through the fused op and gives what the modules give; a lone
    BatchNorm1d (not followed by ReLU) still runs as a module."""
    calls = []
    fused = norm_module.batch_norm_relu

    def counting(features, norm):
        calls.append(norm)
        return fused(features, norm)

    import btc_model.sparse.conv as conv_module

    monkeypatch.setattr(conv_module, "batch_norm_relu", counting)
    g = torch.Generator().manual_seed(10)
    flat = torch.randperm(6 * 7 * 8, generator=g)[:60].sort().values
    coords = torch.stack([torch.zeros_like(flat), flat // 56, flat % 56 // 8, flat % 8], 1).int()
    x = SparseTensor(torch.randn(60, 3, generator=g), coords, (6, 7, 8), 1)
    net = SparseSequential(SubMConv3d(3, 4, 3, bias=False), nn.BatchNorm1d(4), nn.ReLU(),
                           SubMConv3d(4, 4, 3, bias=False), nn.BatchNorm1d(4))
    reference = copy.deepcopy(net)
    out = net(x)
    assert calls == [net[1]]
    ref = x
    for module in reference:
        ref = module(ref) if isinstance(module, SubMConv3d) else ref.replace_feature(module(ref.features))
    torch.testing.assert_close(out.features, ref.features, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(net[1].running_var, reference[1].running_var)
