"""StageTimer synchronises a CUDA device at both ends of every stage, so asynchronous kernels are charged to
the stage that queued them, and never touches CUDA when it times CPU work."""

from __future__ import annotations

import pytest
import torch

from btc_model.timing import StageTimer


@pytest.fixture
def sync_calls(monkeypatch) -> list:
    calls: list = []
    monkeypatch.setattr(torch.cuda, "synchronize", lambda device=None: calls.append(device))
    return calls


def test_cuda_stages_synchronise_at_each_boundary(sync_calls):
    timer = StageTimer("cuda:0")
    with timer("a"):
        assert sync_calls == [torch.device("cuda:0")]  # the work queued before the stage is not charged to it
    with timer("b"), timer("c"):
        pass
    assert sync_calls == [torch.device("cuda:0")] * 6
    assert set(timer.seconds) == {"a", "b", "c"}


def test_a_failing_stage_is_still_closed_with_a_synchronisation(sync_calls):
    timer = StageTimer(torch.device("cuda"))
    with pytest.raises(RuntimeError), timer("a"):
        raise RuntimeError("stage failed")
    assert len(sync_calls) == 2 and "a" in timer.seconds


def test_cpu_stages_never_synchronise(sync_calls):
    timer = StageTimer()
    for _ in range(3):
        with timer("a"):
            pass
    assert sync_calls == [] and list(timer.seconds) == ["a"]
