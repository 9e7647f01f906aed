"""Route-free CARLA BEV driving, Town01 -> Town02 (paper Sec. 5.5-6.5, Table 6, Figs. 5-6).

34 expert routes through Town01 junctions, no route channel; 5 rollouts per checkpoint from one
fixed start; the 5 best Town01 checkpoints per method are then driven in Town02 unchanged.
d2bc reproduce carla-free --preset quick|paper --out DIR
"""

from d2bc.experiments.driving import DrivingExperiment, DrivingPreset

PRESETS = {
    "paper": DrivingPreset("carla-free/paper", trainings=2, horizon=3000, rollouts=5),
    # 64 px, 20 epochs, a checkpoint every 4, one model per method (sized for ~2 h on 2 cores).
    "medium": DrivingPreset("carla-free/medium", trainings=1, horizon=3000, rollouts=5),
    # 64 px, 8 epochs, a checkpoint every 2, one model per method; the paper's horizon, so
    # the 2 best Town01 checkpoints per model go to Town02.
    "quick": DrivingPreset(
        "carla-free/quick", trainings=1, horizon=3000, rollouts=5, top_k=2, terminations=("paper",)
    ),
}

EXPERIMENT = DrivingExperiment("carla-free", route_conditioned=False, presets=PRESETS)
