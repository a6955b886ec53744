"""Shared fixtures: the real KITTI sample (../shared/kitti_sample beside the repo, or $BTCDET_KITTI_SAMPLE)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from btc_model.data.dataset import DataSources

REPO = Path(__file__).resolve().parents[1]



def benchmark(name: str):
    """The script benchmarks/NAME.py as a module, imported by name from that folder (it is no package): by name,
    so processes a benchmark spawns can unpickle its functions."""
    import importlib
    import sys

    if str(REPO / "benchmarks") not in sys.path:
        sys.path.insert(0, str(REPO / "benchmarks"))
    return importlib.import_module(name)


def kitti_sample_root() -> Path | None:
    env = os.environ.get("BTCDET_KITTI_SAMPLE")
    root = Path(env) if env else REPO.parent / "shared" / "kitti_sample"
    return root if (root / "ImageSets" / "train.txt").is_file() else None


@pytest.fixture(scope="session")
def kitti_root() -> Path:
    root = kitti_sample_root()
    if root is None:
        pytest.skip("real KITTI sample not found: expected ../shared/kitti_sample beside the repository "
                    "or a path in $BTCDET_KITTI_SAMPLE")
    return root


@pytest.fixture(scope="session")
def sample_gtdb(kitti_root, tmp_path_factory) -> Path:
    """GT database of both splits of the real sample, built once per pytest run (per worker process)."""
    from btc_prep.gtdb import build_gtdb

    out = tmp_path_factory.mktemp("gtdb_sample")
    for split in ("train", "val"):
        build_gtdb(kitti_root, split, out)
    return out


@pytest.fixture
def torch_one_thread():
    """One torch intra-op thread for the test: deterministic sums, and no OpenMP spinning when the machine's
    cores are shared (small tensors gain nothing from more threads)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def synth_sources(root: Path, **synth) -> DataSources:
    """A small ray-cast synthetic train split under `root` with its gtdb: two frames unless `synth` says
    otherwise (SynthConfig fields)."""
    import dataclasses

    from btc_prep.gtdb import build_gtdb
    from btc_prep.synth import write_dataset
    from btc_prep.synth_scene import SynthConfig

    settings = {"frames": 2, "seed": 5, "train_fraction": 1.0, "distance_range": (6.0, 36.0), **synth}
    write_dataset(root, dataclasses.replace(SynthConfig(), **settings), progress=False)
    build_gtdb(root, "train", root / "gtdb")
    return DataSources(root, root / "gtdb", "train")


def tiny_config_tables(base: dict | None = None, **overrides) -> dict:
    """The raw tables of btc_model/configs/synth_tiny.toml, updated from `base` (top-level tables merged) and then
    with dotted-key overrides such as {"optim.lr": 0.1}."""
    import tomllib

    data = tomllib.loads((REPO / "btc_model" / "configs" / "synth_tiny.toml").read_text())
    for table, values in (base or {}).items():
        data.setdefault(table, {}).update(values)
    for dotted, value in overrides.items():
        node = data
        *path, last = dotted.split(".")
        for key in path:
            node = node.setdefault(key, {})
        node[last] = value
    return data


def assert_usage_error(main, argv: list[str], message: str, monkeypatch, capsys) -> None:
    """A script's argparse `main()` run with sys.argv = argv stops with status 2, `message` in its last stderr
    line and nothing on stdout."""
    import sys

    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as stop:
        main()
    out, err = capsys.readouterr()
    assert stop.value.code == 2
    assert message in err.strip().splitlines()[-1]
    assert out == ""
