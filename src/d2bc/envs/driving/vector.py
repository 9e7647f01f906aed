"""N vehicles stepped together so that a policy acts for all of them in one batched call.

Each vehicle gets its own route or start ({"route": ...} or {"start": ...}) and stops when its
episode ends; see `d2bc.envs.vector.GymVectorEnv`.
"""

from __future__ import annotations

from d2bc.envs.driving.env import DrivingConfig, DrivingEnv
from d2bc.envs.vector import GymVectorEnv


class DrivingVectorEnv(GymVectorEnv):
    def __init__(self, num_envs: int, config: DrivingConfig = DrivingConfig()) -> None:
        super().__init__([DrivingEnv(config) for _ in range(num_envs)])
