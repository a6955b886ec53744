#!/usr/bin/env bash
# One entry point for a fresh clone: `./run.sh demo` (end-to-end job on generated data), `./run.sh test`,
# `./run.sh gpu-check` (every GPU measurement in one call, on a CUDA machine).
# Each command first creates .venv and installs the package if that has not been done yet.
set -euo pipefail
cd "$(dirname "$0")"
VENV=${BTCDET_VENV:-.venv}

setup() {
    if [ ! -x "$VENV/bin/python" ]; then
        python3 -m venv "$VENV"
    fi
    if ! "$VENV/bin/python" -c "import btc_prep, btc_model, cli, pytest" 2>/dev/null \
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
        exec "$VENV/bin/python" -m pytest -q tests "$@"
        ;;
    gpu-check)
        setup
        exec "$VENV/bin/python" benchmarks/gpu_check.py "$@"
        ;;
    *)
        echo "usage: ./run.sh demo [--dataset kitti|waymo] [--out DIR] | ./run.sh test [pytest args] | ./run.sh gpu-check" >&2
        exit 2
        ;;
esac
