"""Training loop: Adam with a one-cycle schedule, gradient clipping, checkpoints with exact resume, a
JSON-lines log of every loss term, and DistributedDataParallel under torchrun (gloo on CPU, nccl on GPU, one
GPU per process).

docs/reliability.md says what resume guarantees and what a fault during training leaves on disk.
"""

from __future__ import annotations

import json
import math
import os
import random
import time
from dataclasses import dataclass, field
from glob import escape as glob_escape
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from btc_prep.errors import InputError
from btc_prep.gtdb import train_split_of
from btc_prep.labels import LabelConfig
from btc_prep.runtime import OutputStage, atomic_path, check_writable_dir, write_bytes_atomic
from btc_prep.spherical import SphericalGrid

from .config import BtcDetConfig, ConfigError, config_from_dict, config_to_dict
from .data.augment import GlobalAugConfig, SamplerConfig
from .data.collate import collate
from .data.dataset import BtcDataset, DataSources
from .data.voxelize import VoxelGrid
from .detector import BtcDet
from .precision import autocast, grad_scaler

CHECKPOINT_FORMAT = "btcdet.checkpoint/1"


def dataset_settings(config: BtcDetConfig, training: bool) -> dict:
    """The per-frame transforms a config describes, as BtcDataset's arguments after `sources` (augmentation
    only when training)."""
    data, occ = config.data, config.model.occupancy
    aug = data.augment
    sampler = SamplerConfig(counts=tuple((name, count) for name, count in aug.gt_sample_counts),
                            min_points=aug.gt_min_points) if aug.gt_sampling else None
    global_aug = GlobalAugConfig(aug.flip_probability, tuple(aug.scale_range), tuple(aug.rotation_range))
    return dict(classes=tuple(data.classes), grid=VoxelGrid(tuple(data.point_cloud_range), tuple(data.voxel_size)),
                spherical_grid=SphericalGrid.named(occ.grid), label_config=LabelConfig(delta=occ.delta),
                training=training, sampler=sampler, global_aug=global_aug, with_labels=occ.source == "learned",
                seed=config.seed, fov_only=data.fov_only, dataset=data.dataset)


def dataset_from_config(config: BtcDetConfig, sources: DataSources, training: bool) -> BtcDataset:
    """The dataset a config describes (augmentation only when training)."""
    return BtcDataset(sources, **dataset_settings(config, training))


class EpochSampler(torch.utils.data.Sampler):
    """A permutation per epoch from (seed, epoch), split across ranks; the same for any worker count.

    It yields (epoch, index) pairs: persistent DataLoader workers keep their own copy of the dataset, which
    set_epoch in the training process would not reach, so the epoch travels with each index (EpochFrames).
    """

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
        return iter([(self.epoch, index) for index in self._order().tolist()])

    def __len__(self) -> int:
        return math.ceil(self.size / self.world) - self.start


@dataclass
class LoadFailure:
    """What EpochFrames returns for a frame that could not be read: the error itself, raised again by the
    training loop. torch re-raises a worker's exception as RuntimeError("Caught InputError in DataLoader worker
    process N. Original Traceback ...") when the type cannot be rebuilt from that text alone (InputError and
    OSError cannot), so the error travels back as data, and the file and reason arrive intact."""

    error: InputError | OSError


class EpochFrames(torch.utils.data.Dataset):
    """A BtcDataset indexed by EpochSampler's (epoch, index) pairs; bad input is returned as a LoadFailure."""

    def __init__(self, dataset: BtcDataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key: tuple[int, int]):
        epoch, index = key
        self.dataset.set_epoch(epoch)
        try:
            return self.dataset[index]
        except (InputError, OSError) as err:
            return LoadFailure(err)


def _collate(samples: list) -> object:
    failures = [s for s in samples if isinstance(s, LoadFailure)]
    return failures[0] if failures else collate(samples)


def usable_cpus() -> int:
    """The CPUs this process may run on (its affinity where the OS has one)."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


def default_workers() -> int:
    """btc-train's DataLoader processes when --workers is not given: the cores this process may use (its share
    under torchrun) less one for the training loop itself, at most 4, since each worker holds its own copy of
    the dataset's tables and GT-sampling bank. 0 (on one core) loads in the training process."""
    per_process = usable_cpus() // max(1, int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    return max(0, min(4, per_process - 1))


