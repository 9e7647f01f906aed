"""Route-free CARLA BEV driving, Town01 -> Town02 (paper Sec. 5.5-6.5, Table 6, Figs. 5-6).

34 expert routes through Town01 junctions, no route channel; 5 rollouts per checkpoint from one
fixed start; the 5 best Town01 checkpoints per method are then driven in Town02 unchanged.
Beside it, each method's best Town01 checkpoint is driven from 10 seeded starts per town.
d2bc reproduce carla-free --preset quick|paper --out DIR
"""

from d2bc.experiments.driving import DrivingExperiment, DrivingPreset

# Beside the paper's fixed start: 10 seeded starts x 3 rollouts for each method's best Town01
# checkpoint, in both towns (this project's protocol; one vector of 30 vehicles per checkpoint).
MULTI_START = (10, 3)

PRESETS = {
    "paper": DrivingPreset(
        "carla-free/paper", trainings=2, horizon=3000, rollouts=5, multi_start=MULTI_START
    ),
    # 64 px, 20 epochs, a checkpoint every 4, one model per method (sized for ~2 h on 2 cores).
    "medium": DrivingPreset(
        "carla-free/medium", trainings=1, horizon=3000, rollouts=5, multi_start=MULTI_START
    ),
    # 64 px, 8 epochs, a checkpoint every 2, one model per method; the paper's horizon, so
    # the 2 best Town01 checkpoints per model go to Town02.
    "quick": DrivingPreset(
        "carla-free/quick",
        trainings=1,
        horizon=3000,
        rollouts=5,
        top_k=2,
        terminations=("paper",),
        multi_start=MULTI_START,
    ),
}

EXPERIMENT = DrivingExperiment("carla-free", route_conditioned=False, presets=PRESETS)
