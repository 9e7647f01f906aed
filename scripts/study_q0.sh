#!/usr/bin/env bash
# Runs the study's Q0 (docs/results/study.md) seed by seed, resumably: each seed's folder is
# RUNS/study-q0-sS; an interrupted seed resumes where it stopped when this is run again. Each
# finished seed's small copy goes to docs/results/kept/study-q0-sS (scripts/keep_study.py).
#   RUNS=/work/runs bash scripts/study_q0.sh [SEED ...]      (default: the registered 10..21)
set -euo pipefail
cd "$(dirname "$0")/.."
RUNS=${RUNS:-runs}
seeds=("$@")
[ ${#seeds[@]} -gt 0 ] || seeds=(10 11 12 13 14 15 16 17 18 19 20 21)
export TQDM_MININTERVAL=${TQDM_MININTERVAL:-60}
for s in "${seeds[@]}"; do
  out="$RUNS/study-q0-s$s"
  if [ -f "$out/results.md" ]; then echo "seed $s: done ($out)"; continue; fi
  echo "seed $s: $(date -u +%FT%TZ) start"
  .venv/bin/d2bc reproduce claw --preset quick --seed "$s" --out "$out" \
    --train-precision fp32 --inference-precision fp32
  echo "seed $s: $(date -u +%FT%TZ) done"
  .venv/bin/python scripts/keep_study.py "$out"   # its small copy, to commit
done