@dataclass
class TrainState:
    epoch: int = 0  # epochs completed
    step: int = 0  # optimizer steps taken
    # The GradScaler's state_dict (fp16's loss scale; {} while the scaler is disabled): resuming without it
    # would restart the scale search and change the steps after the resume.
    scaler: dict = field(default_factory=dict)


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
    # numpy's state is stored as a tensor and Python scalars: torch's safe loader (weights_only) refuses arrays.
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": {"kind": kind, "keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "cached_gaussian": float(cached)}}
    # On a GPU, dropout and the RoI sampling draw from the CUDA generators. Only once CUDA is initialised: asking
    # earlier would start it (and claim memory on every device) in a CPU run.
    if torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state: dict) -> None:
    # .cpu(): a checkpoint loaded with map_location="cuda" has its RNG tensors on the GPU, and the setters want host
    # memory.
    torch.set_rng_state(state["torch"].cpu())
    n = state["numpy"]
    np.random.set_state((n["kind"], n["keys"].cpu().numpy().astype(np.uint32), n["pos"], n["has_gauss"],
                         n["cached_gaussian"]))
    random.setstate(state["python"])
    # Optional: a checkpoint of a CPU run, or from before the CUDA state was saved, resumes with the CUDA
    # generators as seeded.
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


class _Recorded:
    """The file torch.save writes a checkpoint through, keeping what its write raised: torch.save replaces any
    exception of its writer by RuntimeError("[enforce fail at inline_container.cc:N] . unexpected pos ..."),
    which would lose a full disk's errno and an interrupt (SIGTERM, Ctrl-C) alike."""

    def __init__(self, fh):
        self.fh = fh
        self.error: BaseException | None = None

    def write(self, data) -> int:
        try:
            return self.fh.write(data)
        except BaseException as err:
            self.error = err
            raise

    def flush(self) -> None:
        self.fh.flush()


def _naming(err: OSError, path: Path) -> OSError:
    """`err` with `path` as its file, for the error line; an error that names its file already is kept."""
    if err.filename is not None:
        return err
    return OSError(err.errno, err.strerror or str(err), str(path))


def write_checkpoint(path: Path, payload: dict) -> None:
    """torch.save(payload) to `path` atomically and durably: under a temp name, flushed to the disk, then renamed.
    A failed write raises OSError naming `path` (ENOSPC or whatever the disk said) and an interrupt raises
    itself; either way the temp file is gone and the previous file at `path` is as it was."""
    with atomic_path(path) as tmp:
        try:
            with open(tmp, "wb") as fh:
                out = _Recorded(fh)
                try:
                    torch.save(payload, out)
                except RuntimeError:
                    if out.error is None:
                        raise
                    raise out.error from None
                fh.flush()
                # before the rename: a power cut after it must not leave an empty latest.pt over the previous one
                os.fsync(fh.fileno())
        except OSError as err:
            raise _naming(err, path) from None


class Diverged(InputError):
    """A non-finite loss, gradient norm or weight. It is named by the step, not by a file: no input is at fault
    alone (a learning rate too high, a config or data the model cannot fit)."""

    def __init__(self, step: int, what: str, latest: Path):
        self.step, self.what, self.latest = step, what, latest
        # latest.pt is good: every save checks the weights first, and a resumed run started from it
        kept = f"the last good checkpoint is {latest}" if latest.is_file() else "no checkpoint was written"
        super().__init__(f"step {step}", f"{what}; {kept}")

    def __reduce__(self):
        return (type(self), (self.step, self.what, self.latest))


def _non_finite_weight(model: BtcDet) -> str | None:
    """The name of the first parameter or buffer holding a NaN or an infinity; None when all are finite. One
    host sync for all of them."""
    named = [(n, t) for n, t in (*model.named_parameters(), *model.named_buffers()) if t.is_floating_point()]
    finite = torch.stack([torch.isfinite(t).all() for _, t in named]).tolist() if named else []
    return next((n for (n, _), ok in zip(named, finite) if not ok), None)


