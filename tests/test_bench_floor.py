"""bench_train --floor's GEMM tally: the dense layers' FLOPs, forward and backward, equal torch's own
FlopCounterMode on the same layers, and a sparse conv's equal a brute-force count of its pairs."""

from __future__ import annotations

import itertools
from pathlib import Path

import torch
from torch import nn
from torch.utils.flop_counter import FlopCounterMode

from btc_model.sparse import SparseConv3d, SparseTensor, SubMConv3d
from conftest import assert_usage_error, benchmark

REPO = Path(__file__).resolve().parents[1]


def bench_train():
    return benchmark("bench_train")


class Dense(nn.Module):
    def __init__(self):
        super().__init__()
        self.first = nn.Conv2d(3, 8, 3, padding=1, bias=False)
        self.down = nn.Conv2d(8, 8, 3, stride=2, padding=1)
        self.up = nn.ConvTranspose2d(8, 4, 2, stride=2, bias=False)
        self.head = nn.Linear(4 * 10 * 12, 5)

    def forward(self, x, timer):
        with timer("bev"):
            x = self.up(self.down(self.first(x)))
        with timer("roi"):
            return self.head(x.flatten(1))


def test_dense_flops_equal_torch_flop_counter():
    torch.manual_seed(0)
    model = Dense()
    x = torch.randn(2, 3, 10, 12)  # no gradient: the first conv computes its weight's only
    with FlopCounterMode(display=False) as reference:
        model(x, bench_train().StageTimer()).sum().backward()
    tally = bench_train().GemmTally(model)
    with tally:
        model(x, tally).sum().backward()
    assert sum(tally.flops.values()) == reference.get_total_flops()
    # 2 FLOPs per multiply-add: outputs x (C_in x kernel) for the convs, inputs x (C_out x kernel) transposed.
    first, down, up = 2 * 8 * 10 * 12 * (3 * 9), 2 * 8 * 5 * 6 * (8 * 9), 2 * 8 * 5 * 6 * (4 * 4)
    assert tally.flops["bev"] == 2 * (first + down + up)
    assert tally.flops["roi"] == 2 * (2 * 5) * 480
    assert tally.flops["backward"] == 2 * (first + 2 * down + 2 * up + 2 * 2 * 5 * 480)


