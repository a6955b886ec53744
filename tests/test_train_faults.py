"""btc-train / btc-eval --checkpoint on bad input and faults: corrupt checkpoints, empty splits, bad output
paths, a full disk while saving, an unreadable scan in a DataLoader worker and a diverging run are one error
line naming the file (or the step), with no traceback and the last checkpoint kept; SIGTERM and SIGINT during a
save exit cleanly; a killed run resumes to the log of an uninterrupted one."""

from __future__ import annotations

import errno
import io
import json
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import btc_model.train as train_module
from btc_model.config import load_config
from btc_model.data.dataset import DataSources
from btc_model.detector import BtcDet
from btc_model.train import TrainResult, TrainState, train
from btc_prep.errors import InputError
from btc_prep.parquet_io import read_table, write_table_atomic
from btc_prep.scans import VelodyneScans
from cli.eval import main as eval_cli
from cli.train import main as train_cli
from conftest import synth_sources

REPO = Path(__file__).resolve().parents[1]
TINY = REPO / "btc_model" / "configs" / "synth_tiny.toml"

pytestmark = pytest.mark.usefixtures("torch_one_thread")


@pytest.fixture(scope="module")
def scenes(tmp_path_factory) -> DataSources:
    return synth_sources(tmp_path_factory.mktemp("synth"))


@pytest.fixture(scope="module")
def config_file(tmp_path_factory) -> Path:
    """btc_model/configs/synth_tiny.toml for three epochs of one frame per step: six steps over the two scenes."""
    text = TINY.read_text()
    assert "epochs = 2\nbatch_size = 2\n" in text
    path = tmp_path_factory.mktemp("config") / "tiny.toml"
    path.write_text(text.replace("epochs = 2\nbatch_size = 2\n", "epochs = 3\nbatch_size = 1\n"))
    return path


@pytest.fixture(scope="module")
def uninterrupted(scenes, config_file, tmp_path_factory) -> Path:
    """Three epochs (six steps) in one go: the reference log, and its epoch-1 checkpoint to corrupt."""
    out = tmp_path_factory.mktemp("whole")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as in the tests (torch_one_thread), whose runs are compared with this one
    try:
        train(load_config(config_file), scenes, out, progress=False)
    finally:
        torch.set_num_threads(threads)
    return out


def _records(log: Path) -> list[dict]:
    return [json.loads(line) for line in log.read_text().splitlines()]


def _snapshot(root: Path) -> dict:
    return {p.relative_to(root): p.read_bytes() if p.is_file() else None for p in sorted(root.rglob("*"))}


def _assert_input_error(res, path) -> str:
    """Exit 1, no traceback, and the last stderr line names `path`; returns that line."""
    assert res.exit_code == 1, res.output
    assert isinstance(res.exception, SystemExit) and "Traceback" not in res.output
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: {path}"), last
    return last


class _Killed(BaseException):
    """Stands in for SIGKILL: nothing after it runs, not even `finally`-style cleanup in train()."""


@pytest.mark.slow
def test_killed_run_resumes_to_the_uninterrupted_log(scenes, config_file, uninterrupted, tmp_path, monkeypatch):
    real_save = train_module.save_checkpoint

    def save_then_die_in_epoch_2(path, model, optimizer, scheduler, state, config):
        if state.step > 2:  # steps 3 and 4 are logged, latest.pt still holds step 2
            raise _Killed
        real_save(path, model, optimizer, scheduler, state, config)

    monkeypatch.setattr(train_module, "save_checkpoint", save_then_die_in_epoch_2)
    with pytest.raises(_Killed):
        train(load_config(config_file), scenes, tmp_path, progress=False)
    monkeypatch.setattr(train_module, "save_checkpoint", real_save)
    log = tmp_path / "log.jsonl"
    assert [r["step"] for r in _records(log)] == [1, 2, 3, 4]
    with open(log, "a") as fh:
        fh.write('{"epoch": 2, "step": 5, "seconds": 0.1')  # torn by the kill
    train(load_config(config_file), scenes, tmp_path, resume=True, progress=False)
    resumed, whole = _records(log), _records(uninterrupted / "log.jsonl")
    assert [r["step"] for r in resumed] == [1, 2, 3, 4, 5, 6]
    untimed = [[{k: v for k, v in r.items() if k != "seconds"} for r in rs] for rs in (resumed, whole)]
    assert untimed[0] == untimed[1]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temp file left behind


