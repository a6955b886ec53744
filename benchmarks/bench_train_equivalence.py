"""Per-step losses of a fixed-seed training run on the real KITTI sample, to show that a change to the model's
implementation leaves its results the same up to float noise.

    python benchmarks/bench_train_equivalence.py --out /tmp/before.json            # on the old code
    python benchmarks/bench_train_equivalence.py --out /tmp/after.json --compare /tmp/before.json

`train.train` runs --steps optimizer steps (batch 1, the config's optimiser and schedule, one thread by
default so that the summation order is fixed) and the log's losses go to --out as JSON. With --compare, the
table gives each loss term's largest relative difference |new - old| / max(|old|, 1e-6) over all steps, over
the first step (where both runs have the same weights and only the forward / backward differ) and at the last
step, and the time per step of both runs (the old one as recorded, so only comparable on a quiet machine).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import torch

from btc_model.config import load_config
from btc_model.data.dataset import DataSources
from btc_model.train import train
from btc_prep.gtdb import build_gtdb

REPO = Path(__file__).resolve().parents[1]


def run(config_path: str, kitti: Path, steps: int, threads: int) -> dict:
    config = load_config(config_path)
    config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, batch_size=1))
    torch.set_num_threads(threads)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        build_gtdb(kitti, "train", tmp / "gtdb")
        t0 = time.perf_counter()
        train(config, DataSources(kitti, tmp / "gtdb", "train"), tmp / "run", max_steps=steps, progress=False)
        seconds = time.perf_counter() - t0
        records = [json.loads(line) for line in (tmp / "run" / "log.jsonl").read_text().splitlines()]
    losses = [{k: v for k, v in r.items() if k not in ("seconds", "epoch", "step", "lr")} for r in records]
    return {"config": config_path, "steps": steps, "threads": threads, "seconds_per_step": seconds / steps,
            "losses": losses}


def compare(new: dict, old: dict) -> None:
    if len(new["losses"]) != len(old["losses"]):
        raise SystemExit(f"{len(new['losses'])} steps against {len(old['losses'])} recorded")

    def rel(a: float, b: float) -> float:
        return abs(a - b) / max(abs(b), 1e-6)

    print(f"{'term':<10}{'max rel (all)':>16}{'step':>6}{'first step':>14}{'last step':>14}")
    for term in old["losses"][0]:
        diffs = [rel(n[term], o[term]) for n, o in zip(new["losses"], old["losses"])]
        worst = max(range(len(diffs)), key=diffs.__getitem__)
        print(f"{term:<10}{diffs[worst]:>16.2e}{worst + 1:>6}{diffs[0]:>14.2e}{diffs[-1]:>14.2e}")
    print(f"seconds per step: {new['seconds_per_step']:.2f} new, {old['seconds_per_step']:.2f} old "
          f"({new['seconds_per_step'] / old['seconds_per_step']:.2f}x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default=str(REPO / "btc_model" / "configs" / "kitti_car.toml"))
    parser.add_argument("--kitti", default=str(REPO.parent / "shared" / "kitti_sample"))
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", required=True, help="JSON file for this run's per-step losses")
    parser.add_argument("--compare", help="a JSON file written by an earlier run (e.g. on the old code)")
    args = parser.parse_args()
    result = run(args.config, Path(args.kitti), args.steps, args.threads)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    print(f"wrote {args.out}: {args.steps} steps, {result['seconds_per_step']:.2f} s per step")
    if args.compare:
        compare(result, json.loads(Path(args.compare).read_text()))


if __name__ == "__main__":
    main()
