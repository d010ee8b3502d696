#!/usr/bin/env bash
# Make the job environment in a virtualenv: the project from this checkout with its GPU extra.
#   deploy/install-env.sh [VENV_DIR] [EXTRA]      (defaults: ~/btfdist-env, gpu; EXTRA=gpu-cuda13 on CUDA 13)
# Run it on a node that sees the same home/scratch file system as the GPU nodes; jobs then
# `source VENV_DIR/bin/activate` (configs/slurm-gpu.yaml: cluster.jobqueue.environment).
set -euo pipefail
venv="${1:-$HOME/btfdist-env}"
extra="${2:-gpu}"
repo="$(cd "$(dirname "$0")/.." && pwd)"
python3 -m venv "$venv"
"$venv/bin/python" -m pip install -q --upgrade pip
"$venv/bin/python" -m pip install -e "$repo[$extra]"
"$venv/bin/python" -c "import btfdist, dask_jobqueue; print('btfdist', btfdist.__version__, 'in', '$venv')"
