"""Count how the command line answers the bad inputs of tests/test_hostile_inputs.py.

    python scripts/hostile_inputs.py                  # this checkout
    python scripts/hostile_inputs.py --src OLD/src    # another version's source (e.g. git archive)

Each case ends as: clear (exit 2, the expected message on the last line), traceback, silent
(exit 0: accepted), or other (an error, but not the expected message). The fixtures are built
with this checkout; only the command under test runs from `--src`.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT / "tests"), str(ROOT / "src")]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--src", help="the src/ folder whose d2bc answers (default: this one)")
    args = parser.parse_args()
    import test_hostile_inputs as table
    from conftest import make_store
    from d2bc.train import train

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    if args.src:
        env["PYTHONPATH"] = str(Path(args.src).resolve())
    outcomes: Counter[str] = Counter()
    with tempfile.TemporaryDirectory() as tmp:
        fixtures = Path(tmp) / "fixtures"
        make_store(fixtures / "store.zarr", episode_lengths=(6, 5, 7))
        train(table._tiny_config(fixtures / "store.zarr"), fixtures / "run", progress=False)
        for i, case in enumerate(table.CASES):
            if case.needs_maps and table.MAPS is None:
                outcomes["skipped (no maps)"] += 1
                continue
            scratch = Path(tmp) / f"case{i}"
            scratch.mkdir()
            result = subprocess.run(
                [sys.executable, "-m", "d2bc.cli", *case.argv(fixtures, scratch)],
                capture_output=True, text=True, env=env, timeout=600,
            )  # fmt: skip
            lines = result.stderr.strip().splitlines()
            if "Traceback" in result.stderr:
                outcome = "traceback"
            elif result.returncode == 0:
                outcome = "silent"
            elif result.returncode == 2 and lines and case.message in lines[-1]:
                outcome = "clear"
            else:
                outcome = "other"
            outcomes[outcome] += 1
            last = lines[-1][:110] if lines else f"(exit {result.returncode}, no message)"
            print(f"{outcome:<9} {case.name:<30} {last}", flush=True)
    print(f"\n{len(table.CASES)} bad inputs: " + ", ".join(f"{k} {v}" for k, v in outcomes.items()))


if __name__ == "__main__":
    main()
