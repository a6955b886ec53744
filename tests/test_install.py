"""A plain (not editable) `pip install` works away from the source tree: configs load by name from the
installed package, the console scripts run, and btc-train trains by a packaged config's name."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import synth_sources

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> tuple[Path, dict]:
    """The package built from a copy of the tree and installed into its own folder (dependencies: this venv's)."""
    root = tmp_path_factory.mktemp("install")
    src = root / "src"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", "__pycache__",
                                                             "demo_out", "tests", "benchmarks"))
    target = root / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--no-build-isolation", "--target",
                    str(target), str(src)], check=True, capture_output=True)
    shutil.rmtree(src)  # nothing may still point into a source tree
    env = {**os.environ, "PYTHONPATH": str(target)}
    return target, env


def _run(cmd: list[str], env: dict, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=600)


def test_imports_come_from_the_install(installed, tmp_path):
    target, env = installed
    res = _run([sys.executable, "-c", "import btc_model, btc_prep, cli; print(btc_model.__file__)"], env, tmp_path)
    assert res.returncode == 0 and res.stdout.startswith(str(target)), res.stdout + res.stderr
    res = _run([sys.executable, "-c", ("from btc_model.config import load_config, packaged_configs; "
                "print(packaged_configs()); load_config('kitti_car'); load_config('synth_tiny.toml')")], env, tmp_path)
    assert res.returncode == 0 and "kitti_car" in res.stdout, res.stderr


def test_console_scripts_and_train_by_config_name(installed, tmp_path):
    """The console scripts of the install run; btc-train takes a packaged config by its name and trains a step on
    a small generated split (made here by the checkout's code: the demo end to end is tests/test_demo_kitti.py)."""
    target, env = installed
    env = {**env, "PATH": f"{target / 'bin'}{os.pathsep}{env['PATH']}"}
    for script in ("btc-prep", "btc-eval", "btc-detect", "btc-viz"):
        res = _run([script, "--help"], env, tmp_path)
        assert res.returncode == 0 and "Usage:" in res.stdout, (script, res.stderr[-2000:])
    sources = synth_sources(tmp_path / "data")
    train = _run(["btc-train", "--config", "synth_tiny", "--data-root", str(sources.data_root), "--gtdb",
                  str(sources.gtdb_dir), "--out", str(tmp_path / "run"), "--max-steps", "1", "--threads", "2",
                  "--workers", "0"], env, tmp_path)
    assert train.returncode == 0, train.stderr[-2000:]
    assert "trained 1 steps" in train.stdout and (tmp_path / "run" / "latest.pt").is_file()