def test_resume_refuses_a_log_damaged_before_its_last_line(scenes, config_file, uninterrupted, tmp_path):
    shutil.copy(uninterrupted / "checkpoint_epoch_1.pt", tmp_path / "latest.pt")
    lines = (uninterrupted / "log.jsonl").read_text().splitlines(keepends=True)
    (tmp_path / "log.jsonl").write_text(lines[0] + "garbage\n" + "".join(lines[1:]))
    before = _snapshot(tmp_path)
    res = CliRunner().invoke(train_cli, ["--config", str(config_file), "--data-root", str(scenes.data_root), "--gtdb",
                                         str(scenes.gtdb_dir), "--out", str(tmp_path), "--resume", "--device", "cpu"])
    assert _assert_input_error(res, tmp_path / "log.jsonl").endswith(":2: not a training log record")
    assert _snapshot(tmp_path) == before


def _zip_without(data: bytes, member: str) -> bytes:
    out = io.BytesIO()
    with zipfile.ZipFile(io.BytesIO(data)) as src, zipfile.ZipFile(out, "w") as dst:
        for name in src.namelist():
            if not name.endswith(member):
                dst.writestr(name, src.read(name))
    return out.getvalue()


def _saved(obj) -> bytes:
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _corrupt(kind: str, good: bytes, marker: Path) -> tuple[bytes, str]:
    """A damaged checkpoint and (part of) the reason the error should give; `marker` is the file that
    unpickling the code-running kind would create."""
    if kind == "text":
        return b"not a checkpoint\n", "not a readable torch checkpoint (UnpicklingError"
    if kind == "random bytes":
        return bytes(range(256)) * 3, "not a readable torch checkpoint"
    if kind == "empty":
        return b"", "empty file, not a checkpoint"
    if kind == "truncated":
        return good[:len(good) // 2], "not a readable torch checkpoint (RuntimeError"
    if kind == "tail cut":
        return good[:-30], "not a readable torch checkpoint"
    if kind == "plain tensor":
        return _saved(torch.zeros(3)), "not a btcdet checkpoint"
    if kind == "zip without data.pkl":
        return _zip_without(good, "/data.pkl"), "file data.pkl: file not found"
    ckpt = torch.load(io.BytesIO(good), weights_only=False)
    if kind == "no optimizer and rng":
        del ckpt["optimizer"], ckpt["rng"]
        return _saved(ckpt), "incomplete checkpoint: no optimizer, rng"
    if kind == "step is a string":
        ckpt["step"] = "2"
        return _saved(ckpt), "corrupt checkpoint: wrong type for step"
    if kind == "config no longer parses":
        ckpt["config"]["model"]["rpn"]["renamed_key"] = 1
        return _saved(ckpt), "the saved config does not parse: unknown key model.rpn.renamed_key"
    if kind == "numpy rng state (old format)":
        ckpt["rng"]["numpy"] = np.random.get_state()
        return _saved(ckpt), "refused by torch's safe loader (weights_only): UnpicklingError: Unsupported global"
    if kind == "object that runs code when unpickled":
        ckpt["rng"] = _RunsCode(marker)
        return _saved(ckpt), "refused by torch's safe loader (weights_only): UnpicklingError: Unsupported global"
    raise AssertionError(kind)


class _RunsCode:
    """Unpickling it would create the file `marker`: the safe loader must refuse it without running it."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


KINDS = ["text", "random bytes", "empty", "truncated", "tail cut", "plain tensor", "zip without data.pkl",
         "no optimizer and rng", "step is a string", "config no longer parses", "numpy rng state (old format)",
         "object that runs code when unpickled"]


@pytest.mark.parametrize("kind", KINDS)
def test_corrupt_checkpoint_is_one_error_line(scenes, config_file, uninterrupted, tmp_path, kind):
    marker = tmp_path / "unpickling-ran-code"
    data, reason = _corrupt(kind, (uninterrupted / "checkpoint_epoch_1.pt").read_bytes(), marker)
    run = tmp_path / "run"
    run.mkdir()
    ckpt = run / "latest.pt"
    ckpt.write_bytes(data)
    (run / "log.jsonl").write_text('{"step": 1}\n{"step": 2}\n{"step": 3}\n')
    before = _snapshot(tmp_path)
    data_args = ["--data-root", str(scenes.data_root), "--gtdb", str(scenes.gtdb_dir)]
    res = CliRunner().invoke(train_cli, ["--config", str(config_file), *data_args, "--out", str(run), "--resume",
                                         "--device", "cpu"])
    assert reason in _assert_input_error(res, f"{ckpt}: ")
    res = CliRunner().invoke(eval_cli, ["--checkpoint", str(ckpt), *data_args, "--split", "train"])
    assert reason in _assert_input_error(res, f"{ckpt}: ")
    assert res.stdout == "" and _snapshot(tmp_path) == before  # no predictions_train/, log not cut
    assert not marker.exists()


@pytest.mark.slow
def test_load_checkpoint_raises_input_error_for_any_bytes(tmp_path, uninterrupted):
    """Bytes flipped in a real checkpoint: either it still loads as a checkpoint or it is an InputError."""
    good = (uninterrupted / "checkpoint_epoch_1.pt").read_bytes()
    rng = torch.Generator().manual_seed(0)
    path = tmp_path / "c.pt"
    for _ in range(40):
        damaged = bytearray(good)
        for pos in torch.randint(0, len(good), (8,), generator=rng).tolist():
            damaged[pos] ^= 0xFF
        path.write_bytes(bytes(damaged))
        try:
            train_module.load_checkpoint(path)
        except InputError as err:
            assert err.path == str(path)


def _empty_split(scenes: DataSources, root: Path) -> Path:
    gtdb = root / "gtdb_empty"
    shutil.copytree(scenes.gtdb_dir, gtdb)
    frames = gtdb / "frames_train.parquet"
    write_table_atomic(read_table(frames).slice(0, 0), frames)
    return gtdb


def test_empty_split_is_refused_before_any_output(scenes, config_file, uninterrupted, tmp_path):
    gtdb = _empty_split(scenes, tmp_path)
    frames = gtdb / "frames_train.parquet"
    out = tmp_path / "run"
    res = CliRunner().invoke(train_cli, ["--config", str(config_file), "--data-root", str(scenes.data_root), "--gtdb",
                                         str(gtdb), "--out", str(out), "--device", "cpu"])
    assert _assert_input_error(res, frames).endswith(": no frames in split train")
    assert not out.exists()
    ckpt_dir = tmp_path / "ckpt"
    ckpt_dir.mkdir()
    shutil.copy(uninterrupted / "latest.pt", ckpt_dir / "latest.pt")
    before = _snapshot(tmp_path)
    res = CliRunner().invoke(eval_cli, ["--checkpoint", str(ckpt_dir / "latest.pt"), "--data-root",
                                        str(scenes.data_root), "--gtdb", str(gtdb), "--split", "train"])
    assert _assert_input_error(res, frames).endswith(": no frames in split train")
    assert res.stdout == "" and _snapshot(tmp_path) == before


def test_output_paths_under_a_file_are_refused_before_work(scenes, config_file, uninterrupted, tmp_path):
    blocker = tmp_path / "blocker"
    blocker.write_text("a file\n")
    before = _snapshot(tmp_path)
    data_args = ["--data-root", str(scenes.data_root), "--gtdb", str(scenes.gtdb_dir)]
    res = CliRunner().invoke(train_cli, ["--config", str(config_file), *data_args, "--out", str(blocker / "run"),
                                         "--device", "cpu"])
    assert _assert_input_error(res, blocker / "run").endswith(f"cannot be created: {blocker} is not a directory")
    ckpt = str(uninterrupted / "latest.pt")
    for option in ("--out-dir", "--out-json", "--pr-png"):
        target = blocker / "a" / "out"
        res = CliRunner().invoke(eval_cli, ["--checkpoint", ckpt, *data_args, "--split", "train", option,
                                            str(target)])
        assert _assert_input_error(res, target).endswith(f"cannot be created: {blocker} is not a directory")
        assert res.stdout == ""
    assert _snapshot(tmp_path) == before
    assert not (uninterrupted / "predictions_train").exists()


def test_batchnorm_warning_after_a_short_run(scenes, config_file, tmp_path):
    """(1 - m)^n of the initial running statistics is left after n steps: a warning while it is above 5 %."""
    assert train_module.initial_bn_share(0.1, 2) == pytest.approx(0.81)
    assert train_module.initial_bn_share(0.01, 300) == pytest.approx(0.99 ** 300)
    model = BtcDet(load_config(config_file))  # bn_momentum 0.1: 29 steps leave 4.7 %, 28 leave 5.2 %

    def warning(steps: int) -> str | None:
        return TrainResult(tmp_path / "latest.pt", tmp_path / "log.jsonl", TrainState(step=steps), {},
                           model).batchnorm_warning

    assert warning(29) is None and warning(1000) is None
    assert warning(28) == ("BatchNorm's running statistics still hold 5 % of their initial values after 28 steps "
                           "at model.bn_momentum 0.1, so eval-mode results of this checkpoint are unreliable: train "
                           "at least 29 steps, or raise model.bn_momentum")
    data_args = ["--data-root", str(scenes.data_root), "--gtdb", str(scenes.gtdb_dir)]
    res = CliRunner().invoke(train_cli, ["--config", str(config_file), *data_args, "--out", str(tmp_path / "run"),
                                         "--device", "cpu", "--max-steps", "1"])
    assert res.exit_code == 0, res.output
    assert "trained 1 steps" in res.stdout
    assert res.stderr.strip().splitlines()[-1] == (
        "warning: BatchNorm's running statistics still hold 90 % of their initial values after 1 steps at "
        "model.bn_momentum 0.1, so eval-mode results of this checkpoint are unreliable: train at least 29 steps, "
        "or raise model.bn_momentum")


# ------------------------------------------------------------------------------------- faults while training

def _resumable(uninterrupted: Path, run: Path) -> bytes:
    """`run` as the uninterrupted run was after epoch 1 (latest.pt and the log of steps 1-2); latest.pt's bytes."""
    run.mkdir()
    shutil.copy(uninterrupted / "checkpoint_epoch_1.pt", run / "latest.pt")
    lines = (uninterrupted / "log.jsonl").read_text().splitlines(keepends=True)
    (run / "log.jsonl").write_text("".join(lines[:2]))
    return (run / "latest.pt").read_bytes()


def _train_args(config: Path, scenes: DataSources, out: Path, *more: str) -> list[str]:
    return ["--config", str(config), "--data-root", str(scenes.data_root), "--gtdb", str(scenes.gtdb_dir),
            "--out", str(out), "--device", "cpu", *more]


def _untimed(log: Path) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "seconds"} for r in _records(log)]


