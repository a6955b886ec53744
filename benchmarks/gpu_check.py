"""Every GPU question in one call (`./run.sh gpu-check`): CUDA tests, the sparse engine against spconv's CUDA
build, a training step and an inference pass of btc_model/configs/kitti_car.toml in fp32 and with the config's
mixed precision (precision = "bf16", or "fp16" without bf16 support) with peak memory, and a short learning
check on synthetic frames. Prints one table; meant to finish in under 8 minutes.

    python benchmarks/gpu_check.py [--budget 480] [--device cuda]

Without CUDA it exits at once (status 1) with a message. `--device cpu` runs the same checks on the CPU, at
small sizes, to test this script itself.
"""

from __future__ import annotations

import argparse
import dataclasses
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))


class Table:
    def __init__(self) -> None:
        self.rows: list[tuple[str, str, str]] = []

    def add(self, check: str, result: str, note: str = "") -> None:
        self.rows.append((check, result, note))
        print(f"  {check}: {result} {note}", flush=True)

    def print(self) -> None:
        width = max(len(r[0]) for r in self.rows)
        rwidth = max(len(r[1]) for r in self.rows)
        print(f"\n| {'check':<{width}} | {'result':<{rwidth}} | note |")
        print(f"|{'-' * (width + 2)}|{'-' * (rwidth + 2)}|------|")
        for check, result, note in self.rows:
            print(f"| {check:<{width}} | {result:<{rwidth}} | {note} |")


