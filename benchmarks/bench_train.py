"""Seconds per stage of one training iteration and one inference of a config (default: the paper's KITTI Car
config) on a full-size real KITTI frame and on a synthetic one.

    python benchmarks/bench_train.py [--config kitti_car] [--threads 2] [--repeats 3] [--floor] [--against DIR]
    python benchmarks/bench_train.py --syncs [--frame 000008]

Stages: data (load, GT sampling, augmentation, labels, voxels, collate), omega, fusion, psi, bev, rpn,
proposals (decode + rotated NMS), roi (sampling in training, f_geo, pooling, refinement), loss, backward
(training) and detect (final score threshold + per-class NMS, inference). Best of --repeats after one warm-up.
Targets: an inference <= 1.5 s per frame on 2 cores; a training step <= 3 s.

--floor adds the roofline floor of one training step and of one inference of the KITTI frame (model.eval(),
no gradients), each tallied while it runs (GemmTally) and printed as its own table, per stage and in total:
- the arithmetic floor: the multiply-adds (2 FLOPs each) of every dense conv, linear layer and sparse-conv
  pair product, divided by the best product rate (torch.mm or oneDNN's conv: gemm_rate);
- the traffic floor: the bytes those layers must at least read and write once, divided by the best copy
  bandwidth (dst.copy_(src) of a 256 MB float32 tensor, read plus write: copy_rate). A sparse conv moves its
  input features gathered once per rulebook pair (SubM's implied centre pairs included), its output features
  scattered once per pair, its weight, and its output written once; a dense conv, transposed conv or linear
  layer its input, its weight and its output once each. Sizes come from the tensors' element sizes;
- in training, the backward: both counts again for each gradient a layer needs (its weight's, its input's
  when the input needs one).
Both rates are measured in the same process, before and after the runs, the best kept. A stage's floor is the
larger of its two (the "bound" column says which); the total's floor is the sum of the stages' floors (they
run one after the other). Measured seconds are those of the tallied run itself, since a training step's GT
sampling and augmentation make each step's work differ. A floor is what the stage would cost if everything
but these layers were free and each ran at the better of the two rates; a target below it cannot be met at
that precision. Data that stays in cache from one layer to the next moves faster than the copy bandwidth, so
the traffic floor holds for work that streams through memory. Each table also counts how much of the BEV
network's arithmetic makes cells that equal the map's per-channel constant (far from every site and from the
border: bev_support), and what the floor would be were only the rest computed.

--syncs counts, instead of timing, the host-device synchronisations a GPU would wait on
(btc_model/sync_count.py) in one training step on a batch of two KITTI frames (--frame and the split's next
one: forward, loss, backward and the loss values read once) and one inference of --frame (forward and
detect), run on CPU on the ops a CUDA run takes; it prints them by op and by calling line, and whether the
targets (<= 100 per training step, <= 40 per inference) are met.

--against DIR also times a baseline checkout DIR (say, a copy of the tree before a change) in subprocesses
that run this script with DIR's btc_model first on the path, alternating with this tree's runs --rounds
times, and prints each stage's best seconds of both and the ratio new / baseline: on a shared machine only
such same-run ratios mean much.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from btc_model.bev import BEVBackbone
from btc_model.config import load_config
from btc_model.data.collate import collate
from btc_model.data.dataset import DataSources
from btc_model.detector import BtcDet
from btc_model.sparse import conv as sparse_conv
from btc_model.sync_count import SyncCounter, gpu_paths
from btc_model.timing import StageTimer
from btc_model.train import dataset_from_config
from btc_prep.gtdb import build_gtdb
from btc_prep.synth import write_dataset
from btc_prep.synth_scene import SynthConfig

REPO = Path(__file__).resolve().parents[1]
TRAIN_STAGES = ("data", "omega", "fusion", "psi", "bev", "rpn", "proposals", "roi", "loss", "backward")
INFER_STAGES = ("data", "omega", "fusion", "psi", "bev", "rpn", "proposals", "roi", "detect")


def train_step(model: BtcDet, dataset, index: int, timer: StageTimer | None = None) -> dict[str, float]:
    timer = StageTimer() if timer is None else timer
    model.train()
    with timer("data"):
        batch = collate([dataset[index]])
    output = model(batch, timer)
    with timer("loss"):
        losses = model.loss(output, batch)
    with timer("backward"):
        model.zero_grad(set_to_none=True)
        losses["total"].backward()
    return dict(timer.seconds)


@torch.no_grad()
def infer_step(model: BtcDet, dataset, index: int, timer: StageTimer | None = None) -> dict[str, float]:
    timer = StageTimer() if timer is None else timer
    model.eval()
    with timer("data"):
        batch = collate([dataset[index]])
    output = model(batch, timer)
    with timer("detect"):
        model.detect(output)
    return dict(timer.seconds)


class GemmTally(StageTimer):
    """A StageTimer that also adds up, per stage, the FLOPs (2 per multiply-add) of the GEMM-shaped work run
    inside it (flops) and the bytes that work must at least read and write once (moved: the module docstring's
    --floor paragraph). When autograd records the work, its gradients go to "backward": the same FLOPs and
    bytes once for the weight's, once more when the input needs a gradient (as autograd computes them). Biases
    are left out of the bytes: C_out numbers per layer."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.flops: dict[str, float] = {}
        self.moved: dict[str, float] = {}
        self._stages: list[str] = []
        self._model = model

    @contextlib.contextmanager
    def __call__(self, name: str):
        self._stages.append(name)
        try:
            with super().__call__(name):
                yield
        finally:
            self._stages.pop()

    def add(self, forward: float, moved: float, weight: Tensor, inputs: Tensor) -> None:
        """Adds one layer's forward FLOPs and bytes to the current stage, and its gradients' to "backward"."""
        stage = self._stages[-1] if self._stages else "other"
        self.flops[stage] = self.flops.get(stage, 0.0) + forward
        self.moved[stage] = self.moved.get(stage, 0.0) + moved
        # under no_grad (inference) the parameters still require a gradient, but none is computed
        grads = (int(weight.requires_grad) + int(inputs.requires_grad)) if torch.is_grad_enabled() else 0
        if grads:
            self.flops["backward"] = self.flops.get("backward", 0.0) + forward * grads
            self.moved["backward"] = self.moved.get("backward", 0.0) + moved * grads

    def _dense_hook(self, module: nn.Module, inputs: tuple, output: Tensor) -> None:
        x = inputs[0]
        if isinstance(module, nn.Linear):
            forward = 2.0 * output.numel() * module.in_features
        elif isinstance(module, nn.ConvTranspose2d):
            forward = 2.0 * x.numel() * module.out_channels * module.weight[0, 0].numel() / module.groups
        else:  # nn.Conv2d
            forward = 2.0 * output.numel() * module.weight[0].numel()
        moved = sum(t.numel() * t.element_size() for t in (x, module.weight, output))
        self.add(forward, float(moved), module.weight, x)

    def _pair_conv(self, features, weight, bias, pair_in, pair_out, counts, num_out, identity):
        rows = sum(counts) + (num_out if identity is not None else 0)  # SubM's centre pairs are implied
        cin, cout = weight.shape[-2], weight.shape[-1]
        size = features.element_size()
        moved = rows * cin * size + rows * cout * size + weight.numel() * weight.element_size() + num_out * cout * size
        self.add(2.0 * rows * cin * cout, float(moved), weight, features)
        return self._pair_conv_impl(features, weight, bias, pair_in, pair_out, counts, num_out, identity)

    _pair_conv_impl = staticmethod(sparse_conv.pair_conv)

    def __enter__(self):
        self._hooks = [m.register_forward_hook(self._dense_hook) for m in self._model.modules()
                       if isinstance(m, (nn.Linear, nn.Conv2d, nn.ConvTranspose2d))]
        self._patch = mock.patch.object(sparse_conv, "pair_conv", self._pair_conv)
        self._patch.__enter__()
        return self

    def __exit__(self, *exc):
        self._patch.__exit__(*exc)
        for hook in self._hooks:
            hook.remove()


