"""Route-free CARLA BEV driving, Town01 -> Town02 (paper Sec. 5.5-6.5, Table 6, Figs. 5-6).

34 expert routes through Town01 junctions, no route channel; 5 rollouts per checkpoint from one
fixed start; the 5 best Town01 checkpoints per method are then driven in Town02 unchanged.
Beside it, each method's best Town01 checkpoint is driven from 10 seeded starts per town.
d2bc reproduce carla-free --preset quick|medium|paper --out DIR (and the ablation's presets:
quick-ablation, quick-ablation-core, quick-flow)
"""

from dataclasses import replace

from d2bc.envs.driving.demonstrations import Recovery
from d2bc.experiments.driving import DrivingExperiment, DrivingPreset, carla_quick_run, carla_run
from d2bc.policies.alpha import AlphaSchedule, matched_epochs

ALPHA = AlphaSchedule("exponential")  # the paper's route-free alpha (Sec. 5.5)
QUICK_FREE_EPOCHS = 8
RUNS = {
    "carla-free/paper": lambda: carla_run(192, 700, 10, ALPHA),
    "carla-free/medium": lambda: carla_quick_run(20, 4, ALPHA),
    "carla-free/quick": lambda: carla_quick_run(QUICK_FREE_EPOCHS, 2, ALPHA),
}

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

# Which factor moves Diffusion-2BC's commitment and distance: the quick preset's runs beside
# Diffusion-2BC with other alpha schedules, with its diffusion loss budget matched to
# Diffusion-BC's (the exponential schedule still decays over the quick preset's 8 epochs, and
# training goes on at alpha = 0.01 until the summed diffusion weight, sum of 1 - alpha_e,
# equals Diffusion-BC's 8 epochs: 11 epochs), and both diffusion methods with an exponential
# moving average of their weights (decay 0.999, this project's choice: a 1,000-step horizon
# over the quick run's ~4,000 steps). One model per variant and seed: run --seed 0 and
# --seed 1 into two folders and compare them with `d2bc seeds`. One diagnostic beyond the
# paper: the exponential schedule updated at every step instead of every epoch
# (`AlphaSchedule.update`), which asks whether the epoch the 8-epoch run spends at alpha 1.0,
# 1/8 of its training against 1/700 of the paper's, is what starves its denoiser.
MATCHED = matched_epochs(AlphaSchedule("exponential"), QUICK_FREE_EPOCHS)
ABLATION = (
    ("mse-bc", "mse_bc", ()),
    ("diffusion-bc", "diffusion_bc", ()),
    ("diffusion-2bc", "diffusion_2bc", ()),
    ("diffusion-2bc-fixed", "diffusion_2bc", ("train.alpha.name=fixed", "train.alpha.value=0.3")),
    ("diffusion-2bc-cosine", "diffusion_2bc", ("train.alpha.name=cosine",)),
    ("diffusion-2bc-matched", "diffusion_2bc",
     (f"train.epochs={MATCHED}", f"train.alpha.decay_epochs={QUICK_FREE_EPOCHS}")),
    ("diffusion-bc-ema", "diffusion_bc", ("train.ema_decay=0.999",)),
    ("diffusion-2bc-ema", "diffusion_2bc", ("train.ema_decay=0.999",)),
    ("diffusion-2bc-per-step", "diffusion_2bc", ("train.alpha.update=step",)),
)  # fmt: skip
# Fig. 6's overlay rollouts are left out (about a sixth of the rollouts): the ablation asks for
# distances, both termination variants, the several-start protocol and both probes.
PRESETS["quick-ablation"] = DrivingPreset(
    "carla-free/quick", trainings=1, horizon=3000, rollouts=5, top_k=2, multi_start=MULTI_START,
    variants=ABLATION, probe=True, closed_loop_probe=True, samplers=False, overlay_rollouts=0,
)  # fmt: skip

# The ablation's decisive cells, sized so that one seed is collected, trained and evaluated
# in one sitting (about 2.5 h on 2 cores): Diffusion-BC, and Diffusion-2BC with the paper's
# exponential alpha beside alpha fixed 0.3, the variant that moved seed 0's distances. Its
# rows are the full preset's rows for the same seed (the same store, configurations and
# evaluation): `quick-ablation` into the same folder reuses them and adds the other variants.
CORE = ("diffusion-bc", "diffusion-2bc", "diffusion-2bc-fixed")
PRESETS["quick-ablation-core"] = replace(
    PRESETS["quick-ablation"], variants=tuple(v for v in ABLATION if v[0] in CORE)
)

# Beyond the paper: Flow-BC and Flow-2BC (`policies.flow_bc`, 10 Euler steps) route-free,
# evaluated as the ablation evaluates its variants. Its settings are the ablation's but for
# the variants, so it is a part of it: into an ablation folder of the same seed it adds two
# rows to that folder's tables, and `d2bc seeds` sets it beside the ablation's other parts.
# Its runs are the route-free flow policies that `d2bc guide` and `d2bc sample-sweep` take.
FLOW = (("flow-bc", "flow_bc", ()), ("flow-2bc", "flow_2bc", ()))
PRESETS["quick-flow"] = replace(PRESETS["quick-ablation"], variants=FLOW)

# The BEV grey levels of the authors' public code (`envs.driving.bev.PALETTES`, docs/fidelity.md)
# on the ablation's decisive cells: the same seeded demonstration routes and trainings as
# `quick-ablation-core` of the same seed, rendered in the other palette, so that seed by seed
# the two folders differ in the palette alone (d2bc seeds keeps them apart: another setting).
PRESETS["quick-authors-palette"] = replace(PRESETS["quick-ablation-core"], bev_palette="authors")

# The pre-registered study's Q1 and Q2 (docs/results/study.md): the ablation's training of
# the quick preset's methods, alpha fixed 0.3, and the exponential run's EMA twin, each read at
# its last epoch alone. The twin trains with the same data and train.seed as the exponential
# run, and an EMA draws no random numbers, so its raw weights are the exponential run's (the
# study checks their losses epoch by epoch) and its evaluated EMA weights are that training's
# average: the registered pairing "EMA weights against raw weights of the same training".
STUDY = tuple(v for v in ABLATION if v[0] in
              ("mse-bc", "diffusion-bc", "diffusion-2bc", "diffusion-2bc-fixed", "diffusion-2bc-ema"))  # fmt: skip
PRESETS["study"] = replace(PRESETS["quick-ablation"], variants=STUDY, sweep_epochs="last",
                           top_k=1)  # fmt: skip

# Beyond the paper: the study preset's three methods (the exponential Diffusion-2BC) trained
# with recovery demonstrations (`envs.driving.noiser`, setting d2bc: two perturbed episodes
# beside each of the 34 clean ones, labels the clean expert's), evaluated as the study
# evaluates Q1. Seed 10 of it beside the kept Q1 seed 10 (the same routes and trainings
# without recovery data) is the route-free recovery pilot (docs/results/carla-free.md).
PRESETS["study-recovery"] = replace(
    PRESETS["study"], recovery=Recovery("d2bc", 2),
    variants=tuple(v for v in STUDY if v[0] in ("mse-bc", "diffusion-bc", "diffusion-2bc")),
)  # fmt: skip

EXPERIMENT = DrivingExperiment("carla-free", route_conditioned=False, presets=PRESETS)
