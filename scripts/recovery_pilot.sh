#!/usr/bin/env bash
# The Table 5 pilot with recovery demonstrations (carla-route --preset recovery-pilot, seed 10),
# a method at a time, each into RUNS/rp-s10-<method>, resumably; a finished part is kept in
# docs/results/kept/recovery-pilot-s10-<method> (commit it). Run again after an interruption:
#   RUNS=/work/runs D2BC_DATA_DIR=../shared bash scripts/recovery_pilot.sh [METHOD ...]
# The whole script is one brace group ending in exit: editing it while it runs changes nothing.
{
set -euo pipefail
cd "$(dirname "$0")/.."
: "${D2BC_DATA_DIR:?set D2BC_DATA_DIR: the pilot reads the maps}"
RUNS=${RUNS:-runs}
export TQDM_MININTERVAL=${TQDM_MININTERVAL:-60}
parts=("$@")
[ ${#parts[@]} -gt 0 ] || parts=(diffusion-2bc diffusion-bc mse-bc)
for v in "${parts[@]}"; do
  kept="docs/results/kept/recovery-pilot-s10-$v"
  out="$RUNS/rp-s10-$v"
  if [ -d "$kept" ]; then echo "$v: kept ($kept)"; continue; fi
  echo "== $v start $(date -u +%H:%M:%S)"
  .venv/bin/d2bc reproduce carla-route --preset recovery-pilot --seed 10 --variants "$v" \
    --out "$out" --data-dir "$D2BC_DATA_DIR" --train-precision fp32
  echo "== $v end $(date -u +%H:%M:%S)"
  .venv/bin/python scripts/keep_study.py --no-answers --as "recovery-pilot-s10-$v" "$out"
done
exit 0
}
