"""BtcDet against its base detector BtcDet_1 (no Omega, nothing fused), and optionally other variants (BtcDet_2:
the binary R_OC u R_SM map fused instead of P(O_S); BtcDet_6: P(O_S) in Psi only, not in the ROI head), over
several seeds on heavily occluded synthetic scenes; plus the full model's inference time on a real KITTI frame.

    python benchmarks/bench_ablation.py [--seeds 0 1 2] [--variants BtcDet BtcDet_1] [--frames 192]
                                        [--epochs 32] [--jobs 2] [--threads 1] [--out DIR]

A seed fixes both the scenes (the synthetic writer's seed) and the run (the config's seed: initialisation, data
order, augmentation), so seed S of every variant trains on the same frames in the same order. Each variant uses
the same config apart from its occupancy fields. Runs go to --jobs spawned processes at --threads torch threads
each. With --out DIR the sweep can be stopped and continued, at any later time: DIR keeps the scenes, each
run's checkpoints (DIR/train/VARIANT-seedS, one per epoch) and each finished run's record
(DIR/runs/VARIANT-seedS.json). A rerun skips the finished runs and resumes the others from their last epoch's
checkpoint, exactly: a resumed run's record equals an uninterrupted one's. DIR/settings.json holds the settings
(config file and its contents, frames, epochs); a rerun with other settings is refused. Once a run's record is
written, its per-epoch checkpoints are deleted (latest.pt, log.jsonl and commit.txt stay). Each record names the
commit it was trained at (both, "A -> B", for a run started at A and resumed at B), and the report says when its
records come from more than one.

The report gives each run, mean +- sample std per variant, and the paired difference BtcDet - other per seed:
a claim holds only as far as every seed's difference supports it. Paper Tables 4 and 5 (3D AP R11, Car moderate,
KITTI val): BtcDet 86.57, BtcDet_1 83.71, BtcDet_2 84.01, BtcDet_6 85.72 (PAPER_R11 has them all).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import json
import os
import shutil
import statistics
import subprocess
import tempfile
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

import torch

from btc_model.config import config_from_dict, load_config
from btc_model.data.collate import collate
from btc_model.data.dataset import DataSources
from btc_model.demo import KittiDemo, VariantRun, run_demo
from btc_model.detector import BtcDet
from btc_model.infer import evaluate_model
from btc_model.train import dataset_from_config, load_checkpoint, train, usable_cpus
from btc_prep.gtdb import build_gtdb
from btc_prep.runtime import write_bytes_atomic
from btc_prep.synth import write_dataset
from btc_prep.synth_scene import SynthConfig

REPO = Path(__file__).resolve().parents[1]
# Paper Tables 4 and 5: final boxes, 3D AP R11, KITTI val Car moderate.
PAPER_R11 = {"BtcDet": 86.57, "BtcDet_1": 83.71, "BtcDet_2": 84.01, "BtcDet_3": 86.03, "BtcDet_4": 85.59,
             "BtcDet_5": 84.50, "BtcDet_6": 85.72, "BtcDet_7": 85.73, "BtcDet_8": 86.11}
DEMO_VARIANTS = ("BtcDet", *KittiDemo().compare_with)
METRICS = (("3D R40", "ap3d_r40"), ("3D R11", "ap3d_r11"), ("BEV R40", "apbev_r40"), ("recall@0.7", "recall07"))
# The demo's comparison: also the proposals' recall at 3D IoU 0.7 (the RPN's part).
DEMO_METRICS = (*METRICS, ("prop r@0.7", "proposal_recall07"))


def heavy_occlusion(frames: int, seed: int, x_max: float) -> SynthConfig:
    return dataclasses.replace(SynthConfig(), frames=frames, seed=seed, train_fraction=0.5,
                               distance_range=(5.0, 0.95 * x_max), cars=(5, 10), parked_cars=(3, 8),
                               walls=(1, 4), bushes=(2, 6), poles=(2, 8))


def variant_config(path: Path, variant: str, epochs: int, seed: int):
    raw = tomllib.loads(path.read_text())
    raw["variant"] = variant
    raw["seed"] = seed
    raw.setdefault("optim", {})["epochs"] = epochs
    return config_from_dict(raw)


def prepare_scenes(root: Path, frames: int, seed: int, x_max: float, workers: int) -> DataSources:
    """The seed's scenes and their GT database under root; kept from an earlier call when complete (the val
    table is written last, and DIR/settings.json vouches that they were made with these settings)."""
    sources = DataSources(root / "data", root / "gtdb", "train")
    if (root / "gtdb" / "frames_val.parquet").is_file():
        return sources
    write_dataset(root / "data", heavy_occlusion(frames, seed, x_max), progress=False, workers=workers)
    for split in ("train", "val"):
        build_gtdb(root / "data", split, root / "gtdb")
    return sources


def check_settings(out: Path, settings: dict) -> None:
    """Everything in out (scenes, checkpoints, records) was made with `settings`: out/settings.json is written
    on first use, and a later call with other settings is refused."""
    if out.exists() and not out.is_dir():
        raise SystemExit(f"error: {out}: is a file, not a folder; give --out a folder")
    path = out / "settings.json"
    if not path.is_file() and (out / "runs").exists():
        raise SystemExit(f"error: {out}: holds runs but no settings.json (made by an older bench_ablation); use "
                         "another --out")
    if not path.is_file():
        write_bytes_atomic(path, (json.dumps(settings, indent=1, sort_keys=True) + "\n").encode())
        return
    kept = json.loads(path.read_text())
    if kept != settings:
        changed = ", ".join(k for k in sorted(set(kept) | set(settings)) if kept.get(k) != settings.get(k))
        raise SystemExit(f"error: {path}: this folder's runs were made with other settings ({changed} differ); "
                         "use another --out")


def source_commit() -> str:
    """The commit of this checkout ("+dirty" when the code has uncommitted changes), or "unknown"."""
    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(REPO), *args], capture_output=True, text=True, check=True).stdout
    try:
        dirty = git("status", "--porcelain", "--", "btc_model", "btc_prep", "benchmarks").strip()
        return git("rev-parse", "--short", "HEAD").strip() + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def run_variant(task: tuple) -> dict:
    """Train one (variant, seed), resuming from the checkpoint its work folder holds, and evaluate it on the
    held-out frames; the record the report is made of."""
    settings, variant, seed, sources, work, threads, commit = task
    torch.set_num_threads(threads)
    config = variant_config(Path(settings["config"]), variant, settings["epochs"], seed)
    latest, started_at = work / "latest.pt", work / "commit.txt"
    resuming = latest.is_file()
    resumed_at = load_checkpoint(latest)["step"] if resuming else 0
    if not resuming:
        (work / "log.jsonl").unlink(missing_ok=True)  # a run stopped before its first checkpoint starts over
        write_bytes_atomic(started_at, f"{commit}\n".encode())
    # A run resumed at another commit than it started at is named by both: its steps ran on two versions.
    first = started_at.read_text().strip() if started_at.is_file() else commit
    commit = commit if first == commit else f"{first} -> {commit}"
    t0 = time.perf_counter()
    run = train(config, sources, work, resume=resuming, progress=False)
    seconds = time.perf_counter() - t0
    val = dataset_from_config(config, dataclasses.replace(sources, split="val"), training=False)
    result, inference = evaluate_model(run.model.eval(), val)
    f1 = next((m.f1 for m in inference.occupancy if abs(m.threshold - 0.5) < 1e-9), None)
    return {"settings": settings, "variant": variant, "seed": seed, "steps": run.state.step,
            "ap3d_r40": result.ap("Car", "3d", "moderate", recall_points=40) or 0.0,
            "ap3d_r11": result.ap("Car", "3d", "moderate", recall_points=11) or 0.0,
            "apbev_r40": result.ap("Car", "bev", "moderate", recall_points=40) or 0.0,
            "recall07": inference.recall[0.7], "occ_f1": f1, "train_seconds": round(seconds, 1),
            "resumed_at_step": resumed_at, "threads": threads, "commit": commit}


@torch.no_grad()
def inference_seconds(config_path: Path, kitti: Path, frame: str, seed: int, repeats: int = 3) -> tuple[float, int] | None:
    """(best seconds per frame, P(O_S)_perp voxels fused into Psi) of the untrained model; the second says how
    much work the random Omega adds (an untrained Omega may fuse nothing or up to max_fused_voxels)."""
    if not (kitti / "ImageSets" / "val.txt").is_file():
        return None
    config = load_config(config_path)
    torch.manual_seed(seed)
    model = BtcDet(config).eval()
    with tempfile.TemporaryDirectory() as tmp:
        split = "train" if frame in (kitti / "ImageSets" / "train.txt").read_text().split() else "val"
        build_gtdb(kitti, split, tmp)
        dataset = dataset_from_config(config, DataSources(kitti, Path(tmp), split), training=False)
        index = dataset.frame_ids().index(frame)
        times, fused = [], 0
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            batch = collate([dataset[index]])
            output = model(batch)
            model.detect(output)
            times.append(time.perf_counter() - t0)
            fused = 0 if output.occupancy_cartesian is None else output.occupancy_cartesian.num_sites
    return min(times[1:]), fused


def mean_std(values: list[float]) -> str:
    std = statistics.stdev(values) if len(values) > 1 else float("nan")
    return f"{statistics.fmean(values):6.2f} +- {std:5.2f}"


def report(records: list[dict], seeds: list[int], variants: list[str], metrics=METRICS, compared=METRICS[:3]) -> None:
    by = {(r["variant"], r["seed"]): r for r in records}
    print(f"{'variant':<10}{'seed':>5}{'steps':>7}" + "".join(f"{name:>12}" for name, _ in metrics)
          + f"{'occ F1@0.5':>12}{'train s':>9}")
    for variant in variants:
        for seed in seeds:
            r = by[(variant, seed)]
            f1 = "-" if r["occ_f1"] is None else f"{r['occ_f1']:.2f}"
            print(f"{variant:<10}{seed:>5}{r['steps']:>7}" + "".join(f"{r[key]:>12.2f}" for _, key in metrics)
                  + f"{f1:>12}{r['train_seconds']:>9.0f}")
    print(f"\nmean +- sample std over seeds {seeds}")
    print(f"{'variant':<10}" + "".join(f"{name:>18}" for name, _ in metrics) + f"{'paper R11':>11}")
    for variant in variants:
        print(f"{variant:<10}" + "".join(f"{mean_std([by[(variant, s)][key] for s in seeds]):>18}"
                                         for _, key in metrics) + f"{PAPER_R11.get(variant, float('nan')):>11.2f}")
    resumed = [f"{r['variant']} seed {r['seed']} (at step {r['resumed_at_step']})" for r in records
               if r["resumed_at_step"]]
    if resumed:
        print("train s counts only the last call's part of the runs resumed from a checkpoint: " + ", ".join(resumed))
    commits = sorted({r["commit"] for r in records})
    if len(commits) > 1:
        print("the records come from more than one commit: " + ", ".join(
            f"{c} ({sum(r['commit'] == c for r in records)} runs)" for c in commits))
    if "BtcDet" not in variants:
        return
    for other in (v for v in variants if v != "BtcDet"):
        print(f"\npaired difference BtcDet - {other} (paper R11: "
              f"{PAPER_R11['BtcDet'] - PAPER_R11.get(other, float('nan')):+.2f})")
        print(f"{'metric':<12}" + "".join(f"{'seed ' + str(s):>10}" for s in seeds) + f"{'mean +- std':>18}"
              + f"{'seeds > 0':>11}")
        for name, key in compared:
            diffs = [by[("BtcDet", s)][key] - by[(other, s)][key] for s in seeds]
            print(f"{name:<12}" + "".join(f"{d:>+10.2f}" for d in diffs) + f"{mean_std(diffs):>18}"
                  + f"{sum(d > 0 for d in diffs):>8d}/{len(diffs)}")


def sweep(out: Path, settings: dict, seeds: list[int], variants: list[str], jobs: int,
          threads: int) -> tuple[list[dict], int]:
    """(records of every (variant, seed), runs trained by this call): the runs without a record in out/runs
    are trained (resumed where out/train holds their checkpoint) in `jobs` processes."""
    check_settings(out, settings)
    records, todo = [], []
    for seed in seeds:
        for variant in variants:
            path = out / "runs" / f"{variant}-seed{seed}.json"
            (records.append(json.loads(path.read_text())) if path.is_file() else todo.append((variant, seed)))
    x_max = load_config(settings["config"]).data.point_cloud_range[3]
    sources = {seed: prepare_scenes(out / f"scenes-seed{seed}", settings["frames"], seed, x_max, jobs)
               for seed in sorted({s for _, s in todo})}
    commit = source_commit()
    tasks = [(settings, v, s, sources[s], out / "train" / f"{v}-seed{s}", threads, commit) for v, s in todo]
    os.environ["OMP_NUM_THREADS"] = str(threads)
    with ProcessPoolExecutor(max(1, min(jobs, len(tasks) or 1)), mp_context=get_context("spawn")) as pool:
        for future in as_completed([pool.submit(run_variant, task) for task in tasks]):
            record = future.result()
            name = f"{record['variant']}-seed{record['seed']}"
            write_bytes_atomic(out / "runs" / f"{name}.json", (json.dumps(record, indent=1) + "\n").encode())
            for checkpoint in (out / "train" / name).glob("checkpoint_epoch_*.pt"):
                checkpoint.unlink()  # the record is what the report reads; latest.pt, log.jsonl, commit.txt stay
            records.append(record)
            resumed = f", resumed at step {record['resumed_at_step']}" if record["resumed_at_step"] else ""
            print(f"done: {record['variant']} seed {record['seed']}: 3D R40 {record['ap3d_r40']:.2f} "
                  f"({record['train_seconds']:.0f} s{resumed})", flush=True)
    return records, len(tasks)


def demo_record(run: VariantRun, seed: int, wall: float, commit: str) -> dict:
    """A demo run as a sweep record (the report's fields), plus the wall time of its whole demo."""
    extra = run.result.extra
    f1 = extra.get("occupancy t=0.5", {}).get("f1")
    return {"settings": {"demo": True}, "variant": run.variant, "seed": seed, "steps": run.steps,
            "ap3d_r40": run.result.ap("Car", "3d", "moderate", recall_points=40) or 0.0,
            "ap3d_r11": run.result.ap("Car", "3d", "moderate", recall_points=11) or 0.0,
            "apbev_r40": run.result.ap("Car", "bev", "moderate", recall_points=40) or 0.0,
            "recall07": extra["detection recall (3D IoU)"]["recall@0.7"],
            "proposal_recall07": extra["proposal recall (3D IoU)"]["recall@0.7"], "occ_f1": f1,
            "train_seconds": round(run.train_seconds, 1), "resumed_at_step": 0, "threads": run.threads,
            "demo_seconds": round(wall, 1), "commit": commit}


def demo_sweep(out: Path, seeds: list[int]) -> tuple[list[dict], int]:
    """(records, demos run by this call): `./run.sh demo --seed S` (BtcDet and its BtcDet_1 beside it) for each
    seed without a record in out/runs, in out/demo-seedS, timed from synth to figures."""
    check_settings(out, {"demo": True})
    records, ran, commit = [], 0, source_commit()
    for seed in seeds:
        paths = [out / "runs" / f"{v}-seed{seed}.json" for v in DEMO_VARIANTS]
        if all(p.is_file() for p in paths):
            records += [json.loads(p.read_text()) for p in paths]
            continue
        work = out / f"demo-seed{seed}"
        if work.exists():
            shutil.rmtree(work)  # a demo cut short is timed again from its start
        t0 = time.perf_counter()
        demo = run_demo(work, seed=seed, progress=False, log=lambda *_: None)
        wall = time.perf_counter() - t0
        ran += 1
        for path, run in zip(paths, demo.runs):
            record = demo_record(run, seed, wall, commit)
            write_bytes_atomic(path, (json.dumps(record, indent=1) + "\n").encode())
            records.append(record)
        print(f"done: demo seed {seed}: {wall:.0f} s; " + ", ".join(
            f"{r['variant']} 3D R40 {r['ap3d_r40']:.2f}" for r in records[-len(paths):]), flush=True)
    return records, ran


SWEEP_DEFAULTS = {"config": str(REPO / "btc_model" / "configs" / "synth_tiny.toml"), "frames": 192, "epochs": 32,
                  "variants": ["BtcDet", "BtcDet_1"], "jobs": 2, "threads": 1}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demo", action="store_true",
                        help="run the KITTI demo (./run.sh demo --seed S: BtcDet and BtcDet_1 side by side, its "
                             "scenes, frames and schedule) for each seed instead of the sweep")
    d = SWEEP_DEFAULTS
    parser.add_argument("--config", help=f"default {Path(d['config']).name}")
    parser.add_argument("--frames", type=int, help=f"half train, half held-out (default {d['frames']})")
    parser.add_argument("--epochs", type=int, help=f"default {d['epochs']}")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--variants", nargs="+", help=f"default {' '.join(d['variants'])}")
    parser.add_argument("--jobs", type=int, help=f"runs side by side, each in its own process (default {d['jobs']})")
    parser.add_argument("--threads", type=int, help="torch threads per training run (the inference timing uses "
                                                    f"torch's default; default {d['threads']})")
    parser.add_argument("--out", help="keep the scenes, checkpoints and records here: a rerun skips finished runs and resumes the others")
    parser.add_argument("--kitti", default=str(REPO.parent / "shared" / "kitti_sample"))
    parser.add_argument("--kitti-config", default=str(REPO / "btc_model" / "configs" / "kitti_car.toml"))
    parser.add_argument("--frame", default="000008")
    args = parser.parse_args()
    seeds = list(dict.fromkeys(args.seeds))
    if args.demo:
        given = [f"--{k}" for k in d if getattr(args, k) is not None]
        if given:
            parser.error(f"--demo runs the demo's own settings; {', '.join(given)} belong to the sweep")
        with contextlib.ExitStack() as stack:
            out = Path(args.out) if args.out else Path(stack.enter_context(tempfile.TemporaryDirectory()))
            records, ran = demo_sweep(out, seeds)
        walls = sorted({r["demo_seconds"] for r in records})
        print(f"\nthe KITTI demo (./run.sh demo --seed S) for seeds {seeds}: {ran} demos this call; each took "
              f"{walls[0]:.0f}-{walls[-1]:.0f} s from synth to figures, {usable_cpus()} cores; Car "
              "moderate, AP at IoU 0.7 on its val frames")
        report(records, seeds, list(DEMO_VARIANTS), DEMO_METRICS,
               (DEMO_METRICS[0], DEMO_METRICS[2], DEMO_METRICS[4]))
        return
    for name, default in d.items():
        if getattr(args, name) is None:
            setattr(args, name, default)
    for name in ("epochs", "jobs", "threads"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be at least 1, got {getattr(args, name)}")
    if args.frames < 2:
        parser.error("--frames must be at least 2 (half train, half held-out)")
    config_path = Path(args.config).resolve()
    settings = {"config": str(config_path), "config_sha256": hashlib.sha256(config_path.read_bytes()).hexdigest(),
                "frames": args.frames, "epochs": args.epochs}
    variants = list(dict.fromkeys(args.variants))
    for variant in variants:
        variant_config(config_path, variant, args.epochs, seeds[0])  # an unknown variant fails before any work

    with contextlib.ExitStack() as stack:
        out = Path(args.out) if args.out else Path(stack.enter_context(tempfile.TemporaryDirectory()))
        t0 = time.perf_counter()
        records, ran = sweep(out, settings, seeds, variants, args.jobs, args.threads)
        wall = time.perf_counter() - t0

    print(f"\nsynthetic heavy-occlusion split: {args.frames // 2} train / {args.frames - args.frames // 2} held-out "
          f"frames, {args.epochs} epochs, config {config_path.name}, Car moderate, AP at IoU 0.7; {ran} runs "
          f"this call in {wall:.0f} s wall ({args.jobs} jobs x {args.threads} threads)")
    report(records, seeds, variants)
    timing = inference_seconds(Path(args.kitti_config), Path(args.kitti), args.frame, seeds[0])
    if timing is not None:
        print(f"\nfull model ({Path(args.kitti_config).name}, untrained, seed {seeds[0]}) inference on KITTI "
              f"{args.frame}, {torch.get_num_threads()} threads: {timing[0]:.2f} s per frame (target <= 1.5 s), "
              f"{timing[1]} occupancy voxels fused into Psi")


if __name__ == "__main__":
    main()
