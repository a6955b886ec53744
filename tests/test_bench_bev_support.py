"""bench_bev_support's masked BEV forward (each 3x3 conv computed only off the map's constant) equals the dense
network's in evaluation, at every layer masked and in the hybrid; in training it is refused."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from btc_model.bev import BEVBackbone
from conftest import assert_usage_error, benchmark

REPO = Path(__file__).resolve().parents[1]


def bench():
    return benchmark("bench_bev_support")


def test_masked_forward_equals_the_dense_network():
    module = bench()
    torch.manual_seed(0)
    bev = BEVBackbone(6, (2, 1), (1, 2), (8, 8), (1, 2), (4, 4))
    module.randomize_batch_norm(bev)
    bev.eval()
    x = torch.zeros(2, 6, 48, 40)
    x[0, :, 2, 3] = torch.randn(6)
    x[0, :, 30:33, 10:14] = torch.randn(6, 3, 4)
    x[1, :, 20, 0] = torch.randn(6)
    with torch.no_grad():
        dense = bev(x)
    for dense_above in (1.0, 0.3, 0.0):  # masked everywhere, hybrid, dense everywhere
        got = module.masked_bev_forward(bev, x, dense_above)
        assert got.shape == dense.shape
        torch.testing.assert_close(got, dense, rtol=1e-5, atol=1e-5)
    assert (dense - dense[0, :, 40, 20][None, :, None, None]).abs().amax() > 0.1  # the map is not all constant


def test_masked_forward_refuses_training_mode():
    bev = BEVBackbone(6, (1,), (1,), (8,), (1,), (4,))
    with pytest.raises(ValueError, match="put the network in eval"):
        bench().masked_bev_forward(bev.train(), torch.zeros(1, 6, 8, 8))


def test_bad_arguments_stop_with_one_line(tmp_path, monkeypatch, capsys):
    """An out-of-range --dense-above or --repeats, or no KITTI sample, stops before any work with argparse's error
    line, writing nothing. (The script's main in this process: what a subprocess would add is torch's import.)"""
    monkeypatch.chdir(tmp_path)
    for extra, message in ((["--dense-above", "1.5"], "--dense-above in [0, 1]"),
                           (["--repeats", "0"], "--repeats must be at least 1"),
                           (["--kitti", str(tmp_path / "none")], "needs the KITTI sample")):
        if "--kitti" not in extra and not (REPO.parent / "shared" / "kitti_sample" / "ImageSets").is_dir():
            continue  # the sample is checked first
        assert_usage_error(bench().main, ["bench_bev_support.py", *extra], message, monkeypatch, capsys)
    assert list(tmp_path.iterdir()) == []
