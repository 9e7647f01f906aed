"""Exploratory: do the route-free study's (Q1) distances depend on the CPU kind a seed ran on?

Seeds 10-17 trained and evaluated on AVX2-only AMD EPYC machines, seeds 18-21 on AVX-512 ones
(each kept folder's cpu.json). Per town and method, the mean log several-start distance of the
AVX-512 seeds minus that of the AVX2 seeds, with an exact permutation p over every split of
the 12 seeds into 4 and 8 (two-sided, uncorrected). Decided after the results were seen.

    python scripts/study_cpu_kind.py
"""

from __future__ import annotations

import csv
import itertools
import json
from pathlib import Path

import numpy as np

KEPT = Path(__file__).resolve().parents[1] / "docs" / "results" / "kept"
METHODS = ("MSE-BC", "Diffusion-BC", "Diffusion-2BC")


def main() -> None:
    seeds, kinds, logs = [], [], {}
    for folder in sorted(KEPT.glob("study-q1-s*")):
        cpu = json.loads((folder / "cpu.json").read_text())
        seeds.append(int(folder.name.rsplit("s", 1)[1]))
        kinds.append("avx512f" in cpu.get("flags", []) or "avx512" in str(cpu).lower())
        with open(folder / "rollouts.csv") as f:
            rows = [r for r in csv.DictReader(f) if r["group"] == "multistart"]
        for town, method in itertools.product(("Town01", "Town02"), METHODS):
            d = [float(r["distance_m"]) for r in rows if (r["town"], r["method"]) == (town, method)]
            logs.setdefault((town, method), []).append(float(np.log(np.mean(d))))
    fast = np.array(kinds)
    print(f"seeds {seeds}; AVX-512: {[s for s, k in zip(seeds, kinds, strict=True) if k]}")
    print("| town | method | AVX-512 minus AVX2, mean log distance | ratio | permutation p |")
    print("|---|---|---|---|---|")
    for (town, method), values in logs.items():
        v = np.array(values)
        observed = v[fast].mean() - v[~fast].mean()
        splits = [
            np.isin(np.arange(len(v)), c)
            for c in itertools.combinations(range(len(v)), int(fast.sum()))
        ]
        diffs = np.array([v[s].mean() - v[~s].mean() for s in splits])
        p = float(np.mean(np.abs(diffs) >= abs(observed) - 1e-12))
        print(f"| {town} | {method} | {observed:+.2f} | {np.exp(observed):.2f}x | {p:.3f} |")


if __name__ == "__main__":
    main()