class _FullDisk(io.FileIO):
    """A file on a disk that is full once LIMIT bytes are in it."""

    LIMIT = 4096

    def write(self, data) -> int:
        if self.tell() + len(memoryview(data)) > self.LIMIT:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return super().write(data)


def _opening_checkpoints_as(kind: type[io.FileIO]):
    """An `open` for btc_model.train that opens the files it writes in binary ("wb": checkpoints) as `kind`."""

    def opener(path, mode="r", *args, **kwargs):
        return kind(path, "wb") if mode == "wb" else open(path, mode, *args, **kwargs)

    return opener


@pytest.mark.slow
def test_disk_full_while_saving_keeps_the_last_checkpoint(scenes, config_file, uninterrupted, tmp_path, monkeypatch):
    run = tmp_path / "run"
    before = _resumable(uninterrupted, run)
    monkeypatch.setattr(train_module, "open", _opening_checkpoints_as(_FullDisk), raising=False)
    res = CliRunner().invoke(train_cli, _train_args(config_file, scenes, run, "--resume", "--workers", "0"))
    assert _assert_input_error(res, run / "latest.pt") == (
        f"error: {run / 'latest.pt'}: No space left on device (outputs of earlier runs are untouched; free space "
        "and run again)")
    assert (run / "latest.pt").read_bytes() == before
    assert not [p.name for p in run.iterdir() if p.name.startswith(".")]  # no temp file, no lock
    monkeypatch.delattr(train_module, "open")  # space freed
    res = CliRunner().invoke(train_cli, _train_args(config_file, scenes, run, "--resume", "--workers", "0"))
    assert res.exit_code == 0, res.output
    assert _untimed(run / "log.jsonl") == _untimed(uninterrupted / "log.jsonl")


