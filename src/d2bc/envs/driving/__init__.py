"""Bird's-eye-view driving on CARLA's Town01 / Town02 road networks (embedded simulator).

Registered gymnasium ids: d2bc/BEVDriving-{Town01,Town02}-{Route,RouteFree}-v0.
"""

from __future__ import annotations

import gymnasium as gym

from d2bc.envs.driving.env import DrivingConfig, DrivingEnv, InfractionConfig

ENV_IDS = {
    f"d2bc/BEVDriving-{town}-{variant}-v0": (town, variant == "Route")
    for town in ("Town01", "Town02")
    for variant in ("Route", "RouteFree")
}


def make_config(env_id: str, **overrides) -> DrivingConfig:
    town, route_conditioned = ENV_IDS[env_id]
    config = DrivingConfig(town=town, **overrides)
    return config if route_conditioned else config.for_route_free()


def _make(env_id: str, render_mode: str | None = None, **overrides) -> DrivingEnv:
    return DrivingEnv(make_config(env_id, **overrides), render_mode=render_mode)


for _id in ENV_IDS:
    if _id not in gym.registry:
        gym.register(_id, entry_point=_make, kwargs={"env_id": _id}, max_episode_steps=None)

__all__ = ["ENV_IDS", "DrivingConfig", "DrivingEnv", "InfractionConfig", "make_config"]
