"""What pinning MKL's and oneDNN's CPU code paths costs: the same fixed-seed training steps of the tiny config,
each setting in its own process, with the seconds and the losses they end at.

    python benchmarks/bench_reproducible.py [--steps 8] [--threads 2]

Other CPUs may print other demo digits because MKL and oneDNN pick kernels (and so summation orders) by the CPU's
instruction set. MKL_CBWR pins MKL's choice (Conditional Numerical Reproducibility); ONEDNN_MAX_CPU_ISA caps
oneDNN's. The baseline is the default, measured in the same run. Equal final losses across settings on one
machine say nothing about other machines: the point of the pinned rows is their cost here.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SETTINGS = {
    "default": {},
    "MKL_CBWR=COMPATIBLE": {"MKL_CBWR": "COMPATIBLE"},
    "MKL_CBWR=AVX2 + ONEDNN_MAX_CPU_ISA=AVX2": {"MKL_CBWR": "AVX2", "ONEDNN_MAX_CPU_ISA": "AVX2"},
}

_CHILD = """
import json, sys, time, dataclasses
from pathlib import Path
import torch
sys.path.insert(0, sys.argv[4])
from conftest import synth_sources, tiny_config_tables
from btc_model.config import config_from_dict
from btc_model.train import train
torch.set_num_threads(int(sys.argv[3]))
work = Path(sys.argv[1])
sources = synth_sources(work / "synth")
config = config_from_dict(tiny_config_tables({"optim": {"batch_size": 1, "epochs": 8}}))
train(config, sources, work / "warm", max_steps=1, progress=False)  # JIT and allocator warm-up
t0 = time.perf_counter()
result = train(config, sources, work / "run", max_steps=int(sys.argv[2]), progress=False)
print(json.dumps({"seconds": time.perf_counter() - t0, "loss": result.last_losses["total"]}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=8)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=3, help="rounds over all settings, interleaved; best taken")
    args = ap.parse_args()
    rows: dict[str, dict] = {}
    for _ in range(args.rounds):
        for name, env in SETTINGS.items():
            with tempfile.TemporaryDirectory() as tmp:
                res = subprocess.run([sys.executable, "-c", _CHILD, tmp, str(args.steps), str(args.threads),
                                      str(REPO / "tests")], cwd=REPO, env={**os.environ, **env},
                                     capture_output=True, text=True, check=True)
            run = json.loads(res.stdout.strip().splitlines()[-1])
            if name in rows and rows[name]["loss"] != run["loss"]:
                sys.exit(f"{name}: the loss changed between rounds ({rows[name]['loss']} vs {run['loss']})")
            if name not in rows or run["seconds"] < rows[name]["seconds"]:
                rows[name] = run
    base = rows["default"]["seconds"]
    print(f"{args.steps} training steps of synth_tiny on 2 synthetic frames, {args.threads} torch threads, "
          f"best of {args.rounds} interleaved rounds")
    print("| setting | seconds | vs default | final loss |\n|---|---:|---:|---:|")
    for name, r in rows.items():
        print(f"| {name} | {r['seconds']:.2f} | {r['seconds'] / base:.2f}x | {r['loss']:.6f} |")


if __name__ == "__main__":
    main()
