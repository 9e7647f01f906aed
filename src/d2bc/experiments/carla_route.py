"""Route-conditioned CARLA BEV driving (paper Sec. 5.4, Table 5, Fig. 4).

The expert's one Town01 route (Leaderboard route 7, first 1,900 steps) with the planned route
drawn; each model is evaluated on 10 seeded random Town01 routes, ending at an infraction or
the horizon. d2bc reproduce carla-route --preset quick|paper --out DIR
"""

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

EXPERIMENT = DrivingExperiment("carla-route", route_conditioned=True, presets=PRESETS)
