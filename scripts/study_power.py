"""The power calculation behind docs/results/study.md, from the kept folders' seeds pages.

    python scripts/study_power.py

For each question: the spread of the paired log ratio (arm over control, within one seed) in
the kept seeds, the planning sd (the larger of that and the stated floor), and the trainings
per arm a paired t-test needs for the stated effect (two-sided, Holm's first level alpha/m,
power 0.8): n = ((z_a + z_b) sd / log effect)^2 + z_a^2 / 2 (Guenther 1981's correction of the
normal approximation for the t-test).
"""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from pathlib import Path

from scipy.stats import norm

SEEDS = Path(__file__).resolve().parents[1] / "docs" / "results" / "seeds"


def values(page: str, metric: str) -> dict[str, dict[int, float]]:
    out: dict[str, dict[int, float]] = defaultdict(dict)
    with open(SEEDS / page / "seeds.csv") as f:
        for r in csv.DictReader(f):
            if r["metric"] == metric:
                out[r["row"]][int(r["seed"])] = float(r["value"])
    return out


def log_ratios(table, arm: str, control: str) -> list[float]:
    both = sorted(set(table[arm]) & set(table[control]))
    return [math.log(table[arm][s] / table[control][s]) for s in both]


def sd(xs: list[float]) -> float:
    m = sum(xs) / len(xs)
    return math.sqrt(sum((x - m) ** 2 for x in xs) / (len(xs) - 1))


def trainings(planning_sd: float, effect: float, alpha: float, power: float = 0.8) -> int:
    za, zb = norm.ppf(1 - alpha / 2), norm.ppf(power)
    return math.ceil(((za + zb) * planning_sd / math.log(effect)) ** 2 + za**2 / 2)


def main() -> None:
    claw = values("claw-alpha", "distance to pixel centres (px)")
    control = "Diffusion-BC, 100% data"
    seen = []
    for arm in ("Diffusion-2BC (fixed 0.3), 100% data", "Diffusion-2BC (exponential), 100% data"):
        r = log_ratios(claw, arm, control)
        seen += [x - sum(r) / len(r) for x in r]
        print(f"Q0 {arm}: log ratios {[round(x, 3) for x in r]}")
    # pooled over both arms (centred per arm), and one retraining of one seed on two CPU kinds
    # (1.389 against 1.202 px: one model's log spread 0.145, a ratio's sqrt(2) times that)
    pooled = math.sqrt(sum(x * x for x in seen) / (len(seen) - 2))
    retrained = math.sqrt(2) * abs(math.log(1.389 / 1.202))
    plan = max(pooled, retrained, 0.15)
    print(f"Q0 pooled sd {pooled:.3f}, retraining {retrained:.3f}, planning sd {plan:.3f}")
    for effect in (1.10, 1.15, 1.25):
        print(f"  effect {effect}: {trainings(plan, effect, 0.05 / 2)} seeds (Holm, 2 tests)")
    free = values("carla-free-ablation-core", "Town01, several starts (m)")
    free2 = values("carla-free-ablation-core", "Town02, several starts (m)")
    for name, table in (("Town01", free), ("Town02", free2)):
        for arm in ("Diffusion-2BC", "Diffusion-2BC (fixed 0.3)"):
            print(f"Q1/Q2 {name} {arm} / Diffusion-BC: "
                  f"{[round(x, 3) for x in log_ratios(table, arm, 'Diffusion-BC')]}")  # fmt: skip
    # the recomputation over every kept folder: sd of log distance between seeds 0.70
    # (Town01) and 0.53 (Town02); a paired ratio of two independent trainings: sqrt(2) times
    for town, spread in (("Town01", 0.70), ("Town02", 0.53)):
        ratio_sd = math.sqrt(2) * spread
        for alpha, label in ((0.05 / 2, "Holm first of 2"), (0.05, "last of Holm")):
            print(f"Q1 {town}: ratio sd {ratio_sd:.2f}; 2x at alpha {alpha:.3f} ({label}): "
                  f"{trainings(ratio_sd, 2.0, alpha)} seeds")  # fmt: skip


if __name__ == "__main__":
    main()
