#!/usr/bin/env bash
# One entry point for a fresh clone: `./run.sh demo` (end-to-end job on generated data), `./run.sh test`,
# `./run.sh gpu-check` (every GPU measurement in one call, on a CUDA machine).
# demo and test first create .venv and install the package if that has not been done yet; gpu-check never installs.
set -euo pipefail
cd "$(dirname "$0")"
VENV=${BTCDET_VENV:-.venv}

setup() {
    if [ ! -x "$VENV/bin/python" ]; then
        python3 -m venv "$VENV"
    fi
    if ! "$VENV/bin/python" -c "import btc_prep, btc_model, cli, pytest, xdist" 2>/dev/null \
       || [ pyproject.toml -nt "$VENV/.btcdet-installed" ]; then
        "$VENV/bin/python" -m pip install -q --upgrade pip
        # The CPU wheel of torch 2.13.0 first, so pip never picks a multi-GB CUDA build for the range.
        "$VENV/bin/python" -m pip install -q torch==2.13.0
        "$VENV/bin/python" -m pip install -q -e ".[test]"
        # Compile the numba kernels into their cache now, not in the first btc-eval / btc-detect (10-25 s).
        "$VENV/bin/python" -m btc_model.warmup
        touch "$VENV/.btcdet-installed"
    fi
}

cmd=${1:-}
shift || true
case "$cmd" in
    demo)
        setup
        exec "$VENV/bin/python" -m cli.demo "$@"
        ;;
    test)
        setup
        # The gate first: lint the whole tree and type-check btc_prep (settings in pyproject.toml), then the tests.
        "$VENV/bin/ruff" check .
        "$VENV/bin/python" -m mypy
        # Two processes (pytest-xdist): the suite's tests are mostly single-threaded; `-n 0` runs them in one.
        # worksteal: a process that runs out of tests takes pending ones from the other.
        exec "$VENV/bin/python" -m pytest -q -n 2 --dist worksteal tests "$@"
        ;;
    gpu-check)
        # No setup: a GPU machine may be offline, so gpu-check installs nothing. A python3 whose torch sees CUDA
        # runs it as it is, the repository on its path; otherwise the venv's Python, if there is one, and then
        # python3 (gpu_check.py says in one line what is missing: CUDA, or a package).
        if python3 -c 'import torch; assert torch.cuda.is_available()' 2>/dev/null || [ ! -x "$VENV/bin/python" ]; then
            PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}" exec python3 benchmarks/gpu_check.py "$@"
        fi
        exec "$VENV/bin/python" benchmarks/gpu_check.py "$@"
        ;;
    *)
        echo "usage: ./run.sh demo [--dataset kitti|waymo] [--out DIR] | ./run.sh test [pytest args] | ./run.sh gpu-check" >&2
        exit 2
        ;;
esac
