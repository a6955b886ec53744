"""benchmarks/gpu_check.py: it refuses at once, with one clear line, without CUDA or without a package; its CPU
dry run prints every row of every step; a step that fails ends as a FAIL row while the others still run and
the table is printed and written; ./run.sh gpu-check runs a python3 whose torch sees CUDA as it is, installing
nothing."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from conftest import assert_usage_error

REPO = Path(__file__).resolve().parents[1]
SCRIPT = REPO / "benchmarks" / "gpu_check.py"
# The CUDA tests step on one small file: on the CPU its test with a mocked synchronize runs, the rest skips.
FAST = ["--tests", str(REPO / "tests" / "test_timing.py")]


def _run(args: list[str], env: dict | None = None, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout,
                          env={**os.environ, **(env or {})}, cwd=REPO)


def _one_error_line(res: subprocess.CompletedProcess) -> str:
    assert res.returncode == 1 and res.stdout == ""
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.stderr, res.stderr
    return lines[0]


def _table(stdout: str) -> list[list[str]]:
    """The rows of the printed check table (step, check, result, note)."""
    start = stdout.index("| step | check | result | note |")
    rows = []
    for line in stdout[start:].splitlines()[2:]:
        if not line.startswith("|"):
            break
        rows.append([cell.strip() for cell in line.strip("|").split(" | ")])
    return rows


@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA device is present: the check would run for real")
def test_refuses_without_cuda():
    line = _one_error_line(_run([], env={"CUDA_VISIBLE_DEVICES": ""}, timeout=120))
    assert "no CUDA device" in line and "--device cpu" in line


def _sitecustomize(tmp: Path, code: str) -> dict:
    """An environment whose Pythons (the check and its steps) first run `code`: a monkeypatch that reaches the
    steps' own processes."""
    (tmp / "sitecustomize.py").write_text(code)
    path = os.pathsep.join([str(tmp), str(REPO), str(REPO / "benchmarks"), os.environ.get("PYTHONPATH", "")])
    return {"PYTHONPATH": path}


def test_a_missing_package_is_named_in_one_line(tmp_path):
    env = _sitecustomize(tmp_path, "import sys\nsys.modules['pyarrow'] = None  # import pyarrow now fails\n")
    line = _one_error_line(_run(["--device", "cpu"], env=env, timeout=120))
    assert "cannot import pyarrow" in line and "installs nothing" in line


@pytest.mark.slow
def test_cpu_dry_run_prints_every_row(tmp_path):
    out = tmp_path / "table.json"
    res = _run(["--device", "cpu", *FAST, "--out", str(out)])
    assert res.returncode == 0, res.stdout + res.stderr
    rows = _table(res.stdout)
    assert [r[1] for r in rows] == [
        "synthetic frames + gtdb", "CUDA tests (pytest -k cuda)", "sparse backbone f+b (8800 sites)",
        "sparse backbone cpu vs CPU float64", "spconv reference", "synth_tiny train step, fp32",
        "synth_tiny inference, fp32", "synth_tiny inference stages, fp32", "synth_tiny train step and inference, bf16",
        "learning check (1 frames x 2 epochs)"]
    results = {r[1]: r[2] for r in rows}
    assert results["CUDA tests (pytest -k cuda)"] == "pass"
    assert results["sparse backbone cpu vs CPU float64"] == "pass"
    assert results["learning check (1 frames x 2 epochs)"].startswith("3D AP R40 ")
    assert "FAIL" not in {r[2] for r in rows} and "TIMEOUT" not in {r[2] for r in rows}
    written = json.loads(out.read_text())
    assert [s["status"] for s in written["steps"]] == ["ok"] * 5
    assert [r["check"] for s in written["steps"] for r in s["rows"]] == [r[1] for r in rows]


@pytest.mark.slow
def test_a_failing_step_is_a_fail_row_and_the_others_still_run(tmp_path):
    env = _sitecustomize(tmp_path, "import bench_sparse\n\ndef broken(*args, **kwargs):\n"
                                   "    raise RuntimeError('forced failure\\nsecond line')\n\n"
                                   "bench_sparse.backbone = broken\n")
    out = tmp_path / "table.md"
    res = _run(["--device", "cpu", *FAST, "--steps", "sparse,tests", "--out", str(out)], env=env)
    assert res.returncode == 1, res.stdout + res.stderr
    rows = _table(res.stdout)
    assert [r[:3] for r in rows] == [["synthetic data", "synthetic frames + gtdb", "1 frame"],
                                     ["CUDA tests", "CUDA tests (pytest -k cuda)", "pass"],
                                     ["sparse engine", "sparse engine", "FAIL"]]
    assert rows[2][3] == "RuntimeError: forced failure"  # one line
    text = out.read_text()
    assert "| sparse engine | FAIL |" in text
    assert "## sparse engine: FAIL" in text and "Traceback" in text  # the log's end, for the next fix


def test_run_sh_uses_a_cuda_python3_as_it_is(tmp_path):
    """A python3 whose torch sees CUDA runs the check with the repository on PYTHONPATH: no venv, no pip."""
    calls = tmp_path / "calls"
    shim = tmp_path / "bin" / "python3"
    shim.parent.mkdir()
    # The shim answers the CUDA probe with success and records every other call instead of running it.
    shim.write_text(f'#!/bin/sh\nif [ "$1" = -c ]; then exit 0; fi\necho "PYTHONPATH=$PYTHONPATH $*" >> {calls}\n')
    shim.chmod(0o755)
    res = subprocess.run([str(REPO / "run.sh"), "gpu-check", "--out", "x.md"], capture_output=True, text=True,
                         timeout=60, env={**os.environ, "PATH": f"{shim.parent}{os.pathsep}{os.environ['PATH']}",
                                          "BTCDET_VENV": str(tmp_path / "no_venv"), "PYTHONPATH": ""})
    assert res.returncode == 0, res.stderr
    assert calls.read_text() == f"PYTHONPATH={REPO} benchmarks/gpu_check.py --out x.md\n"
    assert not (tmp_path / "no_venv").exists()


@pytest.mark.parametrize(("extra", "message"), [
    (["--device", "tpu"], "--device tpu: choose cuda, cuda:N or cpu"),
    (["--frames", "0"], "--frames, --epochs and --repeats must be at least 1"),
    (["--repeats", "-1"], "--frames, --epochs and --repeats must be at least 1"),
    (["--budget", "0"], "--budget 0: must be > 0 seconds"),
    (["--config", "nope"], "--config nope: no btc_model/configs/nope.toml"),
    (["--steps", "sparse,warp"], "--steps warp: choose from"),
    (["--out", "/nonexistent/dir/x.md"], "folder /nonexistent/dir does not exist"),
])
def test_bad_arguments_are_one_usage_line(extra, message, monkeypatch, capsys, tmp_path):
    """Refused before any step runs or anything is written."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("gpu_check_args", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, spec.name, module)  # its dataclasses look their module up there
    spec.loader.exec_module(module)
    monkeypatch.chdir(tmp_path)
    assert_usage_error(module.parse_args, ["gpu_check.py", "--device", "cpu", *extra], message, monkeypatch, capsys)
    assert list(tmp_path.iterdir()) == []
