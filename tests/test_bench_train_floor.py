"""bench_train --floor's roofline counts: GemmTally's bytes and FLOPs for a SubM conv, a strided sparse conv, a
Conv2d and a Linear layer equal counts made by hand from their sites and shapes, forward, backward and under
no_grad; copy_rate measures a copy; floor_rows takes each stage's larger floor and sums them."""

from __future__ import annotations


import pytest
import torch
from torch import nn

from btc_model.sparse import SparseConv3d, SparseTensor, SubMConv3d
from btc_model.sparse import conv as conv_module
from conftest import benchmark


def bench_train():
    return benchmark("bench_train")


@pytest.fixture
def torch_pair_loop(monkeypatch):
    """The sparse convs' torch loop instead of the numba one: the tally counts the same pairs either way, and
    numba's first compile of its kernels takes seconds."""
    monkeypatch.setattr(conv_module, "_USE_DIRECT_KERNELS", False)


def sparse(sites: list[tuple[int, int, int]], channels: int, shape: tuple[int, int, int], grad: bool,
           dtype=torch.float32) -> SparseTensor:
    """A one-sample SparseTensor on `sites` with random features."""
    indices = torch.tensor([(0, *s) for s in sites], dtype=torch.int32)
    features = torch.randn(len(sites), channels, dtype=dtype, requires_grad=grad)
    return SparseTensor(features, indices, shape, 1)


def test_subm_on_isolated_sites_moves_only_its_centre_pairs(torch_pair_loop):
    """3 sites with no neighbour within a 3x3x3 window: the rulebook holds no pair, and the 3 implied centre
    pairs are all a SubM conv gathers and scatters."""
    torch.manual_seed(0)
    layer = SubMConv3d(3, 5, 3, bias=True)
    x = sparse([(0, 0, 0), (0, 4, 4), (4, 0, 4)], 3, (5, 5, 5), grad=True)
    tally = bench_train().GemmTally(layer)
    with tally, tally("psi"):
        layer(x).features.sum().backward()
    pairs, cin, cout = 3, 3, 5
    moved = 4 * (pairs * cin + pairs * cout + 27 * cin * cout + 3 * cout)
    assert tally.moved == {"psi": moved, "backward": 2 * moved}  # the weight's and the input's gradients
    assert tally.flops == {"psi": 2 * pairs * cin * cout, "backward": 2 * 2 * pairs * cin * cout}


def test_strided_sparse_conv_moves_its_pairs_and_outputs(torch_pair_loop):
    """Kernel 2, stride 2: the 2x2x2 block at the origin holds 2 of the sites, the block at (1, 1, 1) the
    third, so 3 pairs land on 2 output sites. The input needs no gradient, so the backward counts the
    weight's only; float64 features and weight move 8 bytes a number."""
    torch.manual_seed(0)
    layer = SparseConv3d(4, 6, 2, stride=2, bias=False).double()
    x = sparse([(0, 0, 0), (0, 1, 1), (3, 3, 3)], 4, (4, 4, 4), grad=False, dtype=torch.float64)
    tally = bench_train().GemmTally(layer)
    with tally, tally("omega"):
        out = layer(x)
        out.features.sum().backward()
    assert out.features.shape == (2, 6)
    pairs, outputs, cin, cout = 3, 2, 4, 6
    moved = 8 * (pairs * cin + pairs * cout + 8 * cin * cout + outputs * cout)
    assert tally.moved == {"omega": moved, "backward": moved}
    assert tally.flops == {"omega": 2 * pairs * cin * cout, "backward": 2 * pairs * cin * cout}


class Dense(nn.Module):
    """A Conv2d in stage "bev" and a Linear layer in stage "roi"."""

    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 8, 3, padding=1)
        self.head = nn.Linear(8 * 10 * 12, 5)

    def forward(self, x, timer):
        with timer("bev"):
            x = self.conv(x)
        with timer("roi"):
            return self.head(x.flatten(1))


def test_conv2d_and_linear_move_input_weight_and_output_once():
    torch.manual_seed(0)
    model = Dense()
    x = torch.randn(2, 3, 10, 12)  # no gradient: the conv computes its weight's only
    tally = bench_train().GemmTally(model)
    with tally:
        model(x, tally).sum().backward()
    conv_moved = 4 * (2 * 3 * 10 * 12 + 8 * 3 * 9 + 2 * 8 * 10 * 12)
    head_moved = 4 * (2 * 960 + 960 * 5 + 2 * 5)
    assert tally.moved == {"bev": conv_moved, "roi": head_moved, "backward": conv_moved + 2 * head_moved}
    conv_flops, head_flops = 2 * (2 * 8 * 10 * 12) * (3 * 9), 2 * (2 * 5) * 960
    assert tally.flops == {"bev": conv_flops, "roi": head_flops, "backward": conv_flops + 2 * head_flops}


def test_inference_counts_no_backward():
    """Under no_grad the parameters still require a gradient, but none is computed, so none is counted."""
    torch.manual_seed(0)
    model = Dense()
    tally = bench_train().GemmTally(model)
    with tally, torch.no_grad():
        model(torch.randn(2, 3, 10, 12, requires_grad=True), tally)
    assert set(tally.moved) == set(tally.flops) == {"bev", "roi"}


def test_copy_rate_is_a_bandwidth():
    """Bytes per second of a 4 MB copy: between 100 MB/s and 10 TB/s on any CPU this runs on."""
    rate = bench_train().copy_rate(repeats=3, numbers=1 << 20)
    assert 1e8 < rate < 1e13


def test_floor_rows_take_the_larger_floor_and_sum_the_stages():
    bt = bench_train()
    run = bt.FloorRun(seconds={"data": 1.0, "bev": 3.0, "psi": 2.0},
                      flops={"bev": 20.0, "psi": 2.0}, moved={"bev": 5.0, "psi": 40.0}, bev_flops=(20.0, 10.0))
    rows = {r[0]: r for r in bt.floor_rows(run, ("data", "bev", "psi"), rate=10.0, bandwidth=20.0)}
    assert rows["data"] == ("data", 0.0, 0.0, 0.0, 0.0, 0.0, "-", 1.0, None)
    assert rows["bev"] == ("bev", 20.0, 2.0, 5.0, 0.25, 2.0, "arith", 3.0, 1.5)
    assert rows["psi"] == ("psi", 2.0, 0.2, 40.0, 2.0, 2.0, "traffic", 2.0, 1.0)
    assert rows["total"] == ("total", 22.0, pytest.approx(2.2), 45.0, 2.25, 4.0, "mixed", 6.0, 1.5)
    one_bound = bt.floor_rows(run, ("data", "bev", "psi"), rate=1.0, bandwidth=1e3)[-1]
    assert one_bound[5:7] == (22.0, "arith")
