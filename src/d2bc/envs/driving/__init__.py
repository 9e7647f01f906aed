"""Bird's-eye-view driving on CARLA's Town01 / Town02 road networks (embedded simulator).

Registered gymnasium ids: d2bc/BEVDriving-{Town01,Town02}-{Route,RouteFree}-v0; keywords
`size` (BEV pixels, the paper's 192 by default) and `palette`, or any `DrivingConfig` field.
"""

from __future__ import annotations

from dataclasses import replace

import gymnasium as gym

from d2bc.envs.driving.bev import BEVConfig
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


def _make(
    env_id: str,
    render_mode: str | None = None,
    size: int | None = None,
    palette: str | None = None,
    **overrides,
) -> DrivingEnv:
    """`gymnasium.make(id, size=64)`: the bird's-eye view at another resolution with the same
    field of view (`BEVConfig.scaled`), as a policy trained at that size sees it; `palette`:
    the BEV grey levels (`bev.PALETTES`)."""
    if size is not None or palette is not None:
        bev = overrides.pop("bev", BEVConfig())
        bev = replace(bev, palette=palette) if palette else bev
        overrides["bev"] = bev.scaled(int(size)) if size else bev
    return DrivingEnv(make_config(env_id, **overrides), render_mode=render_mode)


for _id in ENV_IDS:
    if _id not in gym.registry:
        gym.register(_id, entry_point=_make, kwargs={"env_id": _id}, max_episode_steps=None)

__all__ = ["ENV_IDS", "DrivingConfig", "DrivingEnv", "InfractionConfig", "make_config"]
