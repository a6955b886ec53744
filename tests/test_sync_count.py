"""SyncCounter: known op sequences give known counts; ops that need no host round trip count 0."""

from __future__ import annotations

import inspect

import numpy as np
import torch

from btc_model.boxes import Boxes
from btc_model.detector import BtcDet
from btc_model.sparse import build_conv, build_subm, build_transpose
from btc_model.sync_count import SyncCounter


def test_sync_ops_count_one_each():
    x = torch.arange(10.0)
    y = x.clone()
    mask = x > 3
    repeats = torch.tensor([1, 2, 0])
    with SyncCounter() as c:
        torch.nonzero(x)
        x[mask]
        torch.masked_select(x, mask)
        torch.unique(x)
        torch.unique(x, return_inverse=True, dim=0)
        torch.unique_consecutive(x)
        x.max().item()
        bool(mask.any())
        int(x[2])
        float(x[3])
        torch.equal(x, y)
        x.tolist()
        x.cpu()
        x.to("cpu")
        torch.repeat_interleave(repeats)
        torch.bincount(repeats)
        y[mask] = x[:6]  # a device value: the bool mask is resolved by a nonzero
        y.masked_fill_(mask, x[0])  # CUDA reads the 0-dim device value back
        torch.tensor([1.0, 2.0], device=x.device)  # host data copied to the device
        torch.as_tensor(np.ones(2), device=x.device)
        torch.from_numpy(np.ones(2)).to(x.device)
        x[torch.tensor([1, 3])]  # CUDA copies the host index to the device first
    assert dict(c.counts) == {"nonzero": 1, "index (bool mask)": 1, "masked_select": 1, "unique": 3, "item": 4,
                              "equal": 1, "tolist": 1, "copy to host": 2, "repeat_interleave": 1, "bincount": 1,
                              "index_put (bool mask)": 1, "masked_fill (device value)": 1, "copy to device": 4}
    assert c.total == 22


def test_ops_without_a_round_trip_count_zero():
    x = torch.arange(10.0)
    mask = x > 3
    with SyncCounter() as c:
        y = (x * 2 + 1).sort().values
        torch.searchsorted(y, x)
        x[torch.arange(1, 4, 2, device=x.device)]
        x.index_select(0, torch.arange(3, device=x.device))
        torch.nonzero_static(mask, size=6)
        torch.repeat_interleave(torch.ones(3, dtype=torch.long, device=x.device), output_size=3)
        x.topk(3)
        x.cumsum(0)
        y = x.clone()
        y[mask] = 0.5  # a Python scalar: CUDA takes the masked_fill path, which needs no nonzero
        y.masked_fill_(mask, 2.0)
        x.to(x.device)  # already there
        x.to(torch.float64)
        torch.zeros(3, device=x.device)
        torch.tensor(1.0) * x  # a 0-dim host tensor is passed to a kernel by value
    assert c.total == 0, dict(c.counts)


def test_host_tensors_read_freely():
    """What .cpu() returns, host factories and ops on host tensors alone are host tensors: reading them is no
    sync, moving them to the device is one copy."""
    x = torch.arange(10)
    with SyncCounter() as c:
        host = x.cpu()
        int(host[3] + 1)
        host.tolist()
        made = torch.arange(5)
        bool((made > 2).any())
        np.asarray(torch.from_numpy(np.arange(3)).numpy())
        back = host.to(x.device)
        assert not c.is_host(back)
        copied = torch.tensor([4, 5], device=x.device)
        int(x[copied][0])
        int(x[0])  # x itself stays a device tensor
    assert dict(c.counts) == {"copy to host": 1, "copy to device": 2, "item": 2}
    assert host is not x and torch.equal(host, x) and c.is_host(host) and not c.is_host(x)


def test_backward_of_a_bool_mask_index_counts_too():
    w = torch.arange(6.0, requires_grad=True)
    with SyncCounter() as c:
        w[w.detach() > 2].sum().backward()
    assert dict(c.counts) == {"index (bool mask)": 1, "index_put (bool mask)": 1}
    assert c.sites["index_put (bool mask)", "?"] == 1  # inside autograd: no btc_model frame


def test_sites_name_the_calling_line():
    boxes = Boxes(torch.zeros(4, 7), torch.arange(4.0), torch.ones(4, dtype=torch.long))
    with SyncCounter() as c:
        boxes.select(boxes.scores > 1)
    lines, start = inspect.getsourcelines(Boxes.select)
    line = start + next(i for i, text in enumerate(lines) if "self.boxes[index]" in text)
    assert c.sites == {("index (bool mask)", f"btc_model/boxes.py:{line}"): 3}


def test_loss_values_read_every_term_in_one_copy():
    terms = {"a": torch.tensor(0.1, requires_grad=True) * 3, "b": torch.tensor(2.5), "c": torch.tensor(1e-8)}
    with SyncCounter() as c:
        values = BtcDet.loss_values(terms)
    assert values == {k: float(v.detach()) for k, v in terms.items()}
    assert dict(c.counts) == {"tolist": 1}


def test_non_blocking_copies_from_pageable_memory_count():
    """Only pinned memory lets a copy skip the wait, and a CPU run has none."""
    with SyncCounter() as c:
        host = c.mark_host(torch.ones(3))
        host.to(torch.device("cpu"), non_blocking=True)
    assert dict(c.counts) == {"copy to device": 1}


def test_a_gpu_rulebook_reads_the_host_once():
    """The torch (GPU) rulebook builders read their pair counts (and a strided one its number of output
    sites) to the host in one copy per rulebook."""
    g = torch.Generator().manual_seed(0)
    shape = (6, 7, 8)
    flat = torch.randperm(2 * 6 * 7 * 8, generator=g)[:150]
    indices = torch.stack([flat // 336, flat // 56 % 6, flat // 8 % 7, flat % 8], dim=1).int()
    builds = [lambda: build_subm(indices, shape, (3, 3, 3), cpu_builder=False),
              lambda: build_conv(indices, shape, (3, 3, 3), (2, 2, 2), (1, 1, 1), cpu_builder=False),
              lambda: build_transpose(indices, shape, (3, 3, 3), (2, 2, 2), (1, 1, 1), cpu_builder=False)]
    for build in builds:
        with SyncCounter() as c:
            build()
        assert dict(c.counts) == {"tolist": 1}