def gemm_rate(repeats: int = 10) -> float:
    """Best FLOP/s at this thread count of the step's three typical products: torch.mm of a dense 3x3 conv's
    (BEV pixels x 9 C) @ (9 C x C) and of a sparse conv step's (rows x C) @ (C x C), and the BEV's own 3x3 conv
    (oneDNN), C = 128. The best of them makes the floor a lower bound."""
    c = 128
    image, kernel = torch.randn(1, c, 200, 176), torch.randn(c, c, 3, 3)
    im2col, conv_weight = torch.randn(35200, 9 * c), torch.randn(9 * c, c)
    rows, pair_weight = torch.randn(16384, c), torch.randn(c, c)
    products = [(lambda: torch.mm(im2col, conv_weight), 2.0 * 35200 * 9 * c * c),
                (lambda: torch.mm(rows, pair_weight), 2.0 * 16384 * c * c),
                (lambda: torch.nn.functional.conv2d(image, kernel, padding=1), 2.0 * 200 * 176 * 9 * c * c)]
    best_rate = 0.0
    for product, flops in products:
        product()
        for _ in range(repeats):
            t0 = time.perf_counter()
            product()
            best_rate = max(best_rate, flops / (time.perf_counter() - t0))
    return best_rate


def copy_rate(repeats: int = 10, numbers: int = 1 << 26) -> float:
    """Best bytes/s of dst.copy_(src) at this thread count, src and dst float32 of `numbers` elements (256 MB
    by default: far beyond any cache), counting each copy as its bytes read plus its bytes written."""
    src = torch.ones(numbers)
    dst = torch.empty_like(src)
    moved = 2.0 * src.numel() * src.element_size()
    dst.copy_(src)  # the first touch of dst's pages costs page faults, not bandwidth
    best_rate = 0.0
    for _ in range(repeats):
        t0 = time.perf_counter()
        dst.copy_(src)
        best_rate = max(best_rate, moved / (time.perf_counter() - t0))
    return best_rate


