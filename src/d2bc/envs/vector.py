"""gymnasium environments stepped together, each for exactly one episode.

Unlike gymnasium's auto-resetting vector envs, environment i gets its own reset options and
stops when its episode ends (the evaluation protocols need one episode each); a finished
environment keeps its last frame and info. This is the `d2bc.evaluate.runner.VectorEnv` the
tasks hand to the shared rollout loop.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np


class GymVectorEnv:
    """gymnasium environments as a `VectorEnv`; options[i] is {"seed": s, **reset options}."""

    def __init__(self, envs: Sequence[gym.Env]) -> None:
        self.envs = list(envs)
        self.done = np.zeros(len(self.envs), bool)
        self.frames: list[np.ndarray] = []
        self.infos: list[dict] = [{} for _ in self.envs]

    @property
    def num_envs(self) -> int:
        return len(self.envs)

    def reset(self, options: Sequence[Mapping[str, Any]]) -> np.ndarray:
        self.frames = []
        for i, (env, opts) in enumerate(zip(self.envs, options, strict=True)):
            opts = dict(opts)
            frame, self.infos[i] = env.reset(seed=opts.pop("seed", None), options=opts or None)
            self.frames.append(frame)
        self.done[:] = False
        return np.stack(self.frames)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        rewards = np.zeros(self.num_envs, np.float32)
        for i in np.flatnonzero(~self.done):
            frame, reward, terminated, truncated, self.infos[i] = self.envs[i].step(actions[i])
            self.frames[i], rewards[i] = frame, reward
            self.done[i] = terminated or truncated
        return np.stack(self.frames), rewards, self.done.copy(), list(self.infos)

    def close(self) -> None:
        for env in self.envs:
            env.close()