def _assert_interrupted_cleanly(run: Path, before: bytes) -> None:
    assert (run / "latest.pt").read_bytes() == before
    assert train_module.load_checkpoint(run / "latest.pt")["step"] == 2
    assert not [p.name for p in run.iterdir() if p.name.startswith(".")]  # no temp file, no lock


# Runs btc-train (argv[1:]) with the checkpoint's file write blocking once the save has begun: it prints
# "saving" and waits for a signal.
_BLOCKING_SAVE = """
import io, signal, sys
import btc_model.train as train_module
from cli.train import main

class Blocking(io.FileIO):
    def write(self, data):
        if self.tell() > 0:
            print("saving", flush=True)
            signal.pause()
        return super().write(data)

train_module.open = lambda path, mode="r", *a, **k: Blocking(path, "wb") if mode == "wb" else open(path, mode, *a, **k)
main(sys.argv[1:])
"""


@pytest.mark.slow
def test_sigterm_during_a_save_exits_cleanly(scenes, config_file, uninterrupted, tmp_path):
    run = tmp_path / "run"
    before = _resumable(uninterrupted, run)
    env = {k: v for k, v in os.environ.items() if k != "BTCDET_DEBUG"}
    args = _train_args(config_file, scenes, run, "--resume", "--max-steps", "3", "--workers", "1", "--threads", "1")
    proc = subprocess.Popen([sys.executable, "-c", _BLOCKING_SAVE, *args], cwd=REPO, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 300)  # the run prints "saving" once the save has begun
        assert ready and proc.stdout.readline() == b"saving\n", proc.stderr.read().decode()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 143, err.decode()
    assert err.decode().strip().splitlines()[-1] == "interrupted" and b"Traceback" not in err
    _assert_interrupted_cleanly(run, before)