def save_checkpoint(path: Path, model: BtcDet, optimizer, scheduler, state: TrainState, config: BtcDetConfig) -> None:
    write_checkpoint(path, {"format": CHECKPOINT_FORMAT, "config": config_to_dict(config), "model": model.state_dict(),
                            "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                            "epoch": state.epoch, "step": state.step, "rng": _rng_state(), "scaler": state.scaler})


def _load_failure(err: Exception) -> str:
    """A one-line reason from torch.load's error: torch appends paragraphs of advice to the first sentence, and
    the safe loader's own reason follows "WeightsUnpickler error:", on that line or the next."""
    lines = str(err).splitlines()
    for k, line in enumerate(lines):
        if "WeightsUnpickler error:" in line:
            text = line.split("WeightsUnpickler error:", 1)[1].strip() or (lines[k + 1] if k + 1 < len(lines) else "")
            break
    else:
        text = lines[0] if lines else ""
    text = text.strip()
    return f"{type(err).__name__}: {text.split('. ')[0].rstrip('.')}" if text else type(err).__name__


# What train() and model_from_checkpoint read, with the types they need.
_CHECKPOINT_KEYS = {"config": dict, "model": dict, "optimizer": dict, "scheduler": dict, "epoch": int, "step": int,
                    "rng": dict}
_RNG_KEYS = ("torch", "numpy", "python")
_NUMPY_RNG_KEYS = ("kind", "keys", "pos", "has_gauss", "cached_gaussian")


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """A checkpoint written by save_checkpoint; InputError naming the file for anything else (an empty,
    truncated or foreign file, or one with parts missing)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "checkpoint not found")
    if path.stat().st_size == 0:
        raise InputError(path, "empty file, not a checkpoint")
    try:
        # The safe loader: a checkpoint from elsewhere cannot run code when it is read.
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as err:  # noqa: BLE001 - unpickling arbitrary bytes raises nearly any type (OSError, ...)
        reason = _load_failure(err)
        if "Unsupported global" in reason:
            raise InputError(path, f"refused by torch's safe loader (weights_only): {reason}; a btcdet checkpoint "
                                   "holds only tensors and plain values") from None
        raise InputError(path, f"not a readable torch checkpoint ({reason})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise InputError(path, f"not a btcdet checkpoint (expected format {CHECKPOINT_FORMAT})")
    missing = [k for k in _CHECKPOINT_KEYS if k not in ckpt]
    if missing:
        raise InputError(path, f"incomplete checkpoint: no {', '.join(missing)}")
    wrong = [k for k, kind in _CHECKPOINT_KEYS.items() if not isinstance(ckpt[k], kind) or isinstance(ckpt[k], bool)]
    if wrong:
        raise InputError(path, f"corrupt checkpoint: wrong type for {', '.join(wrong)}")
    if ckpt["epoch"] < 0 or ckpt["step"] < 0:
        raise InputError(path, f"corrupt checkpoint: epoch {ckpt['epoch']}, step {ckpt['step']}")
    if any(k not in ckpt["rng"] for k in _RNG_KEYS) or not isinstance(ckpt["rng"]["numpy"], dict) or \
            any(k not in ckpt["rng"]["numpy"] for k in _NUMPY_RNG_KEYS):
        raise InputError(path, f"corrupt checkpoint: rng needs {', '.join(_RNG_KEYS)} "
                               f"(numpy: {', '.join(_NUMPY_RNG_KEYS)})")
    # Optional: checkpoints from before the precision switch have no scaler, and resume fine without one.
    if not isinstance(ckpt.get("scaler", {}), dict):
        raise InputError(path, "corrupt checkpoint: wrong type for scaler")
    return ckpt


def checkpoint_config(path: str | Path, ckpt: dict) -> BtcDetConfig:
    """The config saved in a checkpoint; InputError naming the checkpoint if it no longer parses (e.g. a key
    renamed since it was written)."""
    try:
        return config_from_dict(ckpt["config"])
    except ConfigError as err:
        raise InputError(path, f"the saved config does not parse: {err}") from None


def model_from_checkpoint(path: str | Path, map_location: str | torch.device = "cpu",
                          config: BtcDetConfig | None = None) -> BtcDet:
    """The model of a checkpoint, built from the config saved inside it (or `config`, whose model part must
    fit the weights), in eval mode."""
    ckpt = load_checkpoint(path, map_location)
    model = BtcDet(config or checkpoint_config(path, ckpt)).to(map_location)
    try:
        model.load_state_dict(ckpt["model"])
    except RuntimeError as err:
        raise InputError(path, f"weights do not fit the config: {str(err).splitlines()[0]}") from None
    return model.eval()


def require_frames(dataset: BtcDataset) -> None:
    """InputError naming the frames table of an empty split: training on it would write untrained
    checkpoints, and evaluating it would print an all-zero table."""
    if len(dataset) == 0:
        src = dataset.sources
        raise InputError(src.gtdb_dir / f"frames_{src.split}.parquet", f"no frames in split {src.split}")


def _cut_log(path: Path, step: int) -> None:
    """Cut log.jsonl back to the checkpoint being resumed: a killed run logged the steps after its last
    checkpoint, and the resumed run logs them again. A torn last line (killed mid-write) goes too."""
    if not path.is_file():
        return
    data = path.read_bytes()
    lines = data.splitlines()
    kept = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record_step = json.loads(line)["step"]
        except (ValueError, KeyError, TypeError):
            if number == len(lines):
                break
            raise InputError(path, "not a training log record", line=number) from None
        if not isinstance(record_step, int):
            raise InputError(path, f"step {record_step!r} is not an integer", line=number)
        if record_step <= step:
            kept.append(line + b"\n")
    cut = b"".join(kept)
    if cut != data:
        write_bytes_atomic(path, cut)


# Eval-mode outputs are trusted once BatchNorm's running statistics keep less than this share of their initial
# values (mean 0, variance 1).
SETTLED_BN_SHARE = 0.05


def initial_bn_share(momentum: float, steps: int) -> float:
    """The share (1 - momentum)^steps of BatchNorm's initial running statistics left after `steps` updates."""
    return (1.0 - momentum) ** steps


@dataclass
class TrainResult:
    checkpoint: Path
    log: Path
    state: TrainState
    last_losses: dict[str, float]
    model: BtcDet  # the trained model (this process's replica under DDP)

    @property
    def batchnorm_warning(self) -> str | None:
        """One line when the run is too short for its BatchNorm momentum: its running statistics, which eval mode
        uses, still hold more than SETTLED_BN_SHARE of their initial values (docs/pipeline.md). None otherwise."""
        momentum = self.model.config.model.bn_momentum
        share = initial_bn_share(momentum, self.state.step)
        if share <= SETTLED_BN_SHARE:
            return None
        needed = math.ceil(math.log(SETTLED_BN_SHARE) / math.log(1.0 - momentum))  # momentum < 1 here
        return (f"BatchNorm's running statistics still hold {100 * share:.0f} % of their initial values after "
                f"{self.state.step} steps at model.bn_momentum {momentum:g}, so eval-mode results of this "
                f"checkpoint are unreliable: train at least {needed} steps, or raise model.bn_momentum")


def _distributed(device: str) -> tuple[int, int, torch.device]:
    """This process's rank, the world size and its device.

    Under torchrun (WORLD_SIZE > 1) a CUDA device is this process's own GPU, cuda:LOCAL_RANK (an index given
    with --device is ignored there), made current before the process group starts: NCCL and every CUDA call
    without a device use the current one, which is otherwise cuda:0 in every process. The group is NCCL's on
    GPUs and gloo's on the CPU.
    """
    chosen = torch.device(device)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and chosen.type == "cuda":
        if "LOCAL_RANK" not in os.environ:
            raise InputError("LOCAL_RANK", f"not set, but WORLD_SIZE is {world}: start the processes with torchrun, "
                                           "which tells each its GPU")
        local_rank, visible = int(os.environ["LOCAL_RANK"]), torch.cuda.device_count()
        if local_rank >= visible:
            raise InputError("LOCAL_RANK", f"{local_rank}, but {visible} CUDA devices are visible: start at most "
                                           f"{visible} processes per machine (torchrun --nproc_per_node)")
        chosen = torch.device("cuda", local_rank)
        torch.cuda.set_device(chosen)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if chosen.type == "cuda" else "gloo")
    if dist.is_initialized():
        return dist.get_rank(), dist.get_world_size(), chosen
    return 0, 1, chosen


def _ddp_options(device: torch.device) -> dict:
    """DistributedDataParallel's arguments for this process's device: its one GPU, or none on the CPU."""
    return {"device_ids": [device.index], "output_device": device.index} if device.type == "cuda" else {}


def loader_options(device: torch.device, workers: int) -> dict:
    """The DataLoader's process options. Workers persist across epochs (the epoch travels with each index,
    EpochSampler), so they start once; batches are page-locked for a CUDA device, whose copies then overlap
    the step."""
    return {"num_workers": workers, "persistent_workers": workers > 0, "pin_memory": device.type == "cuda"}


def train(config: BtcDetConfig, sources: DataSources, out_dir: str | Path, resume: bool = False,
          device: str = "cpu", workers: int = 0, max_steps: int | None = None, progress: bool = True) -> TrainResult:
    """Train for config.optim.epochs epochs (or stop after max_steps optimizer steps, at an epoch's end or
    inside it), writing out_dir/checkpoint_epoch_{k}.pt, out_dir/latest.pt and out_dir/log.jsonl.

    With resume, training continues from out_dir/latest.pt: model, optimizer, schedule, step count and
    RNG states are restored and the data order follows from (seed, epoch), so the next step's loss equals
    that of an uninterrupted run; log.jsonl is first cut back to the checkpoint's step, so it too ends up
    as an uninterrupted run's (timings aside). Without resume, an out_dir that holds a run is refused.
    A non-finite loss, gradient norm or weight stops the run with Diverged before anything non-finite is saved.
    """
    out_dir = check_writable_dir(out_dir)
    rank, world, chosen = _distributed(device)
    latest, log_path = out_dir / "latest.pt", out_dir / "log.jsonl"
    if rank != 0:
        return _train(config, sources, out_dir, resume, chosen, workers, max_steps, progress, rank, world)
    if not resume and (latest.exists() or log_path.exists()):
        raise InputError(out_dir, "holds a training run (latest.pt, log.jsonl): continue it with --resume or "
                                  "choose another output directory")
    gtdb_dir, splits = Path(sources.gtdb_dir), {sources.split, train_split_of(sources.gtdb_dir)}
    # The tables (a sharded split's too) and the scans: KITTI's under the data root, Waymo's points stores.
    inputs = [*([Path(sources.data_root) / "training"] if sources.data_root is not None else []),
              *gtdb_dir.glob(f"frames_{glob_escape(sources.split)}*.parquet"), *gtdb_dir.glob("scans_*"),
              *(p for s in splits for p in gtdb_dir.glob(f"objects_{glob_escape(s)}*.parquet")),
              *([Path(sources.shapes_dir) / f"shapes_{s}.parquet" for s in splits] if sources.shapes_dir else [])]
    with OutputStage(out_dir, inputs=inputs, outputs=[latest, log_path]):
        try:
            return _train(config, sources, out_dir, resume, chosen, workers, max_steps, progress, rank, world)
        except BaseException:
            # A new run stopped before its first checkpoint has nothing to resume, and its log alone would make
            # the rerun refuse the folder as holding a run.
            if not resume and not latest.exists():
                log_path.unlink(missing_ok=True)
            raise


def _append_log(path: Path, record: dict) -> None:
    try:
        with open(path, "a") as fh:
            fh.write(json.dumps(record) + "\n")
    except OSError as err:
        raise _naming(err, path) from None


# The loss terms that sum others: a non-finite one is named only when none of its parts is.
_SUM_TERMS = ("total", "rpn", "roi")


def _check_finite(step: int, losses: dict[str, float], norms: dict[str, float], scaled: bool, latest: Path) -> None:
    """Diverged at the first non-finite loss term or gradient norm. With an enabled GradScaler (fp16) a
    non-finite gradient is its overflow signal: it skips that step and lowers the scale."""
    bad = [k for k, v in losses.items() if not math.isfinite(v)]
    if bad:
        name = min(bad, key=lambda k: k in _SUM_TERMS)
        raise Diverged(step, f"loss {name} is not finite ({losses[name]})", latest)
    for group, norm in norms.items():
        if not scaled and not math.isfinite(norm):
            raise Diverged(step, f"gradient norm of the {group} parameters is not finite ({norm})", latest)


def epoch_steps(frames: int, batch_size: int, world: int = 1) -> int:
    """Optimizer steps in an epoch of `frames` frames: each of `world` ranks takes an equal share (EpochSampler
    pads by wrapping) in batches of batch_size // world."""
    return math.ceil(math.ceil(frames / world) / max(1, batch_size // world))


def _train(config: BtcDetConfig, sources: DataSources, out_dir: Path, resume: bool, device: torch.device,
           workers: int, max_steps: int | None, progress: bool, rank: int, world: int) -> TrainResult:
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    random.seed(config.seed)
    dataset = dataset_from_config(config, sources, training=True)
    require_frames(dataset)
    per_rank_batch = max(1, config.optim.batch_size // world)
    sampler = EpochSampler(len(dataset), config.seed, rank, world)
    # The loader gets its own generator: each new iterator draws a seed from it, and drawing from the global
    # one would shift dropout and RoI sampling after a resume.
    loader = torch.utils.data.DataLoader(EpochFrames(dataset), batch_size=per_rank_batch, sampler=sampler,
                                         collate_fn=_collate, drop_last=False, **loader_options(device, workers),
                                         generator=torch.Generator().manual_seed(config.seed))
    steps_per_epoch = epoch_steps(len(dataset), config.optim.batch_size, world)
    model = BtcDet(config).to(device)
    optimizer, scheduler = build_optimizer(model, config, steps_per_epoch * config.optim.epochs)
    scaler = grad_scaler(config.precision, device)
    state = TrainState()
    latest = out_dir / "latest.pt"
    log_path = out_dir / "log.jsonl"
    if resume:
        ckpt = load_checkpoint(latest, device)
        if config_to_dict(checkpoint_config(latest, ckpt)) != config_to_dict(config):
            raise InputError(latest, "the checkpoint was trained with a different config; resume needs the same one")
        try:
            model.load_state_dict(ckpt["model"])
            optimizer.load_state_dict(ckpt["optimizer"])
            scheduler.load_state_dict(ckpt["scheduler"])
            # A disabled scaler saves {}, which an enabled one refuses: it then starts from its initial scale.
            if ckpt.get("scaler"):
                scaler.load_state_dict(ckpt["scaler"])
            _set_rng_state(ckpt["rng"])
        except (RuntimeError, ValueError, KeyError, TypeError) as err:
            raise InputError(latest, f"corrupt checkpoint: {str(err).splitlines()[0]}") from None
        state = TrainState(ckpt["epoch"], ckpt["step"], ckpt.get("scaler", {}))
        if rank == 0:
            _cut_log(log_path, state.step)
    net = torch.nn.parallel.DistributedDataParallel(model, **_ddp_options(device)) if world > 1 else model
    if rank == 0:
        out_dir.mkdir(parents=True, exist_ok=True)
    last: dict[str, float] = {}
    skip = state.step - state.epoch * steps_per_epoch  # steps already done inside the current epoch
    for epoch in range(state.epoch, config.optim.epochs):
        sampler.set_epoch(epoch, skip * per_rank_batch)
        model.train()
        # a with-block: an error inside the loop must end the bar's line before the CLI prints its one line
        with tqdm(total=steps_per_epoch, initial=skip, desc=f"epoch {epoch + 1}/{config.optim.epochs}",
                  disable=not progress or rank != 0, unit="it") as bar:
            for batch in loader:
                if isinstance(batch, LoadFailure):
                    raise batch.error
                t0 = time.perf_counter()
                batch = batch.to(device)
                with autocast(config.precision, device):
                    output = net(batch)
                    losses = model.loss(output, batch)
                optimizer.zero_grad(set_to_none=True)
                scaler.scale(losses["total"]).backward()
                scaler.unscale_(optimizer)  # clip the true gradients, not the loss-scaled ones
                # .to: clip_grad_norm_ returns a CPU zero for a group without gradients
                norms = {group["name"]: torch.nn.utils.clip_grad_norm_(group["params"], config.optim.grad_clip).to(
                    device) for group in optimizer.param_groups}
                try:
                    scaler.step(optimizer)
                except RuntimeError as err:
                    # AdamW's step size (lr over its bias correction) beyond float32's range
                    if "without overflow" not in str(err):
                        raise
                    raise Diverged(state.step + 1, f"the optimizer's update overflows float32 ({err}); lower "
                                                   "optim.lr or optim.occ_lr", latest) from None
                scaler.update()
                scheduler.step()
                state.step += 1
                # One copy to the host for the log's loss terms and the finiteness check's norms together.
                read = model.loss_values({**losses, **{f"gradient norm {g}": n for g, n in norms.items()}})
                last = {k: read[k] for k in losses}
                _check_finite(state.step, last, {g: read[f"gradient norm {g}"] for g in norms}, scaler.is_enabled(),
                              latest)
                if rank == 0:
                    _append_log(log_path, {"epoch": epoch, "step": state.step,
                                           "seconds": round(time.perf_counter() - t0, 4),
                                           "lr": [g["lr"] for g in optimizer.param_groups], **last})
                bar.set_postfix(loss=f"{last['total']:.3f}")
                bar.update()
                if max_steps is not None and state.step >= max_steps:
                    break
        skip = 0
        finished_epoch = state.step >= (epoch + 1) * steps_per_epoch
        if finished_epoch:
            state.epoch = epoch + 1
        state.scaler = scaler.state_dict()  # where it is saved, not per step: it copies the scale to the host
        # A learning rate too high can overflow the weights in a step whose loss and gradients were finite.
        bad = _non_finite_weight(model)
        if bad is not None:
            raise Diverged(state.step, f"weight {bad} is not finite after the update", latest)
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
