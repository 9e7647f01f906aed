"""The Claw alpha ablation (beyond the paper, which compares two schedules in Table 4):
Diffusion-2BC under seven alpha schedules beside Diffusion-BC (alpha = 0), on Claw's data,
runs and scoring.

d2bc reproduce claw-alpha --preset quick|paper --seed S --out DIR      (one folder per seed)
d2bc seeds claw-alpha DIR_S0 DIR_S1 --out DIR                          (mean and spread)

The folder is a Claw folder (see `d2bc.experiments.claw`): runs `<method>-<schedule>-100`,
results.csv, results.md. The schedules: alpha fixed at 0.1, 0.3, 0.5 and 0.7, and exponential,
cosine and linear from 1.0 to 0.01 over the run (`AlphaSchedule`; exponential is the paper's).
"""

from __future__ import annotations

from d2bc.experiments import claw
from d2bc.experiments.claw import ClawExperiment, ClawPreset
from d2bc.policies import AlphaSchedule

SCHEDULES = (
    *((f"fixed{round(v * 10)}", AlphaSchedule("fixed", v)) for v in (0.1, 0.3, 0.5, 0.7)),
    ("exp", AlphaSchedule("exponential")),
    ("cosine", AlphaSchedule("cosine")),
    ("linear", AlphaSchedule("linear")),
)
KINDS = ("diffusion_bc", "diffusion_2bc")  # Diffusion-BC: alpha = 0


def _preset(num_pairs: int, run: str) -> ClawPreset:
    return ClawPreset(num_pairs=num_pairs, run_preset=run, fractions=(1.0,), kinds=KINDS,
                      alphas=SCHEDULES)  # fmt: skip


PRESETS = {
    "paper": _preset(20_000, "claw-alpha/paper"),
    "quick": _preset(8_000, "claw-alpha/quick"),
}
# Claw's run configurations, each schedule set in place of the run's own alpha.
RUNS = {"claw-alpha/paper": claw.RUNS["claw/paper"], "claw-alpha/quick": claw.RUNS["claw/quick"]}

EXPERIMENT = ClawExperiment("claw-alpha", PRESETS)
