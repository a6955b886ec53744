"""Every GPU question in one call (`./run.sh gpu-check`), offline, within 8 minutes: the CUDA tests, the sparse
engine (time, agreement with a float64 CPU run, spconv when it is already importable), a training step and an
inference pass in fp32 and in mixed precision with peak memory, and a short learning check, all on synthetic
KITTI-format frames generated first. Prints one table, also written to --out (.md or .json).

    python benchmarks/gpu_check.py [--out gpu_check.md] [--budget 480] [--steps sparse,detector]
    python benchmarks/gpu_check.py --device cpu      # a dry run at tiny sizes, to test this script

Each step runs in its own process under its own time limit (STEPS): a crash, a CUDA fault or a hang in one
ends as a FAIL or TIMEOUT row and the others still run. docs/gpu.md describes each step. Nothing is
installed: the Python that runs this must already import the packages pyproject.toml lists. Exit status 0
when every step ran through, 1 otherwise (or at once, with one line, without CUDA or a package).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import importlib
import importlib.util
import json
import platform
import re
import signal
import subprocess
import sys
import tempfile
import time
import tomllib
import traceback
from collections import Counter
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "benchmarks"))
sys.path.insert(0, str(REPO))

# The synthetic frames sit within synth_tiny's 40.96 m, so the learning check can see every object.
SYNTH_DISTANCE = (5.0, 38.9)


@dataclasses.dataclass(frozen=True)
class Sizes:
    frames: int  # synthetic frames: the learning check trains and evaluates on all of them
    epochs: int  # of the learning check
    repeats: int  # timed repetitions after one warm-up
    config: str  # btc_model/configs/<config>.toml of the detector step


SIZES = {"cuda": Sizes(frames=32, epochs=20, repeats=10, config="kitti_car"),
         "cpu": Sizes(frames=1, epochs=2, repeats=1, config="synth_tiny")}


@dataclasses.dataclass
class Context:
    """What a step gets: the device, the sizes, the work folder the data step fills, and when it is stopped."""

    device: str
    sizes: Sizes
    tests: list[str]  # pytest paths of the CUDA tests step
    work: Path
    rows_file: Path
    deadline: float  # time.monotonic() at which the parent kills this process

    @property
    def on_gpu(self) -> bool:
        return self.device.startswith("cuda")

    @property
    def synth(self) -> Path:
        return self.work / "synth"

    def seconds_left(self) -> float:
        return self.deadline - time.monotonic()

    def row(self, check: str, result: str, note: str = "") -> None:
        # One line per row, flushed at once: a step killed at its limit keeps the rows it had finished.
        with self.rows_file.open("a") as f:
            f.write(json.dumps({"check": check, "result": result, "note": note}) + "\n")
        print(f"  {check}: {result}  {note}", flush=True)


def one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}"[:200]


def synchronize(device: str) -> None:
    import torch

    if device.startswith("cuda"):
        torch.cuda.synchronize()


def timed(fn, device: str, repeats: int, cap: float = float("inf")) -> float:
    """Median seconds of fn() after one warm-up, over `repeats` runs or fewer where they would pass `cap`
    seconds in all (at least one): a slower GPU than planned for gives fewer repeats, not a timeout."""
    start = time.perf_counter()
    fn()
    synchronize(device)
    times: list[float] = []
    while len(times) < repeats and (not times or time.perf_counter() - start + times[-1] < cap):
        t0 = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def peak_memory(ctx: Context) -> str:
    import torch

    return f"peak {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB" if ctx.on_gpu else ""


def reset_peak_memory(ctx: Context) -> None:
    import torch

    if ctx.on_gpu:
        torch.cuda.reset_peak_memory_stats()


def cpu_workers() -> int:
    from btc_model.infer import default_workers

    return default_workers()


# ---------------------------------------------------------------------------------------------- steps
def data_step(ctx: Context) -> None:
    """Synthetic KITTI-format frames (btc_prep.synth, the real sample's calibrations and rings) and their gtdb,
    the data of every later step: nothing has to travel with the repository or be downloaded."""
    from btc_prep.gtdb import build_gtdb
    from btc_prep.synth import write_dataset
    from btc_prep.synth_scene import SynthConfig

    synth = dataclasses.replace(SynthConfig(), frames=ctx.sizes.frames, train_fraction=1.0,
                                distance_range=SYNTH_DISTANCE)
    t0 = time.perf_counter()
    summary = write_dataset(ctx.synth, synth, progress=False, workers=cpu_workers())
    build_gtdb(ctx.synth, "train", ctx.synth / "gtdb", workers=cpu_workers())
    ctx.row("synthetic frames + gtdb", f"{summary.frames} frame{'s' if summary.frames > 1 else ''}",
            f"{summary.points / summary.frames:.0f} points per frame, {time.perf_counter() - t0:.0f} s")


class _Outcomes:
    """pytest plugin: each test's outcome (a failure in any phase makes it failed)."""

    def __init__(self) -> None:
        self.outcome: dict[str, str] = {}

    def pytest_runtest_logreport(self, report) -> None:
        if report.failed:
            self.outcome[report.nodeid] = "failed"
        elif report.skipped or report.when == "call":
            self.outcome.setdefault(report.nodeid, report.outcome)


def cuda_tests(ctx: Context) -> None:
    """The tests whose ids name cuda (they skip without a GPU), in this process; pytest's report goes to this
    step's log (--out), the counts to the table."""
    try:
        import pytest
    except ImportError:
        ctx.row("CUDA tests", "not run", f"pytest is not importable by {sys.executable}")
        return
    outcomes = _Outcomes()
    # test_gpu_check.py is left out: on a GPU it would start this check again.
    args = [*ctx.tests, "-q", "-k", "cuda", "-p", "no:cacheprovider",
            "--ignore", str(REPO / "tests" / "test_gpu_check.py")]
    with contextlib.redirect_stdout(sys.stderr):
        status = pytest.main(args, plugins=[outcomes])
    counts = Counter(outcomes.outcome.values())
    failed = sorted(n for n, o in outcomes.outcome.items() if o == "failed")
    note = ", ".join(f"{counts[k]} {k}" for k in ("passed", "failed", "skipped") if counts[k])
    if failed:
        note += "; failed: " + ", ".join(n.split("::", 1)[1] for n in failed[:3]) + (" ..." if len(failed) > 3 else "")
    if status not in (0, 1):  # 2 and above: interrupted, an internal error, a usage error, no tests collected
        result = "FAIL"
        note = f"pytest exit status {int(status)}; {note}"
    else:
        result = "FAIL" if failed else "pass" if counts["passed"] else "skipped"
    ctx.row("CUDA tests (pytest -k cuda)", result, note)


def sparse_engine(ctx: Context) -> None:
    """The VoxelBackBone8x of bench_sparse on synthetic frame 000000: forward + backward time and peak memory,
    its agreement with a float64 run on the CPU, and spconv's time when spconv is already importable."""
    import torch

    import btc_model.sparse as ours
    from bench_sparse import (_grads, _rel, backbone, batch_of, compare, copy_to_spconv, kitti_frame, load_spconv,
                              run_once, sorted_rows)

    coords_cpu, feats_cpu = batch_of([kitti_frame("000000", ctx.synth)])
    coords, feats = coords_cpu.to(ctx.device), feats_cpu.to(ctx.device)
    torch.manual_seed(0)
    net = backbone(ours).to(ctx.device)
    reset_peak_memory(ctx)
    seconds = timed(lambda: run_once(net, "ours", None, coords, feats, 1, True), ctx.device, ctx.sizes.repeats)
    ctx.row(f"sparse backbone f+b ({len(coords)} sites)", f"{1e3 * seconds:.1f} ms", peak_memory(ctx))

    ref = copy.deepcopy(net).cpu().double()
    out, f = run_once(net, "ours", None, coords, feats, 1, True)
    out_r, f_r = run_once(ref, "ours", None, coords_cpu, feats_cpu.double(), 1, True)
    same_sites = torch.equal(out.indices[sorted_rows(out.indices)].cpu().int(),
                             out_r.indices[sorted_rows(out_r.indices)].int())
    if not same_sites:
        ctx.row(f"sparse backbone {ctx.device} vs CPU float64", "FAIL", "different output sites")
    else:
        out_diff = _rel(out.features[sorted_rows(out.indices)].detach().cpu(),
                        out_r.features[sorted_rows(out_r.indices)].detach())
        grad_err = max(_rel(a.cpu(), r) for a, r in zip(_grads(net, f), _grads(ref, f_r)))
        # float32 against float64 through 11 BatchNorm layers: on the CPU float32 comes within 1e-6 (docs/gpu.md);
        # the limit leaves room for other summation orders, not for a wrong rulebook.
        ok = out_diff < 1e-3 and grad_err < 1e-3
        ctx.row(f"sparse backbone {ctx.device} vs CPU float64", "pass" if ok else "FAIL",
                f"max rel. diff: output {out_diff:.1e}, gradients {grad_err:.1e} (limit 1e-3)")

    if not ctx.on_gpu:
        ctx.row("spconv reference", "skipped", "CPU run: spconv's CPU build is not a reference above one thread")
        return
    if importlib.util.find_spec("spconv") is None:
        ctx.row("spconv reference", "skipped", f"spconv is not importable by {sys.executable}")
        return
    sp = load_spconv()
    if sp is None:
        ctx.row("spconv reference", "FAIL", "spconv is installed but does not import (see the log)")
        return
    theirs = backbone(sp).to(ctx.device)
    copy_to_spconv(net, theirs)
    t_ref = timed(lambda: run_once(theirs, "spconv", sp, coords, feats, 1, True), ctx.device, ctx.sizes.repeats)
    agreement = compare(net, theirs, sp, coords, feats, 1)
    ctx.row("spconv backbone f+b", f"{1e3 * t_ref:.1f} ms",
            f"ours / spconv {seconds / t_ref:.2f} (target <= 2); output diff {agreement.out_diff:.1e}")


def detector_steps(ctx: Context) -> None:
    """A training step (forward, loss, backward) and an inference pass of the configured model on synthetic
    frame 000000, in fp32 and in the config's mixed precision (bf16, or fp16 with its GradScaler where the
    GPU lacks bf16), with peak memory; and the fp32 inference's time per stage."""
    import torch

    from btc_model.config import load_config
    from btc_model.data.collate import collate
    from btc_model.data.dataset import DataSources
    from btc_model.detector import BtcDet
    from btc_model.precision import autocast, float_outputs, grad_scaler
    from btc_model.timing import StageTimer
    from btc_model.train import dataset_from_config

    name = ctx.sizes.config
    config = load_config(REPO / "btc_model" / "configs" / f"{name}.toml")
    sources = DataSources(ctx.synth, ctx.synth / "gtdb", "train")
    train_batch = collate([dataset_from_config(config, sources, training=True)[0]]).to(ctx.device)
    test_batch = collate([dataset_from_config(config, sources, training=False)[0]]).to(ctx.device)
    torch.manual_seed(0)
    model = BtcDet(config).to(ctx.device)
    mixed = "bf16" if not ctx.on_gpu or torch.cuda.is_bf16_supported() else "fp16"
    precisions = ("fp32", mixed) if ctx.on_gpu else ("fp32",)
    measures = 2 * len(precisions) + 1  # train and inference per precision, and the stages
    for precision in precisions:
        scaler = grad_scaler(precision, ctx.device)

        def train_step():
            model.train()
            with autocast(precision, ctx.device):
                loss = model.loss(model(train_batch), train_batch)["total"]
            model.zero_grad(set_to_none=True)
            scaler.scale(loss).backward()

        @torch.no_grad()
        def infer_step(timer=None):
            model.eval()
            with autocast(precision, ctx.device):
                output = float_outputs(model(test_batch) if timer is None else model(test_batch, timer))
            model.detect(output)

        for label, fn in (("train step", train_step), ("inference", infer_step)):
            reset_peak_memory(ctx)
            # A failing precision is a finding of its own: the other one still runs.
            try:
                seconds = timed(fn, ctx.device, ctx.sizes.repeats, cap=(ctx.seconds_left() - 5) / measures)
            except Exception as exc:  # noqa: BLE001 - reported as the row's result
                traceback.print_exc()
                ctx.row(f"{name} {label}, {precision}", "FAIL", one_line(exc))
                continue
            finally:
                measures -= 1
            ctx.row(f"{name} {label}, {precision}", f"{seconds:.3f} s", peak_memory(ctx))
        if precision == "fp32":
            timer = StageTimer(ctx.device)
            infer_step(timer)
            stages = sorted(timer.seconds.items(), key=lambda kv: -kv[1])
            ctx.row(f"{name} inference stages, fp32", f"{sum(timer.seconds.values()):.3f} s",
                    ", ".join(f"{k} {1e3 * v:.0f} ms" for k, v in stages))
            measures -= 1
    if not ctx.on_gpu:
        ctx.row(f"{name} train step and inference, {mixed}", "skipped",
                "CPU run: the config's precision applies on CUDA only (btc_model/precision.py)")


def learning_check(ctx: Context) -> None:
    """synth_tiny trained on the synthetic frames and evaluated on the same frames: it must learn (AP well
    above 0 on the GPU sizes). Stopped after one step and resumed, so a checkpoint read back onto the device
    must resume; the training stops early, and says so, when its measured pace would overrun the step's time."""
    from btc_model.config import load_config
    from btc_model.data.dataset import DataSources
    from btc_model.infer import evaluate_model
    from btc_model.train import dataset_from_config, train

    config = load_config(REPO / "btc_model" / "configs" / "synth_tiny.toml")
    config = dataclasses.replace(config, optim=dataclasses.replace(config.optim, epochs=ctx.sizes.epochs))
    sources = DataSources(ctx.synth, ctx.synth / "gtdb", "train")
    planned = -(-ctx.sizes.frames // config.optim.batch_size) * ctx.sizes.epochs
    if planned < 2:
        raise ValueError(f"{planned} training step planned: the resume check needs 2 (more --frames or --epochs)")
    run_dir, workers = ctx.work / "run", cpu_workers()
    t0 = time.perf_counter()
    run = train(config, sources, run_dir, device=ctx.device, workers=workers, progress=False, max_steps=1)
    # Steps 2-5 give the pace (step 1 pays the warm-up): their logged compute time, and the rest of the call's
    # wall time as the cost of starting a train() call (data, model, loader workers, checkpoint). Then as many
    # steps as the time left allows, keeping room for one more start, the evaluation (a frame costs less than
    # a step; counted as one) and 15 s to spare.
    probe = min(planned, 5)
    t1 = time.perf_counter()
    run = train(config, sources, run_dir, resume=True, device=ctx.device, workers=workers, progress=False,
                max_steps=probe)
    logged = [json.loads(line)["seconds"] for line in run.log.read_text().splitlines()][1:probe]
    per_step = 1.5 * sorted(logged)[len(logged) // 2]  # 1.5: the log leaves out the waits for the loader
    start_cost = max(0.0, time.perf_counter() - t1 - sum(logged))
    reserve = 15.0 + 2 * start_cost + per_step * ctx.sizes.frames
    steps = min(planned, probe + int(max(0.0, ctx.seconds_left() - reserve) / per_step))
    if steps > probe:
        run = train(config, sources, run_dir, resume=True, device=ctx.device, workers=workers, progress=False,
                    max_steps=steps)
    seconds = time.perf_counter() - t0
    dataset = dataset_from_config(config, sources, training=False)
    result, _ = evaluate_model(run.model.eval(), dataset, device=ctx.device, out_dir=ctx.work / "pred",
                               workers=workers)
    ap = result.ap_r40[result.classes.index("Car"), 0, 2, 1]  # 3-D, moderate, strict overlap
    stopped = "" if run.state.step >= planned else f" of {planned} planned (stopped for time)"
    ctx.row(f"learning check ({ctx.sizes.frames} frames x {ctx.sizes.epochs} epochs)", f"3D AP R40 {ap:.1f}",
            f"{run.state.step} steps{stopped} in {seconds:.0f} s ({per_step:.2f} s/step), resumed after step 1; "
            "train = test frames: must be well above 0")


@dataclasses.dataclass(frozen=True)
class Step:
    key: str  # for --steps
    name: str
    budget: float  # seconds, the child process included
    run: Callable[[Context], None]
    needs_data: bool = True  # reads the data step's frames


# The data step comes first, whenever a chosen step reads its frames. 445 s in all, inside --budget's 480.
STEPS = (Step("data", "synthetic data", 45, data_step, needs_data=False),
         Step("tests", "CUDA tests", 110, cuda_tests, needs_data=False),
         Step("sparse", "sparse engine", 60, sparse_engine), Step("detector", "detector", 100, detector_steps),
         Step("learning", "learning check", 130, learning_check))
BY_KEY = {s.key: s for s in STEPS}


# ---------------------------------------------------------------------------------------------- the parent
def missing_packages() -> list[str]:
    """The packages of pyproject.toml's dependencies this Python cannot import, with the reason when the package
    is there but fails to import."""
    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    missing = []
    for dep in deps:
        name = re.match(r"[A-Za-z0-9_.-]+", dep).group(0).lower().replace("-", "_")
        try:
            importlib.import_module(name)
        except ModuleNotFoundError:
            missing.append(name)
        except Exception as exc:  # noqa: BLE001 - present but broken is as missing for this check
            missing.append(f"{name} ({one_line(exc)})")
    return missing


def environment(device: str) -> str:
    import torch

    parts = [f"Python {platform.python_version()}", f"torch {torch.__version__}"]
    if device.startswith("cuda"):
        major, minor = torch.cuda.get_device_capability(device)
        parts[:0] = [f"{torch.cuda.get_device_name(device)} (sm_{major}{minor})"]
        parts += [f"CUDA {torch.version.cuda}", f"bf16 {'yes' if torch.cuda.is_bf16_supported() else 'no'}"]
    else:
        parts[:0] = ["CPU"]
    parts.append("spconv importable" if importlib.util.find_spec("spconv") else "no spconv")
    return ", ".join(parts)


@dataclasses.dataclass
class StepRun:
    step: Step
    status: str  # "ok", "FAIL", "TIMEOUT", "skipped"
    seconds: float
    rows: list[dict]
    log: str  # the step's stderr: tracebacks, pytest's report


def run_step(step: Step, args, work: Path, limit: float) -> StepRun:
    rows_file, log_file = work / f"{step.key}.rows", work / f"{step.key}.log"
    cmd = [sys.executable, __file__, "--_step", step.key, "--_work", str(work), "--_limit", str(limit),
           "--device", args.device, "--frames", str(args.frames), "--epochs", str(args.epochs), "--repeats",
           str(args.repeats), "--config", args.config, "--tests", *args.tests]
    t0 = time.perf_counter()
    with log_file.open("w") as log:
        try:
            code = subprocess.run(cmd, cwd=REPO, stderr=log, timeout=limit).returncode
        except subprocess.TimeoutExpired:
            code = None
    seconds = time.perf_counter() - t0
    rows = [json.loads(line) for line in rows_file.read_text().splitlines()] if rows_file.is_file() else []
    text = log_file.read_text(errors="replace")
    if code is None:
        rows.append({"check": step.name, "result": "TIMEOUT", "note": f"stopped at its limit of {limit:.0f} s"})
        return StepRun(step, "TIMEOUT", seconds, rows, text)
    if code == 0:
        return StepRun(step, "FAIL" if any(r["result"] == "FAIL" for r in rows) else "ok", seconds, rows, text)
    if not any(r["result"] == "FAIL" for r in rows):  # died before it could write its own FAIL row
        how = f"killed by {signal.Signals(-code).name}" if code < 0 else f"exit status {code}"
        last = (text.strip().splitlines() or [""])[-1][:160]
        rows.append({"check": step.name, "result": "FAIL", "note": f"{how}: {last}"})
    return StepRun(step, "FAIL", seconds, rows, text)


def markdown(header: str, runs: list[StepRun], total: float) -> str:
    rows = [(run.step.name, r["check"], r["result"], r["note"]) for run in runs for r in run.rows]
    lines = [f"gpu-check on {header}", "", "| step | check | result | note |", "|---|---|---|---|"]
    lines += ["| " + " | ".join(cell.replace("|", "\\|") for cell in row) + " |" for row in rows]
    lines += ["", "| step | status | seconds | limit |", "|---|---|---|---|"]
    lines += [f"| {run.step.name} | {run.status} | {run.seconds:.0f} | {run.step.budget:.0f} |" for run in runs]
    lines += ["", f"total {total:.0f} s"]
    return "\n".join(lines) + "\n"


def write_out(path: Path, header: str, runs: list[StepRun], total: float) -> None:
    failed = [run for run in runs if run.status in ("FAIL", "TIMEOUT")]
    if path.suffix == ".json":
        data = {"environment": header, "total_s": round(total, 1),
                "steps": [{"step": run.step.name, "status": run.status, "seconds": round(run.seconds, 1),
                           "limit_s": run.step.budget, "rows": run.rows,
                           **({"log": run.log[-20000:]} if run in failed else {})} for run in runs]}
        path.write_text(json.dumps(data, indent=1) + "\n")
        return
    text = markdown(header, runs, total)
    for run in failed:  # what went wrong, for the next fix: the end of the step's log
        tail = "\n".join(run.log.strip().splitlines()[-60:])
        text += f"\n## {run.step.name}: {run.status}\n\n```\n{tail}\n```\n"
    path.write_text(text)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cuda", help="cuda (or cuda:N), or cpu for a dry run")
    ap.add_argument("--budget", type=float, default=480, help="seconds for all steps; a step with too little "
                    "left is skipped")
    ap.add_argument("--out", type=Path, help="also write the table here: markdown, or JSON for a .json name")
    ap.add_argument("--steps", default=",".join(s.key for s in STEPS[1:]),
                    help=f"comma-separated, of {', '.join(s.key for s in STEPS[1:])} (default: all; the data step "
                    "runs first when a chosen step needs it)")
    ap.add_argument("--tests", nargs="+", default=[str(REPO / "tests")],
                    help="test files or folders of the CUDA tests step (default: tests/)")
    ap.add_argument("--frames", type=int, help="synthetic frames (default 32 on CUDA, 1 on CPU)")
    ap.add_argument("--epochs", type=int, help="of the learning check (default 20 on CUDA, 2 on CPU)")
    ap.add_argument("--repeats", type=int, help="timed repetitions (default 10 on CUDA, 1 on CPU)")
    ap.add_argument("--config", help="btc_model/configs/NAME.toml of the detector step (default kitti_car on "
                    "CUDA, synth_tiny on CPU)")
    for hidden in ("--_step", "--_work", "--_limit"):
        ap.add_argument(hidden, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    sizes = SIZES["cuda" if args.device.startswith("cuda") else "cpu"]
    for field in dataclasses.fields(Sizes):
        if getattr(args, field.name) is None:
            setattr(args, field.name, getattr(sizes, field.name))
    if args.device != "cpu" and not re.fullmatch(r"cuda(:\d+)?", args.device):
        ap.error(f"--device {args.device}: choose cuda, cuda:N or cpu")
    if min(args.frames, args.epochs, args.repeats) < 1:
        ap.error("--frames, --epochs and --repeats must be at least 1")
    if not args.budget > 0:
        ap.error(f"--budget {args.budget:g}: must be > 0 seconds")
    if not (REPO / "btc_model" / "configs" / f"{args.config}.toml").is_file():
        ap.error(f"--config {args.config}: no btc_model/configs/{args.config}.toml")
    args.tests = [str(Path(t).resolve()) for t in args.tests]  # the steps run in the repository root
    keys = [k.strip() for k in args.steps.split(",") if k.strip()]
    unknown = [k for k in keys if k not in BY_KEY or k == "data"]
    if unknown:
        ap.error(f"--steps {','.join(unknown)}: choose from {', '.join(s.key for s in STEPS[1:])}")
    chosen = [s for s in STEPS if s.key in keys]
    args.steps = [BY_KEY["data"], *chosen] if any(s.needs_data for s in chosen) else chosen
    if args.out is not None and not args.out.parent.is_dir():
        ap.error(f"--out {args.out}: folder {args.out.parent} does not exist")
    return args


def child(args) -> None:
    """One step, in this process (started by the parent)."""
    step = BY_KEY[args._step]
    limit = float(args._limit)
    work = Path(args._work)
    sizes = Sizes(args.frames, args.epochs, args.repeats, args.config)
    ctx = Context(args.device, sizes, args.tests, work, work / f"{step.key}.rows", time.monotonic() + limit)
    if step.needs_data and not (ctx.synth / "gtdb").is_dir():
        ctx.row(step.name, "FAIL", "no synthetic data: the data step failed")
        sys.exit(1)
    try:
        step.run(ctx)
    except Exception as exc:  # noqa: BLE001 - the step's one-line result; the traceback goes to its log
        traceback.print_exc()
        ctx.row(step.name, "FAIL", one_line(exc))
        sys.exit(1)


def main(argv=None) -> None:
    args = parse_args(argv)
    if args._step:
        child(args)
        return
    missing = missing_packages()
    if missing:
        sys.exit(f"gpu-check: {sys.executable} cannot import {', '.join(missing)} (pyproject.toml's dependencies); "
                 "gpu-check installs nothing, use a Python that has them")
    import torch

    if args.device != "cpu" and not torch.cuda.is_available():
        sys.exit(f"gpu-check: no CUDA device here (torch {torch.__version__}, CUDA build {torch.version.cuda}); "
                 "run it on a machine with a GPU, or with --device cpu for a dry run")
    start = time.perf_counter()
    header = environment(args.device)
    print(f"gpu-check on {header}", flush=True)
    runs: list[StepRun] = []
    with tempfile.TemporaryDirectory(prefix="gpu_check_") as tmp:
        try:
            for step in args.steps:
                left = args.budget - (time.perf_counter() - start)
                limit = min(step.budget, left - 5)
                if limit < 15:
                    runs.append(StepRun(step, "skipped", 0.0, [{"check": step.name, "result": "skipped",
                                                                 "note": "time budget spent"}], ""))
                    continue
                print(f"[{step.name}] limit {limit:.0f} s", flush=True)
                runs.append(run_step(step, args, Path(tmp), limit))
                print(f"[{step.name}] {runs[-1].status} in {runs[-1].seconds:.0f} s", flush=True)
        finally:
            total = time.perf_counter() - start
            print("\n" + markdown(header, runs, total), end="", flush=True)
            if args.out is not None:
                write_out(args.out, header, runs, total)
                print(f"written to {args.out}")
    if any(run.status in ("FAIL", "TIMEOUT") for run in runs):
        sys.exit(1)


if __name__ == "__main__":
    main()