def brute_force_pairs(sites: list[tuple[int, int, int]], kernel: int, stride: int, padding: int,
                      shape: tuple[int, int, int], subm: bool) -> int:
    """(input site, output site, offset) triples of a conv on these sites, counted cell by cell."""
    active = set(sites)
    if subm:
        return sum((z + dz, y + dy, x + dx) in active
                   for z, y, x in sites for dz, dy, dx in itertools.product(range(-1, 2), repeat=3))
    out_shape = [(n + 2 * padding - kernel) // stride + 1 for n in shape]
    return sum((o[0] * stride - padding + k[0], o[1] * stride - padding + k[1], o[2] * stride - padding + k[2])
               in active for o in itertools.product(*map(range, out_shape))
               for k in itertools.product(range(kernel), repeat=3))


def test_sparse_conv_flops_equal_brute_force_pairs():
    torch.manual_seed(0)
    shape = (4, 5, 6)
    sites = [(0, 0, 0), (0, 0, 1), (1, 1, 1), (3, 4, 5), (2, 2, 2), (2, 3, 2)]
    indices = torch.tensor([(0, *s) for s in sites], dtype=torch.int32)
    x = SparseTensor(torch.randn(len(sites), 3, requires_grad=True), indices, shape, 1)
    subm, strided = SubMConv3d(3, 4, 3, bias=False), SparseConv3d(4, 2, 3, stride=2, padding=1, bias=False)
    tally = bench_train().GemmTally(nn.ModuleList([subm, strided]))
    with tally, tally("psi"):
        strided(subm(x))
    subm_rows = brute_force_pairs(sites, 3, 1, 1, shape, subm=True)
    strided_rows = brute_force_pairs(sites, 3, 2, 1, shape, subm=False)
    assert tally.flops["psi"] == 2 * (subm_rows * 3 * 4 + strided_rows * 4 * 2)
    assert tally.flops["backward"] == 2 * tally.flops["psi"]  # both need their input's and weight's gradients


def test_floor_refusals_name_the_problem(tmp_path, monkeypatch, capsys):
    """--floor with --against, or without the KITTI sample, stops before any work with argparse's error line.
    (The script's main in this process: what a subprocess would add is torch's import.)"""
    monkeypatch.chdir(tmp_path)
    for extra, message in ((["--against", str(tmp_path)], "--floor measures this tree only"),
                           (["--kitti", str(tmp_path / "none")], "--floor needs the KITTI sample")):
        assert_usage_error(bench_train().main, ["bench_train.py", "--floor", *extra], message, monkeypatch, capsys)
    assert list(tmp_path.iterdir()) == []


def test_bev_support_is_where_the_network_leaves_its_constant():
    """bev_support's masks equal, conv by conv, the cells where the real BEV network's output differs from its
    value far from every input site and from the border: in training (batch statistics) and in evaluation
    (running statistics), on a map whose input is zero but for a few cells near one corner and one edge. A
    stride-s transposed conv turns the constant into a pattern of period s, so its cells are compared with the
    far cell of the same phase."""
    from btc_model.bev import BEVBackbone

    torch.manual_seed(0)
    bev = BEVBackbone(6, (2, 1), (1, 2), (8, 8), (1, 2), (4, 4))
    for m in bev.modules():
        if isinstance(m, nn.BatchNorm2d):  # non-trivial statistics and affine terms
            m.running_mean.uniform_(-1, 1)
            m.running_var.uniform_(0.5, 2)
            nn.init.uniform_(m.weight, 0.5, 2)
            nn.init.uniform_(m.bias, -1, 1)
    h, w = 48, 40
    x = torch.zeros(2, 6, h, w)
    x[0, :, 2, 3] = torch.randn(6)
    x[0, 1, 3, 3] = 1.5
    x[1, :, 20, 0] = torch.randn(6)
    support = bench_train().bev_support(bev, x)
    for training in (True, False):
        bev.train(training)
        outputs = {}
        hooks = [conv.register_forward_hook(lambda m, i, o: outputs.__setitem__(m, o.detach()))
                 for conv, _ in support]
        with torch.no_grad():
            bev(x)
        for hook in hooks:
            hook.remove()
        for conv, mask in support:
            out = outputs[conv]
            period = conv.stride[0] if isinstance(conv, nn.ConvTranspose2d) else 1
            rows, cols = out.shape[2] // period, out.shape[3] // period
            r, c = period * (rows * 3 // 4), period * (cols // 2)  # no site, no border nearby
            assert not mask[0, r:r + period, c:c + period].any()
            far = out[0, :, r:r + period, c:c + period].repeat(1, rows, cols)
            differs = (out - far).abs().amax(dim=1) > 1e-5
            assert torch.equal(differs, mask.bool()), (conv, training)
    masks = [mask.mean() for _, mask in support]
    assert 0 < masks[0] < masks[1] < masks[2] < 1  # it grows from the sites and, after the first BN, the border


def test_bev_support_flops_count_the_dense_network_and_its_support():
    from btc_model.bev import BEVBackbone

    bev = BEVBackbone(6, (1, 1), (1, 2), (8, 8), (1, 2), (4, 4))
    x = torch.zeros(1, 6, 8, 8)
    dense, support = bench_train().bev_support_flops(bev, x)
    # hand count: 3x3 convs 6->8 and 8->8 at 8x8, 8->8 twice at 4x4; 1x1 8->4 at 8x8; 2x2 stride-2 8->4 to 8x8
    assert dense == 2 * (64 * 8 * 6 * 9 + 64 * 8 * 8 * 9 + 2 * 16 * 8 * 8 * 9 + 64 * 4 * 8 + 64 * 4 * 8)
    # zero input: only the border is non-constant, from the second conv on (a ring of 28 cells at 8x8, the
    # 4x4 map's 12 of 16, then 16 of 16; the deblocks follow their inputs)
    assert support == 2 * (28 * 8 * 8 * 9 + 12 * 8 * 8 * 9 + 16 * 8 * 8 * 9 + 28 * 4 * 8 + 64 * 4 * 8)


def test_every_pair_conv_call_is_one_the_tally_sees():
    """GemmTally replaces btc_model.sparse.conv's module-level pair_conv. A call through a name imported into
    another module would bypass it and the floor would silently undercount, so only conv.py calls it by its
    bare name (a call through the module attribute, sparse_conv.pair_conv, is seen)."""
    import ast

    callers = [path.relative_to(REPO).as_posix() for path in sorted((REPO / "btc_model").rglob("*.py"))
               for node in ast.walk(ast.parse(path.read_text()))
               if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "pair_conv"]
    assert callers and set(callers) == {"btc_model/sparse/conv.py"}
