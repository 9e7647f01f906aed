#!/usr/bin/env bash
# Creates .venv and installs d2bc with its test tools. Keeps a torch that is already installed
# there; otherwise installs $D2BC_TORCH (default torch==2.13.0: on the project's machines that is
# the CPU build lying on disk, so no multi-GB CUDA download). With a GPU, install your own torch
# into .venv first (or set D2BC_TORCH), and this script keeps it.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
if [ -z "${PYTHON:-}" ]; then
  for candidate in python3.11 python3.12 python3.10 python3; do
    if command -v "$candidate" >/dev/null 2>&1; then PYTHON=$candidate; break; fi
  done
fi
"$PYTHON" -c 'import sys; assert (3, 10) <= sys.version_info[:2] <= (3, 12), sys.version' \
  || { echo "d2bc needs Python 3.10-3.12 (found $("$PYTHON" --version)); set PYTHON=..." >&2; exit 1; }
[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
PIP=("$VENV/bin/python" -m pip --disable-pip-version-check -q)
if ! "$VENV/bin/python" -c 'import torch' >/dev/null 2>&1; then
  "${PIP[@]}" install "${D2BC_TORCH:-torch==2.13.0}"
fi
"${PIP[@]}" install -e ".[dev]"
"$VENV/bin/python" -c 'import torch, d2bc; print(f"d2bc {d2bc.__version__} ready: torch {torch.__version__}, cuda={torch.cuda.is_available()}")'