def bev_support(bev: BEVBackbone, features: Tensor) -> list[tuple[nn.Module, Tensor]]:
    """Each conv of the BEV network, in forward order, with the (B, H, W) mask of its output cells that are
    not the map's per-channel constant: the cells a BEV network computing only off that constant would have
    to compute. The input is zero off Psi's sites. A 3x3 conv's output is non-constant where its window holds
    a non-constant cell, or the zero padding once the map's constant is not zero (after the first BN and
    ReLU it is not, in general); a 1x1 or k-by-k stride-k transposed conv's where its input cell is. BN and
    ReLU act per cell and channel, so they keep a constant constant, in training too: their statistics are
    the map's. (After a stride-s transposed conv the constant is a pattern of period s, one value per phase.)"""
    masks: list[tuple[nn.Module, Tensor]] = []
    mask = (features != 0).any(dim=1).float()
    zero_background = True
    for block, deblock in zip(bev.blocks, bev.deblocks):
        for conv in (m for m in block if isinstance(m, nn.Conv2d)):
            padded = F.pad(mask, (1, 1, 1, 1), value=0.0 if zero_background else 1.0)
            mask = F.max_pool2d(padded[:, None], 3, stride=conv.stride)[:, 0]
            masks.append((conv, mask))
            zero_background = False
        up = deblock[0]
        up_mask = mask.repeat_interleave(up.stride[0], 1).repeat_interleave(up.stride[1], 2)
        masks.append((up, up_mask if isinstance(up, nn.ConvTranspose2d) else mask))
    return masks


def bev_support_flops(bev: BEVBackbone, features: Tensor) -> tuple[float, float]:
    """(FLOPs of the BEV network's forward, FLOPs of the same convs computed only at their non-constant
    cells: bev_support)."""
    dense = support = 0.0
    for conv, mask in bev_support(bev, features):
        # a transposed conv with kernel = stride gives each output cell one tap of C_in x C_out
        per_cell = 2.0 * conv.weight.numel() / (conv.stride[0] * conv.stride[1] if isinstance(
            conv, nn.ConvTranspose2d) else 1)
        dense += per_cell * mask.numel()
        support += per_cell * float(mask.sum())
    return dense, support


@dataclasses.dataclass
class FloorRun:
    """One tallied run: seconds, FLOPs and bytes moved per stage (GemmTally), and its bev_support_flops."""

    seconds: dict[str, float]
    flops: dict[str, float]
    moved: dict[str, float]
    bev_flops: tuple[float, float]


def floor_run(model: BtcDet, step) -> FloorRun:
    """The FloorRun of step(timer) (train_step or infer_step with the model, dataset and frame bound), run
    once more with a GemmTally as its timer."""
    seen: list[Tensor] = []
    hook = model.bev.register_forward_pre_hook(lambda module, inputs: seen.append(inputs[0].detach()))
    tally = GemmTally(model)
    try:
        with tally:
            seconds = step(tally)
    finally:
        hook.remove()
    return FloorRun(seconds, tally.flops, tally.moved, bev_support_flops(model.bev, seen[0]))


