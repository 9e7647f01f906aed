"""Side by side: the same route-free checkpoints under d2bc 0.1's testbed and the CARLA-like one.

Evaluates the chosen epochs of every run in RUNS_DIR from the fixed Town01 start (5 rollouts,
the preset's horizon) under `carla` (paper termination), `carla` (authors termination) and
`legacy`, then each diffusion method's best `carla` checkpoint with three samplers, appending
to OUT/rollouts.jsonl (resumable: finished checkpoints are skipped), and prints one table.

    python scripts/measure_testbeds.py outputs/carla-free-quick/runs --epochs 2 4 6 8 \
        --out outputs/testbeds --data-dir ../shared
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import numpy as np

from d2bc.envs.driving.diversity import diversity
from d2bc.envs.driving.env import load_town
from d2bc.evaluate.sweep import (
    RolloutLog,
    load_trajectory,
    run_checkpoints,
    sweep,
    top_checkpoints,
)
from d2bc.experiments.carla_free import EXPERIMENT
from d2bc.experiments.driving import SAMPLERS, _Evaluator


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path)
    parser.add_argument("--epochs", type=int, nargs="+", required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--stages", nargs="+", default=["carla", "legacy", "samplers"])
    args = parser.parse_args()
    exp = EXPERIMENT.presets[args.preset]
    checkpoints = [
        c
        for run in sorted(args.runs.iterdir())
        for c in run_checkpoints(run)
        if c.epoch in args.epochs
    ]
    log = RolloutLog(args.out)

    def evaluator(testbed: str, termination: str = "paper", sampler=None) -> _Evaluator:
        preset = replace(exp, testbed=testbed)
        return _Evaluator(
            EXPERIMENT, preset, args.seed, args.data_dir, False, None, termination, sampler
        )

    for stage in args.stages:
        if stage == "carla":
            sweep(log, "sweep", checkpoints, ["Town01"], evaluator("carla"), True)
        elif stage == "legacy":
            sweep(log, "legacy", checkpoints, ["Town01"], evaluator("legacy"), True)
        elif stage == "authors":
            sweep(log, "authors", checkpoints, ["Town01"], evaluator("carla", "authors"), True)
        elif stage == "town02":
            best = top_checkpoints(log.select("sweep", "Town01"), 1)
            by_key = {(c.run, c.epoch): c for c in checkpoints}
            chosen = [by_key[v[0]] for v in best.values()]
            sweep(log, "town02", chosen, ["Town02"], evaluator("carla"), True)
        elif stage == "samplers":
            best = top_checkpoints(log.select("sweep", "Town01"), 1)
            by_key = {(c.run, c.epoch): c for c in checkpoints}
            chosen = [by_key[v[0]] for m, v in best.items() if m != "MSE-BC"]
            own = exp.run_config().policy.diffusion
            for name, fields in SAMPLERS.items():
                if replace(own, **fields) == own:
                    continue  # the preset's own sampler: the sweep rows hold it
                sweep(
                    log,
                    f"sampler-{name}",
                    chosen,
                    ["Town01"],
                    evaluator("carla", "paper", fields),
                    True,
                )

    towns = {name: load_town(name, args.data_dir)[0] for name in ("Town01", "Town02")}
    print("| stage | method | epoch | mean distance (m) | min-max | decision sequences | "
          "steer jitter | endings | wall s |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|")
    groups: dict[tuple, list[dict]] = {}
    for r in log.rows:
        groups.setdefault((r["group"], r["town"], r["method"], r["epoch"]), []).append(r)
    for (stage, _, method, epoch), rows in sorted(groups.items()):
        d = np.array([r["distance_m"] for r in rows])
        endings: dict[str, int] = {}
        for r in rows:
            endings[r["ending"]] = endings.get(r["ending"], 0) + 1
        jitter = np.mean([r["steer_jitter"] for r in rows])
        ends = " ".join(f"{k}:{v}" for k, v in sorted(endings.items()))
        trajectories = [load_trajectory(args.out, r["trajectory"]) for r in rows]
        div = diversity(towns[rows[0]["town"]], trajectories)
        print(
            f"| {stage} | {method} | {epoch} | {d.mean():.1f} | {d.min():.1f}-{d.max():.1f} | "
            f"{div['distinct_sequences']}/{len(rows)} | {jitter:.3f} | {ends} | "
            f"{rows[0]['wall_s']:.0f} |"
        )


if __name__ == "__main__":
    main()
