"""Print the Diffusion-2BC ablation table of docs/results/junction-probe.md from a seeds.csv.

    python scripts/ablation_table.py docs/results/seeds/carla-free-ablation/seeds.csv

Each cell is "seed 0 / seed 1" at the run's Town01 peak, as `d2bc seeds` wrote it; "-" where
a seed has no value yet. The closed-loop counts are the shares times the passes; "ended in the
pass" is what the lost, left and right passes leave. The table's rows are written from this
output, not by hand.
"""

from __future__ import annotations

import csv
import sys
from collections import defaultdict

# seeds.csv's row names (the rollout log's) -> the page's, in the page's order.
ROWS = {
    "MSE-BC": "MSE-BC",
    "Diffusion-BC": "Diffusion-BC",
    "Diffusion-BC (EMA 0.999)": "Diffusion-BC, EMA",
    "Diffusion-2BC": "Diffusion-2BC (exponential, the paper)",
    "Diffusion-2BC (fixed 0.3)": "Diffusion-2BC, alpha fixed 0.3",
    "Diffusion-2BC (cosine)": "Diffusion-2BC, cosine",
    "Diffusion-2BC (exponential over 8 epochs, 11 epochs)": (
        "Diffusion-2BC, budget matched (11 epochs)"
    ),
    "Diffusion-2BC (exponential per step)": "Diffusion-2BC, alpha per step",
    "Diffusion-2BC (EMA 0.999)": "Diffusion-2BC, EMA",
    "Flow-BC": "Flow-BC (10 Euler steps)",
    "Flow-2BC": "Flow-2BC (exponential, 10 Euler steps)",
}
SEEDS = ("0", "1")
PASSES = "T-stem passes (closed loop)"
SHARE = "T-stem passes {} (closed loop share)"


def cell(values: dict[str, dict[str, float]], metric: str, fmt: str) -> str:
    return " / ".join(format(values[s][metric], fmt) if metric in values[s] else "-" for s in SEEDS)


def counts(values: dict[str, dict[str, float]]) -> list[str]:
    """Passes, lost, left, right and ended in the pass, each 'seed 0 / seed 1'."""
    per_seed = []
    for s in SEEDS:
        v = values[s]
        if PASSES not in v:
            per_seed.append(["-"] * 5)
            continue
        n = round(v[PASSES])
        lost, left, right = (round(v[SHARE.format(k)] * n) for k in ("lost", "left", "right"))
        per_seed.append([str(x) for x in (n, lost, left, right, n - lost - left - right)])
    return [" / ".join(col) for col in zip(*per_seed, strict=True)]


def main(path: str) -> None:
    values: dict[str, dict[str, dict[str, float]]] = defaultdict(lambda: defaultdict(dict))
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            if r["seed"] in SEEDS and r["value"] not in ("", "nan"):
                values[r["row"]][r["seed"]][r["metric"]] = float(r["value"])
    names = [n for n in ROWS if n in values]
    names += sorted(n for n in values if n not in ROWS and not n.startswith("demonstrations"))
    for name in names:
        v = values[name]
        loss = (
            "- / -" if name == "MSE-BC" else cell(v, "generative loss, last training epoch", ".3f")
        )
        cells = [
            cell(v, "Town01, several starts (m)", ".1f"),
            cell(v, "Town02, several starts (m)", ".1f"),
            cell(v, "Town01, T-stem commitment (open loop)", ".3f"),
            *counts(v),
            cell(v, "T-stem steering between exits (closed loop share)", ".2f"),
            loss,
        ]
        print("| " + " | ".join([ROWS.get(name, name), *cells]) + " |")


if __name__ == "__main__":
    main(sys.argv[1])
