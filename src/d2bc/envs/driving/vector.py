"""N vehicles stepped together so that a policy acts for all of them in one batched call.

A `d2bc.evaluate.runner.VectorEnv`: unlike gymnasium's auto-resetting vector envs, each
vehicle gets its own route or start and stops when its episode ends (the evaluation protocols
need exactly one episode each).
"""

from __future__ import annotations

import numpy as np

from d2bc.envs.driving.env import DrivingConfig, DrivingEnv


class DrivingVectorEnv:
    def __init__(self, num_envs: int, config: DrivingConfig = DrivingConfig()) -> None:
        self.envs = [DrivingEnv(config) for _ in range(num_envs)]
        self.done = np.zeros(num_envs, bool)
        self.infos: list[dict] = [{} for _ in range(num_envs)]

    @property
    def num_envs(self) -> int:
        return len(self.envs)

    def reset(self, options: list[dict | None], seed: int | None = None) -> np.ndarray:
        """One options dict per vehicle ({"route": ...} or {"start": ...}); (N, H, W, 3)."""
        observations = []
        for i, (env, opts) in enumerate(zip(self.envs, options, strict=True)):
            obs, self.infos[i] = env.reset(seed=None if seed is None else seed + i, options=opts)
            observations.append(obs)
        self.done[:] = False
        return np.stack(observations)

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """Step the vehicles still running: (frames, rewards, done, infos); finished ones keep
        their last frame and info and earn no reward."""
        observations = []
        rewards = np.zeros(self.num_envs, np.float32)
        for i, env in enumerate(self.envs):
            if not self.done[i]:
                obs, rewards[i], terminated, truncated, self.infos[i] = env.step(actions[i])
                self.done[i] = terminated or truncated
                observations.append(obs)
            else:
                observations.append(env.render())
        return np.stack(observations), rewards, self.done.copy(), list(self.infos)
