"""Shared fixtures: tiny stores and tiny policies, fast on a 2-core CPU."""

from __future__ import annotations

import functools
import os
from pathlib import Path

import numpy as np
import pytest
import torch

from d2bc.data.store import EpisodeStore, StoreSpec
from d2bc.envs.driving.assets import ASSETS, resolve_asset
from d2bc.errors import D2BCError
from d2bc.policies import DiffusionConfig, PolicyConfig

# `make test` runs two pytest workers (pytest-xdist) on the 2 cores: one thread each.
torch.set_num_threads(1 if os.environ.get("PYTEST_XDIST_WORKER") else 2)


def tiny_policy_config(kind: str, channels: int = 2, size: int = 16, **diffusion) -> PolicyConfig:
    """A small policy that exercises every layer type of the paper's architecture."""
    return PolicyConfig(
        kind=kind,
        obs_shape=(channels, size, size),
        action_dim=1,
        action_low=(-1.0,),
        action_high=(1.0,),
        action_names=("steer",),
        encoder_channels=(8, 16),
        encoder_pool=2,
        mse_hidden=(64, 32),
        embed_dim=32,
        token_dim=16,
        num_blocks=2,
        num_heads=4,
        ff_dim=32,
        aux_hidden=(64, 32),
        diffusion=DiffusionConfig(num_steps=diffusion.pop("num_steps", 10), **diffusion),
    )


def make_store(
    path, episode_lengths=(5, 3, 4), frame_shape=(16, 16), seed: int = 0, action_dim: int = 1
) -> EpisodeStore:
    """A store whose frame at global step s is filled with the value s (easy to trace)."""
    spec = StoreSpec(
        env_id="test-v0",
        obs_shape=frame_shape,
        action_names=tuple(f"a{i}" for i in range(action_dim)),
        action_low=(-1.0,) * action_dim,
        action_high=(1.0,) * action_dim,
        extras={"speed": ()},
        control_hz=10.0,
    )
    store = EpisodeStore.create(path, spec, {"seed": seed})
    rng = np.random.default_rng(seed)
    step = 0
    for length in episode_lengths:
        obs = np.stack([np.full(frame_shape, (step + i) % 256, np.uint8) for i in range(length)])
        action = rng.uniform(-1, 1, (length, action_dim)).astype(np.float32)
        store.append_episodes([length], obs, action, {"speed": np.arange(length, dtype=np.float32)})
        step += length
    return store


@pytest.fixture
def store(tmp_path):
    return make_store(tmp_path / "store.zarr")


@functools.cache
def find_driving_data() -> tuple[Path | None, str]:
    """The folder holding the CARLA maps and Leaderboard routes, found exactly as the commands
    find them ($D2BC_DATA_DIR, then the user cache, filled by a sha256-checked download), or
    None and the reason. D2BC_TEST_DOWNLOAD=0 forbids the download."""
    download = os.environ.get("D2BC_TEST_DOWNLOAD", "1") != "0"
    try:
        paths = {name: resolve_asset(name, download=download) for name in ASSETS}
    except D2BCError as exc:
        return None, (
            f"driving tests skipped: {exc}. Set D2BC_DATA_DIR to a folder with maps/ and "
            "routes/ (the README says where to get them)."
        )
    return paths["Town01"].parents[1], ""


def driving_data_or_skip() -> str:
    """For modules that need the maps: their folder, or skip the whole module saying why."""
    folder, reason = find_driving_data()
    if folder is None:
        pytest.skip(reason, allow_module_level=True)
    return str(folder)
