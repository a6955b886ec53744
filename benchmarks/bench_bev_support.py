"""What computing the BEV network only off its per-channel constant would save at inference, on real frames.

    python benchmarks/bench_bev_support.py [--threads 2] [--repeats 3] [--dense-above 0.5] [--kitti DIR]

Far from Psi's sites and from the border, each of the BEV network's outputs is one value per channel
(bench_train.bev_support gives the cells where it is not). In evaluation, batch norm is an affine map per
channel, so a 3x3 conv + BN + ReLU can be computed at those cells only: gather their 3x3 windows from the
map (cells-by-channels layout), one GEMM, the folded BN and ReLU, and the constant everywhere else.
masked_bev_forward does that, and with --dense-above F runs a layer densely (oneDNN's conv) where more than F
of its output cells would have to be computed. The deblocks (1x1 and transposed 2x2) run densely either way.

For each frame of the sample's val split (untrained paper-size Car model, seed 0, BN statistics drawn at
random so that the constant is not zero), it prints the BEV input's active share, the masked forward's
largest relative difference from the dense one, and the seconds (best of --repeats) of the dense network, the
masked one at every layer and the hybrid, with the ratios to dense measured in the same run.
This is a measurement of an idea, not a product path: btc_model runs the dense network.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import Tensor, nn

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from best_time import best_seconds
from bench_train import bev_support

from btc_model.bev import BEVBackbone
from btc_model.config import load_config
from btc_model.data.collate import collate
from btc_model.data.dataset import DataSources
from btc_model.detector import BtcDet
from btc_model.train import dataset_from_config
from btc_prep.gtdb import build_gtdb


def _masked_conv_bn_relu(conv: nn.Conv2d, bn: nn.BatchNorm2d, cells: Tensor, background: Tensor,
                         mask: Tensor) -> tuple[Tensor, Tensor]:
    """(output map in (B, H', W', C') layout, its constant) of a padded 3x3 conv + eval BN + ReLU, computed at
    the mask's cells; cells is the input map in (B, H, W, C) layout and background its constant."""
    b, h, w, c = cells.shape
    stride = conv.stride[0]
    out_h, out_w = mask.shape[1:]
    padded = F.pad(cells, (0, 0, 1, 1, 1, 1)).reshape(-1, c)
    n, i, j = mask.nonzero(as_tuple=True)
    corner = (n * (h + 2) + i * stride) * (w + 2) + j * stride
    window = torch.tensor([dy * (w + 2) + dx for dy in range(3) for dx in range(3)])
    patches = padded.index_select(0, (corner[:, None] + window).reshape(-1)).reshape(-1, 9 * c)
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    shift = bn.bias - bn.running_mean * scale
    values = torch.relu_((patches @ conv.weight.permute(2, 3, 1, 0).reshape(9 * c, -1)).mul_(scale).add_(shift))
    constant = torch.relu(conv.weight.sum((2, 3)) @ background * scale + shift)
    out = constant.expand(b * out_h * out_w, -1).contiguous()
    out.index_copy_(0, (n * out_h + i) * out_w + j, values)
    return out.view(b, out_h, out_w, -1), constant


@torch.no_grad()
def masked_bev_forward(bev: BEVBackbone, features: Tensor, dense_above: float = 1.0) -> Tensor:
    """BEVBackbone.forward in evaluation, each 3x3 conv computed only off the map's constant (densely where
    more than dense_above of its output cells are off it)."""
    if bev.training:
        raise ValueError("masked_bev_forward folds batch norm's running statistics: put the network in eval()")
    masks = {conv: mask > 0 for conv, mask in bev_support(bev, features)}
    x, background, outs = features, features.new_zeros(features.shape[1]), []
    for block, deblock in zip(bev.blocks, bev.deblocks):
        layers = list(block)
        for conv, bn in zip(layers[0::3], layers[1::3]):
            mask = masks[conv]
            if mask.float().mean() > dense_above:
                x = F.relu(bn(conv(x.contiguous())))
                background = F.relu(bn((conv.weight.sum((2, 3)) @ background)[None, :, None, None]))[0, :, 0, 0]
            else:
                cells, background = _masked_conv_bn_relu(conv, bn, x.permute(0, 2, 3, 1).contiguous(),
                                                         background, mask)
                x = cells.permute(0, 3, 1, 2)
        outs.append(deblock(x.contiguous()))
    return torch.cat(outs, dim=1)


def randomize_batch_norm(bev: BEVBackbone, seed: int = 0) -> None:
    """Running statistics and affine terms away from their (0, 1) start, so that the constant is not zero."""
    generator = torch.Generator().manual_seed(seed)
    for m in bev.modules():
        if isinstance(m, nn.BatchNorm2d):
            for tensor, lo, hi in ((m.running_mean, -0.5, 0.5), (m.running_var, 0.5, 2.0), (m.weight, 0.5, 2.0),
                                   (m.bias, -0.5, 0.5)):
                tensor.data.copy_(torch.rand(tensor.shape, generator=generator) * (hi - lo) + lo)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(REPO / "btc_model" / "configs" / "kitti_car.toml"))
    parser.add_argument("--kitti", default=str(REPO.parent / "shared" / "kitti_sample"))
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--dense-above", type=float, default=0.5,
                        help="the hybrid runs a layer densely where more than this share of its cells is off the constant")
    args = parser.parse_args()
    kitti = Path(args.kitti)
    if not (kitti / "ImageSets" / "val.txt").is_file():
        parser.error(f"needs the KITTI sample, none at {kitti} (give --kitti)")
    if args.threads < 1 or args.repeats < 1 or not 0.0 <= args.dense_above <= 1.0:
        parser.error("--threads and --repeats must be at least 1, --dense-above in [0, 1]")
    torch.set_num_threads(args.threads)
    config = load_config(args.config)
    torch.manual_seed(0)
    model = BtcDet(config).eval()
    randomize_batch_norm(model.bev)
    seen: list[Tensor] = []
    model.bev.register_forward_pre_hook(lambda module, inputs: seen.append(inputs[0]))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        build_gtdb(kitti, "val", Path(tmp))
        dataset = dataset_from_config(config, DataSources(kitti, Path(tmp), "val"), training=False)
        for index, frame in enumerate(dataset.frame_ids()):
            seen.clear()
            with torch.no_grad():
                model(collate([dataset[index]]))
                x = seen[0]
                dense = model.bev(x)
                error = float((masked_bev_forward(model.bev, x) - dense).abs().max() / dense.abs().max())
                seconds = [best_seconds(fn, args.repeats, warmup=1) for fn in (
                    lambda: model.bev(x), lambda: masked_bev_forward(model.bev, x),
                    lambda: masked_bev_forward(model.bev, x, args.dense_above))]
            rows.append((frame, float((x != 0).any(dim=1).float().mean()), error, *seconds))
    print(f"BEV network at inference, {Path(args.config).name}, {args.threads} threads, best of {args.repeats}; "
          f"hybrid: dense above {args.dense_above:.0%} of a layer's cells")
    print(f"{'frame':<8}{'active':>8}{'rel diff':>10}{'dense s':>9}{'masked s':>10}{'ratio':>7}{'hybrid s':>10}"
          f"{'ratio':>7}")
    for frame, active, error, dense_s, masked_s, hybrid_s in rows:
        print(f"{frame:<8}{active:>8.3f}{error:>10.1e}{dense_s:>9.3f}{masked_s:>10.3f}{masked_s / dense_s:>7.2f}"
              f"{hybrid_s:>10.3f}{hybrid_s / dense_s:>7.2f}")
    totals = [sum(r[k] for r in rows) for k in (3, 4, 5)]
    print(f"{'all':<8}{'':>8}{max(r[2] for r in rows):>10.1e}{totals[0]:>9.3f}{totals[1]:>10.3f}"
          f"{totals[1] / totals[0]:>7.2f}{totals[2]:>10.3f}{totals[2] / totals[0]:>7.2f}")


if __name__ == "__main__":
    main()
