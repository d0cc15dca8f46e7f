#!/usr/bin/env bash
# Create .venv with the pinned CPU stack and drivekit installed in editable mode.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip
# the CPU build of torch first, so nothing pulls a multi-GB CUDA build
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -c constraints.txt -e ".[test,rerun,ray,s3]"
# the interop extra: the outside Zarr v3 reader (tensorstore) the format tests compare against
.venv/bin/python -m pip install -q -c constraints.txt -e ".[interop]"
