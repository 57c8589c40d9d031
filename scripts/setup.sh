#!/usr/bin/env bash
# Set up lalo in ./.venv (idempotent). CPU machines get torch 2.13.0 (CPU build); a machine that
# already has torch >= 2.11 (e.g. a GPU box) keeps it via LALO_SYSTEM_TORCH=1.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  if [ "${LALO_SYSTEM_TORCH:-0}" = "1" ]; then "$PY" -m venv --system-site-packages .venv; else "$PY" -m venv .venv; fi
fi
.venv/bin/python -m pip install -q --upgrade pip
if ! .venv/bin/python -c "import torch" 2>/dev/null; then
  .venv/bin/python -m pip install -q "torch==2.13.0"
fi
stamp=.venv/.lalo-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/python -m pip install -q -e ".[test]"
  touch "$stamp"
fi
