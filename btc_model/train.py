"""Training loop: Adam with a one-cycle schedule, gradient clipping, checkpoints with exact resume, a
JSON-lines log of every loss term, and DistributedDataParallel under torchrun (gloo on CPU, nccl on GPU).
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from btc_prep.errors import InputError
from btc_prep.labels import LabelConfig
from btc_prep.spherical import SphericalGrid

from .config import BtcDetConfig, config_from_dict, config_to_dict
from .data.augment import GlobalAugConfig, SamplerConfig
from .data.collate import collate
from .data.dataset import BtcDataset, DataSources
from .data.voxelize import VoxelGrid
from .detector import BtcDet

CHECKPOINT_FORMAT = "btcdet.checkpoint/1"


def dataset_from_config(config: BtcDetConfig, sources: DataSources, training: bool) -> BtcDataset:
    """The dataset a config describes (augmentation only when training)."""
    data, occ = config.data, config.model.occupancy
    aug = data.augment
    sampler = SamplerConfig(counts=tuple((name, count) for name, count in aug.gt_sample_counts),
                            min_points=aug.gt_min_points) if aug.gt_sampling else None
    global_aug = GlobalAugConfig(aug.flip_probability, tuple(aug.scale_range), tuple(aug.rotation_range))
    return BtcDataset(sources, tuple(data.classes), VoxelGrid(tuple(data.point_cloud_range), tuple(data.voxel_size)),
                      SphericalGrid.named(occ.grid), LabelConfig(delta=occ.delta), training=training,
                      sampler=sampler, global_aug=global_aug, with_labels=occ.source == "learned", seed=config.seed)


class EpochSampler(torch.utils.data.Sampler):
    """A permutation per epoch from (seed, epoch), split across ranks; the same for any worker count."""

    def __init__(self, size: int, seed: int, rank: int = 0, world: int = 1, shuffle: bool = True):
        self.size, self.seed, self.rank, self.world, self.shuffle = size, seed, rank, world, shuffle
        self.epoch = 0
        self.start = 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        """Select the epoch's order; `start` skips that many of this rank's samples (resuming mid-epoch)."""
        self.epoch, self.start = epoch, start

    def _order(self) -> np.ndarray:
        order = np.random.default_rng([self.seed, self.epoch]).permutation(self.size) if self.shuffle \
            else np.arange(self.size)
        per_rank = math.ceil(self.size / self.world)
        order = np.resize(order, per_rank * self.world)  # pad by wrapping so every rank gets as many
        return order[self.rank::self.world][self.start:]

    def __iter__(self):
        return iter(self._order().tolist())

    def __len__(self) -> int:
        return math.ceil(self.size / self.world) - self.start


@dataclass
class TrainState:
    epoch: int = 0  # epochs completed
    step: int = 0  # optimizer steps taken


def build_optimizer(model: BtcDet, config: BtcDetConfig, steps_total: int
                    ) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.OneCycleLR]:
    """AdamW (decoupled weight decay) with two parameter groups, Omega and the detector, each with its own
    peak learning rate and weight decay, under one one-cycle schedule (betas[0] cycles with the momentum)."""
    opt = config.optim
    occ_params = [p for n, p in model.named_parameters() if n.startswith("occupancy_net.")]
    det_params = [p for n, p in model.named_parameters() if not n.startswith("occupancy_net.")]
    groups = [{"params": det_params, "lr": opt.lr, "weight_decay": opt.weight_decay, "name": "detector"}]
    if occ_params:
        groups.append({"params": occ_params, "lr": opt.occ_lr, "weight_decay": opt.occ_weight_decay,
                       "name": "occupancy"})
    optimizer = torch.optim.AdamW(groups, betas=tuple(opt.betas))
    scheduler = torch.optim.lr_scheduler.OneCycleLR(
        optimizer, max_lr=[g["lr"] for g in groups], total_steps=max(steps_total, 1), pct_start=opt.pct_start,
        div_factor=opt.div_factor, final_div_factor=opt.final_div_factor, base_momentum=opt.moms[1],
        max_momentum=opt.moms[0], cycle_momentum=True)
    return optimizer, scheduler


def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def save_checkpoint(path: Path, model: BtcDet, optimizer, scheduler, state: TrainState, config: BtcDetConfig) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    torch.save({"format": CHECKPOINT_FORMAT, "config": config_to_dict(config), "model": model.state_dict(),
                "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "epoch": state.epoch, "step": state.step, "rng": _rng_state()}, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    ckpt = torch.load(path, map_location=map_location, weights_only=False)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, f"not a btcdet checkpoint (expected format {CHECKPOINT_FORMAT})")
    return ckpt


def model_from_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                          config: BtcDetConfig | None = None) -> BtcDet:
    """The model of a checkpoint, built from the config saved inside it (or `config`, whose model part must
    fit the weights), in eval mode."""
    ckpt = load_checkpoint(path, map_location)
    model = BtcDet(config or config_from_dict(ckpt["config"])).to(map_location)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as err:
        raise InputError(path, f"weights do not fit the config: {str(err).splitlines()[0]}") from None
    return model.eval()


@dataclass
class TrainResult:
    checkpoint: Path
    log: Path
    state: TrainState
    last_losses: dict[str, float]
    model: BtcDet  # the trained model (this process's replica under DDP)


def _distributed() -> tuple[int, int]:
    if int(os.environ.get("WORLD_SIZE", "1")) > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def train(config: BtcDetConfig, sources: DataSources, out_dir: str | Path, resume: bool = False,
          device: str = "cpu", workers: int = 0, max_steps: int | None = None, progress: bool = True) -> TrainResult:
    """Train for config.optim.epochs epochs (or stop after max_steps optimizer steps, at an epoch's end or
    inside it), writing out_dir/checkpoint_epoch_{k}.pt, out_dir/latest.pt and out_dir/log.jsonl.

    With resume, training continues from out_dir/latest.pt: model, optimizer, schedule, step count and
    RNG states are restored and the data order follows from (seed, epoch), so the next step's loss equals
    that of an uninterrupted run.
    """
    out_dir = Path(out_dir)
    rank, world = _distributed()
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    dataset = dataset_from_config(config, sources, training=True)
    per_rank_batch = max(1, config.optim.batch_size // world)
    sampler = EpochSampler(len(dataset), config.seed, rank, world)
    # The loader gets its own generator: each new iterator draws a seed from it, and drawing from the global
    # one would shift dropout and RoI sampling after a resume.
    loader = torch.utils.data.DataLoader(dataset, batch_size=per_rank_batch, sampler=sampler, num_workers=workers,
                                         collate_fn=collate, drop_last=False, persistent_workers=False,
                                         generator=torch.Generator().manual_seed(config.seed))
    steps_per_epoch = math.ceil(len(sampler) / per_rank_batch)
    model = BtcDet(config).to(device)
    optimizer, scheduler = build_optimizer(model, config, steps_per_epoch * config.optim.epochs)
    state = TrainState()
    latest = out_dir / "latest.pt"
    if resume:
        ckpt = load_checkpoint(latest, device)
        if config_to_dict(config_from_dict(ckpt["config"])) != config_to_dict(config):
            raise InputError(latest, "the checkpoint was trained with a different config; resume needs the same one")
        model.load_state_dict(ckpt["model"])
        optimizer.load_state_dict(ckpt["optimizer"])
        scheduler.load_state_dict(ckpt["scheduler"])
        state = TrainState(ckpt["epoch"], ckpt["step"])
        _set_rng_state(ckpt["rng"])
    net = torch.nn.parallel.DistributedDataParallel(model) if world > 1 else model
    log_path = out_dir / "log.jsonl"
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
    last: dict[str, float] = {}
    skip = state.step - state.epoch * steps_per_epoch  # steps already done inside the current epoch
    for epoch in range(state.epoch, config.optim.epochs):
        sampler.set_epoch(epoch, skip * per_rank_batch)
        dataset.set_epoch(epoch)
        model.train()
        bar = tqdm(total=steps_per_epoch, initial=skip, desc=f"epoch {epoch + 1}/{config.optim.epochs}",
                   disable=not progress or rank != 0, unit="it")
        for batch in loader:
            t0 = time.perf_counter()
            batch = batch.to(device)
            output = net(batch)
            losses = model.loss(output, batch)
            optimizer.zero_grad(set_to_none=True)
            losses["total"].backward()
            for group in optimizer.param_groups:
                torch.nn.utils.clip_grad_norm_(group["params"], config.optim.grad_clip)
            optimizer.step()
            scheduler.step()
            state.step += 1
            last = {k: float(v.detach()) for k, v in losses.items()}
            if rank == 0:
                record = {"epoch": epoch, "step": state.step, "seconds": round(time.perf_counter() - t0, 4),
                          "lr": [g["lr"] for g in optimizer.param_groups], **last}
                with open(log_path, "a") as fh:
                    fh.write(json.dumps(record) + "\n")
            bar.set_postfix(loss=f"{last['total']:.3f}")
            bar.update()
            if max_steps is not None and state.step >= max_steps:
                break
        bar.close()
        skip = 0
        finished_epoch = state.step >= (epoch + 1) * steps_per_epoch
        if finished_epoch:
            state.epoch = epoch + 1
        if rank == 0:
            save_checkpoint(latest, model, optimizer, scheduler, state, config)
            if finished_epoch:
                save_checkpoint(out_dir / f"checkpoint_epoch_{state.epoch}.pt", model, optimizer, scheduler, state,
                                config)
        if max_steps is not None and state.step >= max_steps:
            break
    if world > 1:
        dist.barrier()
    return TrainResult(latest, log_path, state, last, model)
