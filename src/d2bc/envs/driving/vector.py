"""N vehicles stepped together so that a policy acts for all of them in one batched call.

Unlike gymnasium's auto-resetting vector envs, each vehicle here gets its own route or start
and stops when its episode ends (the evaluation protocols need exactly one episode each).
"""

from __future__ import annotations

from collections.abc import Callable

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

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, list[dict]]:
        """Step the vehicles still running; finished ones keep their last frame and info."""
        observations = []
        for i, env in enumerate(self.envs):
            if not self.done[i]:
                obs, _, terminated, truncated, self.infos[i] = env.step(actions[i])
                self.done[i] = terminated or truncated
                observations.append(obs)
            else:
                observations.append(env.render())
        return np.stack(observations), self.done.copy(), list(self.infos)

    def run(
        self, policy_fn: Callable[[np.ndarray, np.ndarray], np.ndarray], options: list[dict | None]
    ) -> list[dict]:
        """Roll every vehicle to the end of its episode; `policy_fn(obs, running)` -> (N, 2)."""
        obs = self.reset(options)
        while not self.done.all():
            obs, _, _ = self.step(policy_fn(obs, ~self.done))
        return list(self.infos)
