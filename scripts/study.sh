#!/usr/bin/env bash
# Runs a part of the pre-registered study (docs/results/study.md) seed by seed, resumably:
#   RUNS=/work/runs bash scripts/study.sh Q0|Q1|Q3 [SEED ...]    (default: the registered seeds)
#   RUNS=/work/runs bash scripts/study.sh all                    (Q0, then Q1, then Q3)
# Each seed's folder is RUNS/study-<q>-s<S>; an interrupted seed resumes where it stopped when
# this is run again, a finished one is skipped. Q1 runs Q2's arms too (one folder per seed).
# Each finished seed's small copy goes to docs/results/kept/ (scripts/keep_study.py): commit it.
set -euo pipefail
cd "$(dirname "$0")/.."
part=${1:?usage: scripts/study.sh Q0|Q1|Q3|all [SEED ...]}
shift
if [ "$part" = all ]; then  # the registered order; each part skips its finished seeds
  : "${D2BC_DATA_DIR:?set D2BC_DATA_DIR: Q1 and Q3 read the maps}"
  for p in Q0 Q1 Q3; do bash "$0" "$p"; done
  exit 0
fi
RUNS=${RUNS:-runs}
export TQDM_MININTERVAL=${TQDM_MININTERVAL:-60}
case "$part" in
  Q0) command=(claw --preset quick); registered=(10 11 12 13 14 15 16 17 18 19 20 21) ;;
  Q1) command=(carla-free --preset study --data-dir "${D2BC_DATA_DIR:?set D2BC_DATA_DIR}")
      registered=(10 11 12 13 14 15 16 17 18 19 20 21) ;;
  Q3) command=(carla-route --preset study-pilot --data-dir "${D2BC_DATA_DIR:?set D2BC_DATA_DIR}")
      registered=(10) ;;
  *) echo "scripts/study.sh: part $part: expected Q0, Q1, Q3 or all" >&2; exit 2 ;;
esac
seeds=("$@")
[ ${#seeds[@]} -gt 0 ] || seeds=("${registered[@]}")
name=$(echo "$part" | tr 'Q' 'q')
for s in "${seeds[@]}"; do
  out="$RUNS/study-$name-s$s"
  if [ -f "$out/results.md" ] || [ -f "$out/report.md" ]; then echo "seed $s: done ($out)"; continue; fi
  echo "seed $s: $(date -u +%FT%TZ) start"
  .venv/bin/d2bc reproduce "${command[@]}" --seed "$s" --out "$out" \
    --train-precision fp32 --inference-precision fp32
  echo "seed $s: $(date -u +%FT%TZ) done"
  .venv/bin/python scripts/keep_study.py "$out"
done
