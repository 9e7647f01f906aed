#!/usr/bin/env bash
# Runs a part of the pre-registered study (docs/results/study.md) seed by seed, resumably:
#   RUNS=/work/runs bash scripts/study.sh Q0|Q1|Q3 [SEED ...]    (default: the registered seeds)
#   RUNS=/work/runs bash scripts/study.sh all                    (Q0, then Q1, then Q3)
#   RUNS=/work/runs bash scripts/study.sh status                 (seeds kept, running, left)
# Each seed's folder is RUNS/study-<q>-s<S>; an interrupted seed resumes where it stopped when
# this is run again, a finished or kept one is skipped. Q1 runs Q2's arms too (one folder per seed).
# Q3's pilot runs a method at a time (`--variants`, about 2 h each, so each fits a sitting),
# each into its own folder RUNS/study-q3-s10-<method>, kept as it finishes.
# Each finished seed's small copy goes to docs/results/kept/ (scripts/keep_study.py): commit it.
# The whole script is one brace group ending in exit, so bash reads all of it before it runs
# any of it: editing this file while a runner runs cannot change what that runner does.
{
set -euo pipefail
cd "$(dirname "$0")/.."
part=${1:?usage: scripts/study.sh Q0|Q1|Q3|all|status [SEED ...]}
shift
if [ "$part" = status ]; then  # read-only: what is kept, what RUNS holds, what is left
  for p in Q0 Q1 Q3; do STUDY_LIST=1 bash "$0" "$p"; done
  exit 0
fi
if [ "$part" = all ]; then  # the registered order; each part skips its finished seeds
  : "${D2BC_DATA_DIR:?set D2BC_DATA_DIR: Q1 and Q3 read the maps}"
  for p in Q0 Q1 Q3; do bash "$0" "$p"; done
  exit 0
fi
RUNS=${RUNS:-runs}
export TQDM_MININTERVAL=${TQDM_MININTERVAL:-60}
case "$part" in
  Q0) command=(claw --preset quick); registered=(10 11 12 13 14 15 16 17 18 19 20 21) ;;
  Q1) command=(carla-free --preset study --data-dir "${D2BC_DATA_DIR:-}")
      registered=(10 11 12 13 14 15 16 17 18 19 20 21) ;;
  Q3) command=(carla-route --preset study-pilot --data-dir "${D2BC_DATA_DIR:-}")
      registered=(10); parts=(mse-bc diffusion-bc diffusion-2bc) ;;
  *) echo "scripts/study.sh: part $part: expected Q0, Q1, Q3 or all" >&2; exit 2 ;;
esac
seeds=("$@")
[ ${#seeds[@]} -gt 0 ] || seeds=("${registered[@]}")
name=$(echo "$part" | tr 'Q' 'q')
units=()  # what runs and is kept as one: a seed, or a seed's part (S-<variant>)
for s in "${seeds[@]}"; do
  if [ -n "${parts+x}" ]; then for v in "${parts[@]}"; do units+=("$s-$v"); done
  else units+=("$s"); fi
done
kept_dir() { echo "docs/results/kept/study-$name-s$1"; }  # a unit's small committed copy
run_dir() { echo "$RUNS/study-$name-s$1"; }                 # its full folder on this machine
finished() { [ -f "$1/results.md" ] || [ -f "$1/report.md" ]; }  # claw's page, driving's
if [ -n "${STUDY_LIST:-}" ]; then
  kept=() running=() left=()
  for s in "${units[@]}"; do
    if [ -d "$(kept_dir "$s")" ]; then kept+=("$s")
    elif [ -d "$(run_dir "$s")" ]; then running+=("$s")
    else left+=("$s"); fi
  done
  echo "$part: ${#kept[@]} of ${#units[@]} kept (${kept[*]:-none}); started, not kept: ${running[*]:-none}; not started: ${left[*]:-none}"
  for s in ${running[@]+"${running[@]}"}; do  # where a started seed is: epochs trained, rollouts logged
    out=$(run_dir "$s"); state=running; if finished "$out"; then state="finished, not kept"; fi
    python3 - "$out" "$state" <<'EOF'
import collections, json, sys
from pathlib import Path
out = Path(sys.argv[1])
runs = []
for run in sorted(p for p in (out / "runs").glob("*") if (p / "config.json").is_file()):
    epochs = json.loads((run / "config.json").read_text())["run"]["train"]["epochs"]
    done = sum(1 for _ in open(run / "metrics.jsonl")) if (run / "metrics.jsonl").is_file() else 0
    runs.append(f"{run.name} {done}/{epochs}")
log = out / "rollouts.jsonl"
groups = collections.Counter(json.loads(line)["group"] for line in open(log)) if log.is_file() else {}
print(f"  {out.name}: {sys.argv[2]}; epochs trained: {', '.join(runs) or 'none'}; rollouts logged: "
      + (", ".join(f"{g} {n}" for g, n in groups.items()) or "none"))
EOF
  done
  exit 0
fi
if [ "$part" != Q0 ]; then : "${D2BC_DATA_DIR:?set D2BC_DATA_DIR: $part reads the maps}"; fi
for s in "${units[@]}"; do
  out=$(run_dir "$s")
  if finished "$out"; then echo "seed $s: done ($out)"; continue; fi
  # a kept seed is done even where RUNS is gone (a new machine keeps the repo, not RUNS)
  if [ -d "$(kept_dir "$s")" ]; then echo "seed $s: kept (docs/results/kept)"; continue; fi
  echo "seed $s: $(date -u +%FT%TZ) start"
  variant=(); if [ "${s#*-}" != "$s" ]; then variant=(--variants "${s#*-}"); fi
  .venv/bin/d2bc reproduce "${command[@]}" --seed "${s%%-*}" ${variant[@]+"${variant[@]}"} \
    --out "$out" --train-precision fp32 --inference-precision fp32
  echo "seed $s: $(date -u +%FT%TZ) done"
  # a copy that fails its check is not kept, and the next seed still runs: `status` lists
  # this one as finished, not kept, until scripts/keep_study.py is run on it again
  .venv/bin/python scripts/keep_study.py "$out" || echo "seed $s: NOT KEPT: fix, then run .venv/bin/python scripts/keep_study.py $out"
done
exit
}