def synchronize(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timed(fn, device: str, repeats: int) -> float:
    """Median seconds of fn() after one warm-up."""
    fn()
    synchronize(device)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def cuda_tests(table: Table, timeout: int) -> None:
    """The tests that skip without a GPU (their ids contain 'cuda' or they are marked so)."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "tests/test_sparse.py", "tests/test_boxes.py",
           "tests/test_sparse_spconv.py", "-k", "cuda"]
    try:
        res = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=timeout)
        summary = (res.stdout.strip().splitlines() or ["no output"])[-1]
        table.add("CUDA tests", "pass" if res.returncode == 0 else "FAIL", summary)
    except subprocess.TimeoutExpired:
        table.add("CUDA tests", "TIMEOUT", f"over {timeout} s")


def spconv_cuda(table: Table, device: str, timeout: int):
    """spconv for this CUDA, installed with pip if missing (the GPU machine may have no network)."""
    try:
        import spconv.pytorch  # noqa: F401
    except ImportError:
        package = "spconv-cu" + "".join((torch.version.cuda or "").split(".")[:2]) if torch.version.cuda else ""
        if not package or device == "cpu":
            table.add("spconv install", "skipped", "CPU run" if device == "cpu" else "torch has no CUDA version")
            return None
        try:
            res = subprocess.run([sys.executable, "-m", "pip", "install", "-q", package], capture_output=True,
                                 text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            table.add("spconv install", "skipped", f"pip install {package} ran past {timeout} s")
            return None
        if res.returncode != 0:
            table.add("spconv install", "skipped", f"pip could not install {package}")
            return None
    from bench_sparse import load_spconv

    return load_spconv()


def sparse_engine(table: Table, device: str, repeats: int, budget_left) -> None:
    from bench_sparse import backbone, batch_of, copy_to_spconv, kitti_frame, run_once

    import btc_model.sparse as ours

    sp = spconv_cuda(table, device, timeout=min(120, int(budget_left() / 3)))
    coords, feats = batch_of([kitti_frame("000000")])
    coords, feats = coords.to(device), feats.to(device)
    torch.manual_seed(0)
    net = backbone(ours).to(device)
    t_ours = timed(lambda: run_once(net, "ours", None, coords, feats, 1, True), device, repeats)
    note = ""
    if sp is not None:
        ref = backbone(sp).to(device)
        copy_to_spconv(net, ref)
        t_ref = timed(lambda: run_once(ref, "spconv", sp, coords, feats, 1, True), device, repeats)
        note = f"spconv {1e3 * t_ref:.1f} ms, ratio {t_ours / t_ref:.2f} (target <= 2)"
    table.add("backbone f+b, KITTI 000000", f"{1e3 * t_ours:.1f} ms", note)


def detector_steps(table: Table, device: str, repeats: int, tmp: Path) -> None:
    """A training step and an inference pass of the paper-size Car config on a real frame, fp32 and autocast."""
    from btc_model.config import load_config
    from btc_model.data.collate import collate
    from btc_model.data.dataset import DataSources
    from btc_model.detector import BtcDet
    from btc_model.precision import autocast, float_outputs, grad_scaler
    from btc_model.train import dataset_from_config
    from btc_prep.gtdb import build_gtdb

    kitti = REPO.parent / "shared" / "kitti_sample"
    if not (kitti / "ImageSets" / "train.txt").is_file():
        table.add("kitti_car steps", "skipped", f"no KITTI sample at {kitti}")
        return
    config = load_config(REPO / "btc_model" / "configs" / "kitti_car.toml")
    build_gtdb(kitti, "train", tmp / "gtdb")
    sources = DataSources(kitti, tmp / "gtdb", "train")
    train_batch = collate([dataset_from_config(config, sources, training=True)[0]]).to(device)
    test_batch = collate([dataset_from_config(config, sources, training=False)[0]]).to(device)
    torch.manual_seed(0)
    model = BtcDet(config).to(device)
    mixed = "bf16" if device == "cpu" or torch.cuda.is_bf16_supported() else "fp16"
    # The config's precision switch, as btc-train and btc-eval apply it (fp16 with its GradScaler).
    for run_config in (config, dataclasses.replace(config, precision=mixed)):
        precision = run_config.precision
        scaler = grad_scaler(precision, device)

        def train_step():
            model.train()
            with autocast(precision, device):
                output = model(train_batch)
                loss = model.loss(output, train_batch)["total"]
            model.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()

        @torch.no_grad()
        def infer_step():
            model.eval()
            with autocast(precision, device):
                output = float_outputs(model(test_batch))
            model.detect(output)

        for name, fn in (("train step", train_step), ("inference", infer_step)):
            if device.startswith("cuda"):
                torch.cuda.reset_peak_memory_stats()
            try:
                seconds = timed(fn, device, repeats)
            except Exception as exc:  # noqa: BLE001 - a failing precision mode is a finding, not a crash
                table.add(f"kitti_car {name}, {precision}", "FAIL", f"{type(exc).__name__}: {str(exc)[:80]}")
                continue
            memory = f"peak {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB" if device.startswith("cuda") else \
                "" if precision == "fp32" else "ignored on CPU: fp32"
            table.add(f"kitti_car {name}, {precision}", f"{seconds:.3f} s", memory)


def learning_check(table: Table, device: str, frames: int, epochs: int, tmp: Path) -> None:
    """btc_model/configs/synth_tiny.toml trained on synthetic frames and evaluated on the same frames: it must learn."""
    from btc_model.config import load_config
    from btc_model.data.dataset import DataSources
    from btc_model.infer import evaluate_model
    from btc_model.train import dataset_from_config, train
    from btc_prep.gtdb import build_gtdb
    from btc_prep.synth import write_dataset
    from btc_prep.synth_scene import SynthConfig

    config = load_config(REPO / "btc_model" / "configs" / "synth_tiny.toml")
    config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, epochs=epochs))
    synth = dataclasses.replace(SynthConfig(), frames=frames, train_fraction=1.0,
                                distance_range=(5.0, 0.95 * config.data.point_cloud_range[3]))
    write_dataset(tmp / "synth", synth, progress=False)
    build_gtdb(tmp / "synth", "train", tmp / "synth_gtdb")
    sources = DataSources(tmp / "synth", tmp / "synth_gtdb", "train")
    t0 = time.perf_counter()
    # Stopped after one step and resumed: a checkpoint read back onto the device (map_location) must resume.
    train(config, sources, tmp / "run", device=device, progress=False, max_steps=1)
    run = train(config, sources, tmp / "run", resume=True, device=device, progress=False)
    seconds = time.perf_counter() - t0
    dataset = dataset_from_config(config, sources, training=False)
    result, _ = evaluate_model(run.model.eval(), dataset, device=device, out_dir=tmp / "pred")
    ci = result.classes.index("Car")
    ap = result.ap_r40[ci, 0, 2, 1]  # 3-D, moderate, strict overlap
    table.add(f"learning check ({frames} frames x {epochs} epochs)", f"3D AP R40 {ap:.1f}",
              f"{run.state.step} steps in {seconds:.0f} s, resumed after step 1 (train = test frames: must be well "
              "above 0)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--budget", type=float, default=480, help="seconds; later checks are skipped past it")
    args = ap.parse_args()
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        print(f"gpu-check: no CUDA device here (torch {torch.__version__}, CUDA build {torch.version.cuda}); "
              "run it on a machine with a GPU", file=sys.stderr)
        sys.exit(1)
    start = time.perf_counter()

    def budget_left() -> float:
        return args.budget - (time.perf_counter() - start)

    on_gpu = args.device.startswith("cuda")
    table = Table()
    name = torch.cuda.get_device_name() if on_gpu else "CPU"
    print(f"gpu-check on {name}, torch {torch.__version__}", flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        steps = [
            ("CUDA tests", lambda: cuda_tests(table, timeout=int(min(180, budget_left() / 3)))),
            ("sparse engine", lambda: sparse_engine(table, args.device, 10 if on_gpu else 2, budget_left)),
            ("detector", lambda: detector_steps(table, args.device, 5 if on_gpu else 1, Path(tmp))),
            ("learning", lambda: learning_check(table, args.device, 32 if on_gpu else 4, 20 if on_gpu else 1,
                                                Path(tmp))),
        ]
        for label, step in steps:
            if not on_gpu and label == "CUDA tests":
                table.add("CUDA tests", "skipped", "CPU run")
                continue
            if budget_left() < 30:
                table.add(label, "skipped", "time budget spent")
                continue
            step()
    table.print()
    print(f"\ntotal {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
