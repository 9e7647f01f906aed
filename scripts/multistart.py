"""The multi-start protocol alone, for chosen checkpoints (the `reproduce`/`evaluate` sweep runs
it for each method's best Town01 checkpoint): every checkpoint of the given epochs from the
preset's seeded starts (`DrivingPreset.multi_start`) in each town, into OUT/rollouts.jsonl, and
the "Several starts" table printed, with the seconds each (checkpoint, town) took.

    python scripts/multistart.py RUN [RUN ...] --epochs 8 --out DIR [--towns Town01 Town02]
        [--preset quick] [--seed 0] [--inference-precision fp32] [--data-dir ../shared]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from d2bc.evaluate.sweep import RolloutLog, run_checkpoints, sweep
from d2bc.experiments.carla_free import EXPERIMENT
from d2bc.experiments.driving import TOWNS, _Evaluator
from d2bc.experiments.protocol import Context
from d2bc.files import one_writer
from d2bc.report.driving import multistart_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+")
    parser.add_argument("--out", required=True)
    parser.add_argument("--epochs", type=int, nargs="+", required=True)
    parser.add_argument("--towns", nargs="+", default=list(TOWNS), choices=list(TOWNS))
    parser.add_argument("--preset", default="quick")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--inference-precision", choices=("auto", "fp32", "bf16"))
    parser.add_argument("--data-dir")
    args = parser.parse_args()
    ctx = Context(Path(args.out), args.preset, args.seed, args.data_dir, True,
                  inference_precision=args.inference_precision)  # fmt: skip
    exp = EXPERIMENT.check(ctx)
    table_name = EXPERIMENT.table_names(exp)
    chosen = [c for run in args.runs for c in run_checkpoints(Path(run), table_name)
              if c.epoch in set(args.epochs)]  # fmt: skip
    evaluator = _Evaluator(EXPERIMENT, exp, ctx.seed, ctx.data_dir, True,
                           precision=ctx.inference_precision, termination=exp.terminations[0],
                           starts=exp.multi_start)  # fmt: skip
    with one_writer(ctx.out):
        log = RolloutLog(ctx.out)
        for ckpt in chosen:
            for town in args.towns:
                start = time.perf_counter()
                sweep(log, "multistart", [ckpt], [town], evaluator, True)
                print(f"{ckpt.method} {ckpt.run} epoch {ckpt.epoch} {town}: "
                      f"{time.perf_counter() - start:.0f} s", flush=True)  # fmt: skip
        print(multistart_table(RolloutLog(ctx.out).rows))


if __name__ == "__main__":
    main()