def floor_rows(run: FloorRun, stages: tuple[str, ...], rate: float, bandwidth: float) -> list[tuple]:
    """(stage, FLOPs, arithmetic floor s, bytes, traffic floor s, floor s, bound, measured s, measured / floor or
    None where the floor is 0) per stage, then "total": its floor is the sum of the stages' floors and its
    bound "arith" or "traffic" where every stage with a floor has that bound, else "mixed". Stages outside
    `stages` that hold work ("other": outside every stage) come after them."""
    rows, bounds = [], set()
    names = [*stages, *sorted((set(run.flops) | set(run.moved)) - set(stages))]
    for stage in names:
        f, b, s = run.flops.get(stage, 0.0), run.moved.get(stage, 0.0), run.seconds.get(stage, 0.0)
        arith, traffic = f / rate, b / bandwidth
        floor = max(arith, traffic)
        bound = ("arith" if arith >= traffic else "traffic") if floor else "-"
        if floor:
            bounds.add(bound)
        rows.append((stage, f, arith, b, traffic, floor, bound, s, s / floor if floor else None))
    floor = sum(r[5] for r in rows)
    total = sum(run.seconds.values())
    rows.append(("total", sum(r[1] for r in rows), sum(r[2] for r in rows), sum(r[3] for r in rows),
                 sum(r[4] for r in rows), floor, bounds.pop() if len(bounds) == 1 else "mixed", total,
                 total / floor if floor else None))
    return rows


def print_floor(title: str, run: FloorRun, stages: tuple[str, ...], rate: float, bandwidth: float,
                target: float, training: bool) -> None:
    """Prints the floor_rows table of one tallied run, its total floor against `target` seconds and the BEV
    network off its constant; raises RuntimeError where bev_support_flops and the tally disagree on the BEV
    network's FLOPs."""
    print(f"roofline floor of {title} (KITTI frame): arithmetic at {rate / 1e9:.1f} GFLOP/s (the best product "
          f"rate), traffic at {bandwidth / 1e9:.1f} GB/s (the best copy bandwidth), both measured in this process")
    print(f"{'stage':<12}{'GFLOP':>9}{'arith s':>9}{'GB moved':>10}{'traffic s':>11}{'floor s':>9}{'bound':>9}"
          f"{'measured s':>12}{'measured/floor':>16}")
    rows = floor_rows(run, stages, rate, bandwidth)
    for stage, f, arith, b, traffic, floor, bound, s, ratio in rows:
        shown = f"{ratio:>16.2f}" if ratio is not None else f"{'-':>16}"
        print(f"{stage:<12}{f / 1e9:>9.1f}{arith:>9.2f}{b / 1e9:>10.2f}{traffic:>11.2f}{floor:>9.2f}{bound:>9}"
              f"{s:>12.3f}{shown}")
    dense, support = run.bev_flops
    if abs(dense - run.flops["bev"]) > 1e-9 * dense:
        raise RuntimeError(f"bev_support_flops counts {dense:.4g} FLOPs for the BEV network, the tally "
                           f"{run.flops['bev']:.4g}: one of them misses a layer")
    floor = rows[-1][5]
    print(f"floor {floor:.2f} s against the {target} s target")
    # in training every BEV conv needs its weight's and its input's gradient (Psi trains), each over the same
    # cells; the bytes are kept as they are, so the cut floor is if anything too high
    cut = dict(run.flops, bev=support)
    if training:
        cut["backward"] = run.flops["backward"] - 2.0 * (dense - support)
    cut_floor = floor_rows(dataclasses.replace(run, flops=cut), stages, rate, bandwidth)[-1][5]
    print(f"bev off its constant: {1 - support / dense:.0%} of the BEV convs' forward FLOPs make cells that "
          f"equal the map's per-channel constant; computing only the rest ({support / 1e9:.1f} of "
          f"{dense / 1e9:.1f} GFLOP" + (", and by estimate the same share of the backward" if training else "")
          + f", bytes as they are) would bring the floor to {cut_floor:.2f} s")


SYNC_TARGETS = {"train": 100, "infer": 40}


def count_syncs(model: BtcDet, train_ds, test_ds, index: int) -> dict[str, SyncCounter]:
    """The SyncCounters of one training step (batch of frames index and index + 1) and one inference."""
    train_batch = collate([train_ds[index], train_ds[(index + 1) % len(train_ds)]])
    test_batch = collate([test_ds[index]])
    counters = {"train": SyncCounter(), "infer": SyncCounter()}
    with gpu_paths():
        model.train()
        with counters["train"]:
            output = model(train_batch)
            losses = model.loss(output, train_batch)
            model.zero_grad(set_to_none=True)
            losses["total"].backward()
            model.loss_values(losses)
        model.eval()
        with torch.no_grad(), counters["infer"]:
            model.detect(model(test_batch))
    return counters