class _CtrlCWhileSaving(io.FileIO):
    """A file that, once the save has begun, gets this process a SIGINT, as a Ctrl-C at the terminal would."""

    def write(self, data) -> int:
        if self.tell() > 0:
            os.kill(os.getpid(), signal.SIGINT)
        return super().write(data)


def test_sigint_during_a_save_exits_cleanly(scenes, config_file, uninterrupted, tmp_path, monkeypatch):
    run = tmp_path / "run"
    before = _resumable(uninterrupted, run)
    monkeypatch.setattr(train_module, "open", _opening_checkpoints_as(_CtrlCWhileSaving), raising=False)
    handler = signal.getsignal(signal.SIGINT)
    res = CliRunner().invoke(train_cli, _train_args(config_file, scenes, run, "--resume", "--max-steps", "3",
                                                    "--workers", "0"))
    assert res.exit_code == 130, res.output
    assert res.stderr.strip().splitlines()[-1] == "interrupted" and "Traceback" not in res.output
    assert signal.getsignal(signal.SIGINT) is handler  # btc-train's handler is gone again
    _assert_interrupted_cleanly(run, before)


@pytest.mark.slow
def test_unreadable_scan_in_a_worker_is_the_same_one_line(scenes, config_file, uninterrupted, tmp_path, monkeypatch):
    data = tmp_path / "data"
    shutil.copytree(scenes.data_root, data)
    copy = DataSources(data, data / "gtdb", "train")
    scan = min((data / "training" / "velodyne").glob("*.bin"))
    scan.write_bytes(scan.read_bytes()[:-8])
    # Stands in for a scan damaged after btc-train's start check (which hashes every scan), so that the
    # DataLoader reads it in the middle of an epoch.
    monkeypatch.setattr(VelodyneScans, "verify_all", lambda self, records: None)
    lines = []
    for workers in ("0", "2"):
        run = tmp_path / f"run{workers}"
        before = _resumable(uninterrupted, run)
        res = CliRunner().invoke(train_cli, _train_args(config_file, copy, run, "--resume", "--workers", workers))
        lines.append(_assert_input_error(res, scan))
        assert (run / "latest.pt").read_bytes() == before
    assert lines[0] == lines[1] == (f"error: {scan}: size {scan.stat().st_size} bytes is not a multiple of 16 "
                                    "(float32 x 4 per point): corrupt scan")


