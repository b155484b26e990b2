#!/usr/bin/env bash
# One-time (idempotent) set-up: a virtual environment in .venv with vlndist installed in editable mode.
# torch is pinned to the CPU build on first install (pip install torch==2.13.0) so that the project's own
# open range never pulls a multi-GB CUDA build; a torch already present is kept.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
. .venv/bin/activate
if ! python -c "import torch" >/dev/null 2>&1; then
  python -m pip install -q "torch==${VLNDIST_TORCH_VERSION:-2.13.0}"
fi
python -m pip install -q -e ".[dev]"
