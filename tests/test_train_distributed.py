"""btc-train's GPU paths, checked on the CPU with CUDA mocked: under torchrun each process takes its own GPU,
batches are page-locked for CUDA, and checkpoints carry the CUDA generators. (Real DDP training over two gloo
processes: tests/test_detector.py::test_ddp_two_cpu_processes_gloo.)"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
from torch.utils.data._utils.pin_memory import pin_memory

import btc_model.train as train_module
from btc_model.config import load_config
from btc_model.data.collate import Batch
from btc_model.detector import BtcDet
from btc_model.train import TrainState, build_optimizer, load_checkpoint, loader_options, save_checkpoint
from btc_prep.errors import InputError


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _mock_cuda(monkeypatch: pytest.MonkeyPatch, devices: int) -> list[str]:
    """CUDA with `devices` GPUs, as far as choosing one goes; returns the devices made current, in order."""
    current: list[str] = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: devices)
    monkeypatch.setattr(torch.cuda, "set_device", lambda device: current.append(str(device)))
    return current


def _rank(rank: int, world: int, port: int, out: str) -> None:
    """One torchrun process on a machine with `world` GPUs: what it chose, written to out/rank{rank}.json."""
    os.environ.update(RANK=str(rank), LOCAL_RANK=str(rank), WORLD_SIZE=str(world), LOCAL_WORLD_SIZE=str(world),
                      MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    monkeypatch = pytest.MonkeyPatch()
    current = _mock_cuda(monkeypatch, world)
    backends: list[str] = []
    real_init = dist.init_process_group

    def init(backend: str, **kwargs) -> None:
        backends.append(backend)
        real_init("gloo", **kwargs)  # NCCL needs real GPUs; gloo carries the same collectives here

    monkeypatch.setattr(dist, "init_process_group", init)
    try:
        got_rank, got_world, device = train_module._distributed("cuda")
        ranks = [torch.zeros(1) for _ in range(world)]
        dist.all_gather(ranks, torch.tensor([float(got_rank)]))  # the group joins the processes
        record = {"rank": got_rank, "world": got_world, "device": str(device), "current": current,
                  "backends": backends, "ddp": train_module._ddp_options(device),
                  "group": [int(r) for r in ranks], "workers": train_module.default_workers()}
    finally:
        monkeypatch.undo()
        dist.destroy_process_group()
    (Path(out) / f"rank{rank}.json").write_text(json.dumps(record))


def test_each_torchrun_process_takes_its_own_gpu(tmp_path):
    # fork: the processes start with this one's imports (spawn spends seconds on importing torch again)
    torch.multiprocessing.start_processes(_rank, args=(2, _free_port(), str(tmp_path)), nprocs=2,
                                          start_method="fork")
    cores = len(os.sched_getaffinity(0))
    for rank in (0, 1):
        record = json.loads((tmp_path / f"rank{rank}.json").read_text())
        assert record == {"rank": rank, "world": 2, "device": f"cuda:{rank}", "current": [f"cuda:{rank}"],
                          "backends": ["nccl"], "ddp": {"device_ids": [rank], "output_device": rank},
                          "group": [0, 1], "workers": max(0, min(4, cores // 2 - 1))}


def test_a_process_without_its_gpu_is_refused(monkeypatch):
    current = _mock_cuda(monkeypatch, 2)
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.delenv("LOCAL_RANK", raising=False)
    with pytest.raises(InputError, match="^LOCAL_RANK: not set, but WORLD_SIZE is 4: start the processes with torchrun"):
        train_module._distributed("cuda")
    monkeypatch.setenv("LOCAL_RANK", "2")
    with pytest.raises(InputError, match=r"^LOCAL_RANK: 2, but 2 CUDA devices are visible: start at most 2 processes "
                                         r"per machine \(torchrun --nproc_per_node\)$"):
        train_module._distributed("cuda")
    assert current == [] and not dist.is_initialized()


def test_one_process_keeps_the_device_it_was_given(monkeypatch):
    current = _mock_cuda(monkeypatch, 2)
    monkeypatch.delenv("WORLD_SIZE", raising=False)
    assert train_module._distributed("cuda:1") == (0, 1, torch.device("cuda:1"))
    assert train_module._distributed("cpu") == (0, 1, torch.device("cpu"))
    assert current == [] and train_module._ddp_options(torch.device("cpu")) == {}


def test_default_workers_leave_a_core_to_each_process(monkeypatch):
    for cores, processes, workers in ((2, 1, 1), (1, 1, 0), (16, 1, 4), (16, 4, 3), (16, 8, 1), (4, 8, 0)):
        monkeypatch.setattr(os, "sched_getaffinity", lambda pid, n=cores: set(range(n)))
        monkeypatch.setenv("LOCAL_WORLD_SIZE", str(processes))
        assert train_module.default_workers() == workers, (cores, processes)


def _batch() -> Batch:
    t = lambda *shape: torch.zeros(shape)
    return Batch(frame_ids=["a", "b"], voxel_coords=t(3, 4), voxel_features=t(3, 4), spherical_coords=t(2, 4),
                 spherical_features=t(2, 4), gt_boxes=[t(1, 7), t(0, 7)], gt_labels=[t(1), t(0)], rotation=t(2),
                 regions=t(2, 1, 1, 1), occupancy_label=t(2, 1, 1, 1), occupancy_weight=t(2, 1, 1, 1),
                 calibs=[None, None], points=[t(5, 4), t(6, 4)])


def test_batches_are_pinned_for_cuda(monkeypatch):
    assert loader_options(torch.device("cuda", 1), 2) == {"num_workers": 2, "persistent_workers": True,
                                                          "pin_memory": True}
    assert loader_options(torch.device("cpu"), 0) == {"num_workers": 0, "persistent_workers": False,
                                                      "pin_memory": False}
    pinned: list[int] = []
    monkeypatch.setattr(torch.Tensor, "pin_memory", lambda t: pinned.append(id(t)) or t.clone())
    batch = _batch()
    tensors = [v for v in vars(batch).values() if isinstance(v, torch.Tensor)] + \
        [t for v in vars(batch).values() if isinstance(v, list) for t in v if isinstance(t, torch.Tensor)]
    out = pin_memory(batch)  # what the DataLoader's pinning thread calls
    assert isinstance(out, Batch) and out.frame_ids == batch.frame_ids
    assert sorted(pinned) == sorted(id(t) for t in tensors) and len(tensors) == 14


def test_checkpoint_keeps_the_cuda_generators(tmp_path, monkeypatch):
    config = load_config("synth_tiny")
    model = BtcDet(config)
    optimizer, scheduler = build_optimizer(model, config, 2)
    path = tmp_path / "latest.pt"
    save_checkpoint(path, model, optimizer, scheduler, TrainState(), config)
    assert "cuda" not in load_checkpoint(path)["rng"]  # a CPU run does not start CUDA to ask
    states = [torch.arange(16, dtype=torch.uint8), torch.arange(16, 32, dtype=torch.uint8)]
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.cuda, "get_rng_state_all", lambda: [s.clone() for s in states])
    save_checkpoint(path, model, optimizer, scheduler, TrainState(), config)
    rng = load_checkpoint(path)["rng"]
    restored: list[list[torch.Tensor]] = []
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", restored.append)
    train_module._set_rng_state(rng)
    assert len(restored) == 1 and [s.tolist() for s in restored[0]] == [s.tolist() for s in states]
    del rng["cuda"]  # a checkpoint of a CPU run, or written before the CUDA state was saved
    train_module._set_rng_state(rng)
    assert len(restored) == 1


@pytest.mark.parametrize("frames, batch, world, steps", [(64, 2, 1, 32), (65, 2, 1, 33), (1, 4, 1, 1),
                                                         (65, 4, 2, 17), (3, 2, 4, 1)])
def test_epoch_steps_count_what_each_rank_draws(frames, batch, world, steps):
    """Hand counts: ranks share ceil(frames / world) indices each (the sampler pads by wrapping), in batches of
    batch // world (at least 1); each rank's sampler then yields exactly epoch_steps batches."""
    assert train_module.epoch_steps(frames, batch, world) == steps
    per_rank = [list(train_module.EpochSampler(frames, seed=0, rank=r, world=world)) for r in range(world)]
    assert {len(p) for p in per_rank} == {-(-frames // world)}
    assert -(-len(per_rank[0]) // max(1, batch // world)) == steps
