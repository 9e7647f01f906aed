"""Run configurations for demonstrations brought from elsewhere (`d2bc import`): the paper's
architecture sized from the store when the run starts, beside the paper's own presets.

    d2bc train STORE --preset imported/quick --policy diffusion_2bc --out RUN
    d2bc train STORE --preset imported/paper --policy diffusion_2bc --out RUN

The store decides the input (its frames: size, colour channels; `data.frame_stack` frames per
input, 1 by default: imported frames are taken as the whole observation) and the action space
(its names and bounds); `policy.encoder_pool = 0` sizes the encoder's last pool from the frames
(a 6 x 6 feature map, as the paper's 192 px CARLA input; `train.trainer.resolve_config`).
`paper`: the paper's CARLA run (Table S3: full-width encoder, 8 heads, 50 diffusion steps, lr
1e-4, batch 32, the exponential alpha schedule) over 100 epochs; `quick`: the CPU-sized
deviations of the quick presets (half-width encoder, 4 heads, 20 diffusion steps with 16
Diffusion-X steps, lr 1e-3, batch 64) over 20 epochs. Change anything with `--set`.
"""

from __future__ import annotations

from d2bc.config import DataConfig, RunConfig, TrainConfig
from d2bc.policies import AlphaSchedule, DiffusionConfig, PolicyConfig


def imported_run(epochs: int) -> RunConfig:
    data = DataConfig(frame_stack=1, grayscale=False, stack_start="first")
    return RunConfig(
        policy=PolicyConfig(
            obs_shape=data.input_shape(96, 96),  # replaced by the store's when the run starts
            encoder_pool=0,
            diffusion=DiffusionConfig(num_steps=50),
        ),
        data=data,
        train=TrainConfig(
            epochs=epochs, batch_size=32, lr=1e-4, alpha=AlphaSchedule("exponential"),
            checkpoint_every=max(1, epochs // 5), precision="auto",
        ),
    )  # fmt: skip


def imported_quick_run() -> RunConfig:
    config = imported_run(20)
    config.policy.encoder_channels = (32, 64)
    config.policy.num_heads = 4
    config.policy.diffusion = DiffusionConfig(num_steps=20, extra_steps=16)
    config.train.batch_size = 64
    config.train.lr = 1e-3
    return config


RUNS = {"imported/paper": lambda: imported_run(100), "imported/quick": imported_quick_run}
