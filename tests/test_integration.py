"""collect -> train -> drive across the packages: expert BEV episodes in, a driving policy out."""

from __future__ import annotations

import json

import numpy as np
import pytest

from d2bc.cli import main
from d2bc.config import DataConfig, RunConfig, TrainConfig
from d2bc.data.store import EpisodeStore, EpisodeWriter, StoreSpec
from d2bc.envs.driving import DrivingConfig, DrivingEnv
from d2bc.envs.driving.bev import BEVConfig
from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.routes import random_route
from d2bc.policies import DiffusionConfig, PolicyConfig
from d2bc.train import train
from test_driving import DATA


@pytest.fixture(scope="module")
def driving_store(tmp_path_factory):
    path = tmp_path_factory.mktemp("drive") / "expert.zarr"
    env = DrivingEnv(DrivingConfig(data_dir=DATA, bev=BEVConfig().scaled(48), horizon=25))
    spec = StoreSpec(
        env_id="d2bc/BEVDriving-Town01-Route-v0",
        obs_shape=(48, 48, 3),
        action_names=("steer", "throttle"),
        action_low=(-1.0, 0.0),
        action_high=(1.0, 1.0),
        extras={"speed": (), "pose": (3,)},
        control_hz=10.0,
    )
    store = EpisodeStore.create(path, spec, {"expert": "PIDExpert", "seed": 0})
    for seed in range(2):
        route = random_route(env.town, np.random.default_rng(seed), 60, 80)
        obs, _ = env.reset(options={"route": route})
        expert, writer = PIDExpert(route.xy), EpisodeWriter(store)
        done = False
        while not done:
            action = expert.act(env.state)
            st = env.state
            writer.add(obs, action, speed=st.speed, pose=[st.x, st.y, st.yaw])
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
        writer.commit()
    return path


def test_collect_train_drive(driving_store, tmp_path):
    store = EpisodeStore.open(driving_store)
    assert store.num_episodes == 2 and store.num_steps == 50
    assert 0 < store.read("action")[:, 1].max() <= 1.0
    config = RunConfig(
        policy=PolicyConfig(
            kind="diffusion_2bc",
            obs_shape=(4, 48, 48),
            encoder_channels=(8, 16),
            encoder_pool=2,
            num_heads=2,
            diffusion=DiffusionConfig(num_steps=5),
        ),
        data=DataConfig(store=str(driving_store), frame_stack=4, grayscale=True),
        train=TrainConfig(epochs=1, batch_size=16, device="cpu"),
    )
    final = train(config, tmp_path / "run", progress=False)
    saved = json.loads((final / "config.json").read_text())["observation"]
    assert saved["frame_stack"] == 4 and saved["env_id"].startswith("d2bc/BEVDriving")
    code = main(["drive", "--policy", str(final), "--max-steps", "15", "--data-dir", DATA,
                 "--out", str(tmp_path / "drive"), "--no-progress"])  # fmt: skip
    assert code == 0
    summary = json.loads((tmp_path / "drive" / "summary.json").read_text())
    assert 1 <= summary["steps"] <= 15
    assert summary["inference_precision"] in ("fp32", "bf16")  # the saved "auto", resolved
    code = main(["drive", "--policy", str(final), "--max-steps", "15", "--data-dir", DATA,
                 "--out", str(tmp_path / "drive-fp32"), "--inference-precision", "fp32",
                 "--no-progress"])  # fmt: skip
    assert code == 0
    fp32 = json.loads((tmp_path / "drive-fp32" / "summary.json").read_text())
    assert fp32["inference_precision"] == "fp32"