def _site_order(op_site: tuple[str, str]) -> tuple[str, int, str]:
    op, site = op_site
    file, _, line = site.rpartition(":")
    return (file, int(line), op) if line.isdigit() else (site, 0, op)


def print_syncs(counters: dict[str, SyncCounter]) -> None:
    """Prints the counts by op and by calling line, and whether each target is met."""
    names = list(counters)
    print("host-device synchronisations (ops a GPU would wait on), by op")
    print(f"{'op':<28}" + "".join(f"{n:>8}" for n in names))
    for op in sorted(set().union(*(c.counts for c in counters.values()))):
        print(f"{op:<28}" + "".join(f"{counters[n].counts[op]:>8}" for n in names))
    print(f"{'total':<28}" + "".join(f"{counters[n].total:>8}" for n in names))
    print("by calling line (the innermost btc_model frame; ? = inside autograd's backward)")
    sites = sorted(set().union(*(c.sites for c in counters.values())), key=_site_order)
    for op, site in sites:
        print(f"{site:<40}{op:<28}" + "".join(f"{counters[n].sites[op, site]:>8}" for n in names))
    for n in names:
        met = "met" if counters[n].total <= SYNC_TARGETS[n] else "NOT met"
        print(f"{n}: {counters[n].total} syncs, target <= {SYNC_TARGETS[n]}: {met}")


def best(fn, repeats: int) -> dict[str, float]:
    fn()  # warm-up: JIT caches, allocator
    runs = [fn() for _ in range(repeats)]
    total = min(runs, key=lambda r: sum(r.values()))
    return total


def kitti_datasets(config, kitti: Path, frame: str, tmp: Path):
    """(training dataset, test dataset, index of `frame` in both) over the split of the KITTI sample that
    holds `frame`, its GT database built under tmp."""
    for split in ("train", "val"):
        build_gtdb(kitti, split, tmp / "kitti_gtdb")
    split = "train" if frame in (kitti / "ImageSets" / "train.txt").read_text().split() else "val"
    sources = DataSources(kitti, tmp / "kitti_gtdb", split)
    train_ds = dataset_from_config(config, sources, training=True)
    return train_ds, dataset_from_config(config, sources, training=False), train_ds.frame_ids().index(frame)


def syncs(args: argparse.Namespace) -> None:
    """--syncs: prints the counts of count_syncs on the KITTI frame."""
    config = load_config(args.config)
    torch.manual_seed(0)
    model = BtcDet(config)
    with tempfile.TemporaryDirectory() as tmp:
        train_ds, test_ds, index = kitti_datasets(config, Path(args.kitti), args.frame, Path(tmp))
        print_syncs(count_syncs(model, train_ds, test_ds, index))


def measure(args: argparse.Namespace) -> dict[str, dict[str, float]]:
    """{column: {stage: best seconds}} for the KITTI frame (when the sample is there) and a synthetic one."""
    torch.set_num_threads(args.threads)
    # measured first too: a process that has trained runs them slower
    rate = gemm_rate() if args.floor else 0.0
    bandwidth = copy_rate() if args.floor else 0.0
    config = load_config(args.config)
    torch.manual_seed(0)
    model = BtcDet(config)

    columns: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        kitti = Path(args.kitti)
        if (kitti / "ImageSets" / "train.txt").is_file():
            train_ds, test_ds, index = kitti_datasets(config, kitti, args.frame, tmp)
            columns[f"KITTI {args.frame} train"] = best(lambda: train_step(model, train_ds, index), args.repeats)
            columns[f"KITTI {args.frame} infer"] = best(lambda: infer_step(model, test_ds, index), args.repeats)
            if args.floor:
                train = floor_run(model, lambda timer: train_step(model, train_ds, index, timer))
                infer = floor_run(model, lambda timer: infer_step(model, test_ds, index, timer))
                rate, bandwidth = max(rate, gemm_rate()), max(bandwidth, copy_rate())
                print_floor("one training step", train, TRAIN_STAGES, rate, bandwidth, 3.0, training=True)
                print_floor("one inference", infer, INFER_STAGES, rate, bandwidth, 1.5, training=False)
        if not args.no_synth:
            synth = dataclasses.replace(SynthConfig(), frames=4, train_fraction=1.0)
            write_dataset(tmp / "synth", synth, progress=False)
            build_gtdb(tmp / "synth", "train", tmp / "synth_gtdb")
            sources = DataSources(tmp / "synth", tmp / "synth_gtdb", "train")
            train_ds = dataset_from_config(config, sources, training=True)
            test_ds = dataset_from_config(config, sources, training=False)
            columns["synth train"] = best(lambda: train_step(model, train_ds, 0), args.repeats)
            columns["synth infer"] = best(lambda: infer_step(model, test_ds, 0), args.repeats)
    return columns


