"""An install whose files cannot be written, with HOME and TMPDIR unwritable: numba has no cache locator, the
packages still import and run their kernels (btc_prep.jit.njit compiles them uncached) and say so in one
warning line. Where a cache folder is writable, the kernels are cached as before."""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("btc_prep", "btc_model", "cli")
# Every module with a cached kernel, then one kernel run.
SCRIPT = """
import btc_prep.geometry, btc_prep.heuristic, btc_prep.labels, btc_prep.spherical, btc_prep.synth
import btc_model.point_pool, btc_model.roi_pool, btc_model.evaluation.kitti, btc_model.evaluation.waymo_match
import btc_model.sparse.cpu_kernels, btc_model.sparse.cpu_pairs, btc_model.sparse.norm, btc_model.sparse.rulebook_cpu
import numpy as np
from btc_model.evaluation.iou import _pairwise_image, image_overlap
print(btc_prep.__file__)
print(image_overlap(np.array([[0.0, 0, 10, 10]]), np.array([[5.0, 0, 15, 10]]))[0, 0])
print(type(_pairwise_image._cache).__name__)
"""


def _copy_packages(dest: Path) -> None:
    for name in PACKAGES:
        shutil.copytree(REPO / name, dest / name, ignore=shutil.ignore_patterns("__pycache__"))


def _run(pythonpath: Path, **env: str) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items()
            if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "PYTHONPATH", "HOME", "TMPDIR")}
    # `python -c` puts the working folder first on sys.path: run beside the copy, not in the checkout.
    return subprocess.run([sys.executable, "-c", SCRIPT], env={**base, "PYTHONPATH": str(pythonpath), **env},
                          cwd=pythonpath.parent, capture_output=True, text=True, timeout=300)


@pytest.fixture
def writable_again(tmp_path):
    """Gives the owner write permission back, so that pytest can remove tmp_path."""
    yield
    for path in [tmp_path, *tmp_path.rglob("*")]:
        if path.is_dir() and not path.is_symlink():
            path.chmod(path.stat().st_mode | stat.S_IWUSR)


@pytest.mark.slow
@pytest.mark.usefixtures("writable_again")
def test_a_read_only_install_runs_uncached_with_one_warning(tmp_path):
    install, home, tmp = tmp_path / "install", tmp_path / "home", tmp_path / "tmp"
    _copy_packages(install)
    home.mkdir()
    tmp.mkdir()
    if os.geteuid() == 0:
        # chmod does not stop root. A regular file where a folder must be created stops everyone: numba's
        # locators makedirs __pycache__ beside each source file and ~/.cache/numba.
        for folder in [install, *(p for p in install.rglob("*") if p.is_dir())]:
            (folder / "__pycache__").write_bytes(b"")
        blocker = tmp_path / "blocker"
        blocker.write_bytes(b"")
        home, tmp = blocker / "home", blocker / "tmp"
    subprocess.run(["chmod", "-R", "a-w", str(install), str(tmp_path / "home"), str(tmp_path / "tmp")], check=True)
    result = _run(install, HOME=str(home), TMPDIR=str(tmp))
    assert result.returncode == 0, result.stderr
    where, overlap, cache = result.stdout.split()
    assert Path(where).is_relative_to(install)  # the copy was imported, not the checkout
    assert float(overlap) == 1 / 3
    assert cache == "NullCache"  # numba found no locator: the environment is as hostile as intended
    warning = ("warning: numba finds no writable cache folder (NUMBA_CACHE_DIR unset, the package's __pycache__ "
               "and ~/.cache not writable): its kernels are compiled afresh in each run; set NUMBA_CACHE_DIR to a "
               "writable folder to keep them")
    assert result.stderr.splitlines() == [warning]


@pytest.mark.slow
def test_a_writable_cache_folder_is_still_used(tmp_path):
    install, cache_dir = tmp_path / "install", tmp_path / "numba_cache"
    _copy_packages(install)
    result = _run(install, HOME=str(tmp_path), TMPDIR=str(tmp_path), NUMBA_CACHE_DIR=str(cache_dir))
    assert result.returncode == 0, result.stderr
    assert result.stdout.split()[2] == "FunctionCache" and result.stderr == ""
    assert any(p.suffix == ".nbi" for p in cache_dir.rglob("*"))