def _config_with(tmp: Path, lr: str) -> Path:
    """The tiny config (two epochs of one step over the two scenes) at learning rate `lr`."""
    path = tmp / f"lr{lr}.toml"
    text = TINY.read_text()
    assert "lr = 0.003\n" in text
    path.write_text(text.replace("lr = 0.003\n", f"lr = {lr}\n", 1))
    return path


def test_a_diverging_run_stops_at_the_first_non_finite_loss(scenes, tmp_path):
    run = tmp_path / "run"
    res = CliRunner().invoke(train_cli, _train_args(_config_with(tmp_path, "1e30"), scenes, run, "--workers", "0"))
    last = _assert_input_error(res, "step 2: loss ")
    # Step 1 overshoots with finite weights; step 2's forward overflows. Which term goes first is float detail.
    assert re.fullmatch(r"error: step 2: loss \w+ is not finite \((nan|inf|-inf)\); the last good checkpoint is "
                        + re.escape(str(run / "latest.pt")), last), last
    ckpt = train_module.load_checkpoint(run / "latest.pt")
    assert ckpt["step"] == 1 and all(torch.isfinite(t).all() for t in ckpt["model"].values() if t.is_floating_point())
    assert [r["step"] for r in _records(run / "log.jsonl")] == [1]


def test_an_overflowing_update_is_one_line_and_leaves_nothing(scenes, tmp_path):
    run = tmp_path / "run"
    res = CliRunner().invoke(train_cli, _train_args(_config_with(tmp_path, "1e39"), scenes, run, "--workers", "0"))
    assert _assert_input_error(res, "step 1") == (
        "error: step 1: the optimizer's update overflows float32 (value cannot be converted to type float without "
        "overflow); lower optim.lr or optim.occ_lr; no checkpoint was written")
    assert not run.exists()  # a new run that wrote no checkpoint leaves no log to block its rerun


@pytest.mark.parametrize("poison", ["gradient", "weight"])
def test_a_non_finite_gradient_or_weight_is_never_saved(scenes, tmp_path, monkeypatch, poison):
    """A gradient that overflows with a finite loss, or weights that overflow in a step whose loss and
    gradients were finite, stop the run before the save."""
    real = train_module.build_optimizer
    first: list[str] = []

    def poisoning(model, config, steps):
        optimizer, scheduler = real(model, config, steps)
        name, param = next(iter(model.named_parameters()))
        first.append(name)
        if poison == "gradient":
            param.register_hook(lambda grad: torch.full_like(grad, float("inf")))
        else:
            optimizer.register_step_post_hook(lambda *_: param.data.fill_(float("inf")))
        return optimizer, scheduler

    monkeypatch.setattr(train_module, "build_optimizer", poisoning)
    run = tmp_path / "run"
    res = CliRunner().invoke(train_cli, _train_args(TINY, scenes, run, "--workers", "0"))
    group = "occupancy" if first[0].startswith("occupancy_net.") else "detector"
    what = (f"gradient norm of the {group} parameters is not finite (inf)" if poison == "gradient" else
            f"weight {first[0]} is not finite after the update")
    assert _assert_input_error(res, "step 1") == f"error: step 1: {what}; no checkpoint was written"
    assert not run.exists()