def _baseline_run(args: argparse.Namespace, out: Path) -> dict[str, dict[str, float]]:
    """measure() in a subprocess whose btc_model is the baseline checkout's."""
    argv = [sys.executable, __file__, "--config", args.config, "--kitti", args.kitti, "--frame", args.frame,
            "--threads", str(args.threads), "--repeats", str(args.repeats), "--json", str(out)]
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(args.against).resolve()),
                                                       os.environ.get("PYTHONPATH", "")])}
    subprocess.run(argv + (["--no-synth"] if args.no_synth else []), env=env, check=True)
    return json.loads(out.read_text())


def _best_of(runs: list[dict[str, dict[str, float]]]) -> dict[str, dict[str, float]]:
    return {name: min((r[name] for r in runs), key=lambda stages: sum(stages.values())) for name in runs[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(REPO / "btc_model" / "configs" / "kitti_car.toml"))
    parser.add_argument("--kitti", default=str(REPO.parent / "shared" / "kitti_sample"))
    parser.add_argument("--frame", default="000008", help="real frame (from the sample's train or val split)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-synth", action="store_true", help="time the KITTI frame only")
    parser.add_argument("--floor", action="store_true",
                        help="also print the roofline floors of a training step and an inference (see above)")
    parser.add_argument("--syncs", action="store_true",
                        help="count host-device synchronisations instead of timing (see above)")
    parser.add_argument("--against", help="a baseline checkout to time in the same run (see above)")
    parser.add_argument("--rounds", type=int, default=2, help="with --against: alternations of the two trees")
    parser.add_argument("--json", help=argparse.SUPPRESS)  # the baseline subprocess's answer
    args = parser.parse_args()
    if args.floor and args.against:
        parser.error("--floor measures this tree only; run it without --against")
    if args.syncs and (args.floor or args.against):
        parser.error("--syncs counts instead of timing; run it without --floor and --against")
    if args.syncs and not (Path(args.kitti) / "ImageSets" / "train.txt").is_file():
        parser.error(f"--syncs needs the KITTI sample, none at {args.kitti} (give --kitti)")
    if args.floor and not (Path(args.kitti) / "ImageSets" / "train.txt").is_file():
        parser.error(f"--floor needs the KITTI sample, none at {args.kitti} (give --kitti)")
    if args.no_synth and not (Path(args.kitti) / "ImageSets" / "train.txt").is_file():
        parser.error(f"--no-synth, and no KITTI sample at {args.kitti} (give --kitti)")
    if args.json:
        Path(args.json).write_text(json.dumps(measure(args)))
        return
    if args.syncs:
        syncs(args)
        return
    baseline_runs, runs = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds if args.against else 1):
            if args.against:
                baseline_runs.append(_baseline_run(args, Path(tmp) / f"baseline{r}.json"))
            runs.append(measure(args))
    columns = _best_of(runs)
    baseline = _best_of(baseline_runs) if baseline_runs else None

    names = list(columns)
    print(f"config {args.config}, torch threads {args.threads}, best of {args.repeats}"
          + (f" x {args.rounds} rounds, baseline {args.against}" if baseline else "") + "; seconds")
    header = "".join(f"{n:>20}" + (f"{'baseline':>10}{'ratio':>7}" if baseline else "") for n in names)
    print(f"{'stage':<12}" + header)
    stages = list(dict.fromkeys(TRAIN_STAGES + INFER_STAGES)) + ["total"]
    for stage in stages:
        row = f"{stage:<12}"
        for n in names:
            value = sum(columns[n].values()) if stage == "total" else columns[n].get(stage, float("nan"))
            row += f"{value:>20.3f}"
            if baseline:
                ref = sum(baseline[n].values()) if stage == "total" else baseline[n].get(stage, float("nan"))
                row += f"{ref:>10.3f}{value / ref if ref else float('nan'):>7.2f}"
        print(row)
    for n in names:
        total = sum(columns[n].values())
        target = 1.5 if n.endswith("infer") else 3.0
        print(f"{n}: {total:.2f} s = {total / target:.2f}x the {target} s target")


if __name__ == "__main__":
    main()
