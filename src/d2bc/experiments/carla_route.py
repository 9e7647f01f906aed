"""Route-conditioned CARLA BEV driving (paper Sec. 5.4, Table 5, Fig. 4).

The expert's one Town01 route (Leaderboard route 7, first 1,900 steps) with the planned route
drawn; each model is evaluated on 10 seeded random Town01 routes, ending at an infraction or
the horizon. d2bc reproduce carla-route --preset quick|paper --out DIR
"""

from dataclasses import replace

from d2bc.envs.driving.demonstrations import Recovery
from d2bc.experiments.common import method_variants
from d2bc.experiments.driving import DrivingExperiment, DrivingPreset, carla_quick_run, carla_run
from d2bc.policies.alpha import AlphaSchedule

ALPHA = AlphaSchedule("fixed", 0.3)  # the paper's route-conditioned alpha (Sec. 5.4)
RUNS = {
    "carla-route/paper": lambda: carla_run(192, 300, 50, ALPHA),
    "carla-route/medium": lambda: carla_quick_run(80, 20, ALPHA),
    "carla-route/quick": lambda: carla_quick_run(30, 10, ALPHA),
}

PRESETS = {
    "paper": DrivingPreset("carla-route/paper", trainings=3, horizon=3000, rollouts=10),
    # 64 px, 80 epochs, checkpoints every 20, 2 models per method.
    "medium": DrivingPreset("carla-route/medium", trainings=2, horizon=3000, rollouts=10),
    # 64 px, 30 epochs, checkpoints every 10, 2 models per method; the paper's horizon.
    "quick": DrivingPreset(
        "carla-route/quick", trainings=2, horizon=3000, rollouts=10, terminations=("paper",)
    ),
}

# The pre-registered study's Q3 pilot (docs/results/study.md): the paper's 300 epochs at the
# quick preset's 64 px and encoder, one model per method, read at its last epoch alone. Its
# methods are variants (`method_variants`: the same trainings), so that each method, about
# 2 h on 2 cores, runs in a sitting of its own (`--variants diffusion-bc`) and is kept
# before the next starts: the whole pilot (about 6 h) outlasts a sitting.
PRESETS["study-pilot"] = DrivingPreset(
    "carla-route/quick", trainings=1, horizon=3000, rollouts=10, terminations=("paper",),
    overrides=("train.epochs=300", "train.checkpoint_every=50", "train.eval_every=50"),
    sweep_epochs="last", samplers=False, variants=method_variants(),
)  # fmt: skip

# Beyond the paper (docs/results/carla-route.md, "Recovery demonstrations"): the paper's
# clean ~1,900 pairs of one route, plus two perturbed episodes of it whose executed steering
# is pulsed while the labels stay the clean expert's (`envs.driving.noiser`, setting d2bc;
# DART, Laskey et al. 2017; CIL, Codevilla et al. 2018), 5,700 pairs in all. The route is
# Leaderboard route 0, which turns both ways (route 7, the paper presets', turns only right:
# docs/results/routes.md). Evaluated as a reviewer reads a driving paper: under the authors'
# termination with the paper's rule's end recorded in each rollout (both columns from one set
# of rollouts), evaluation routes whose first junction is at least EVAL_CLEAR_M ahead of their
# start, each checkpoint also on its own training route, and where each rollout ended.
# The methods are variants, so that each trains and is evaluated in a sitting of its own.
# This project's choice: a car at rest a few metres before a junction is a state the
# demonstrations hold at most once (route 0 starts 17 m before its first junction), and every
# model of the study's Q3 pilot stayed blocked on a seed-10 route that started 6 m before a
# left turn; 30 m leaves room to reach the expert's turn speed from rest (5 m/s after 7 m).
EVAL_CLEAR_M = 30.0
RECOVERY = DrivingPreset(
    "carla-route/quick", trainings=1, horizon=3000, rollouts=10, terminations=("authors",),
    training_route=0, recovery=Recovery("d2bc", 2), eval_start_clear_m=EVAL_CLEAR_M,
    own_route=True, samplers=False, variants=method_variants(),
)  # fmt: skip
# The quick preset's gradient steps (30 epochs of 1,900 pairs = 10 of 5,700): checkpoints at 5, 10.
PRESETS["recovery-quick"] = replace(
    RECOVERY, overrides=("train.epochs=10", "train.checkpoint_every=5", "train.eval_every=5")
)
# The Table 5 pilot in that regime: the paper's gradient steps and evaluation grid. An epoch
# of 5,700 pairs is 179 batches of 32 (the paper's 1,900 pairs: 60), so 17 epochs are 3,043
# steps against the paper's 50 epochs' 3,000: 102 epochs with a checkpoint every 17 are the
# paper's 300 epochs evaluated every 50 (within 1.5%).
PRESETS["recovery-pilot"] = replace(
    RECOVERY, overrides=("train.epochs=102", "train.checkpoint_every=17", "train.eval_every=17")
)

EXPERIMENT = DrivingExperiment("carla-route", route_conditioned=True, presets=PRESETS)
