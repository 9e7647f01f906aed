#!/usr/bin/env bash
# The paper-scale GPU check (benchmarks/gpu_check.py): prints one JSON object.
#   bash scripts/gpu_check.sh                        # on a GPU machine, at most 8 minutes
#   bash scripts/gpu_check.sh --device cpu --tiny    # a smoke run on any CPU, under a minute
# Maps and routes come from --data-dir or $D2BC_DATA_DIR (the end-to-end part needs them).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-$( [ -x .venv/bin/python ] && echo .venv/bin/python || echo python3 )}
export PYTHONPATH="benchmarks${PYTHONPATH:+:$PYTHONPATH}" TQDM_DISABLE=1
exec timeout --signal=INT 480 "$PYTHON" benchmarks/gpu_check.py "$@"
