"""The paper's two CARLA demonstration sets (Sec. 5.3, Fig. 3), and the loop that records them.

Route-conditioned: the PID expert on one Leaderboard Town01 route (`TRAINING_ROUTE`), its first
`ROUTE_STEPS` steps, with the planned route drawn in the BEV.
Route-free: 34 deterministic Town01 routes, each built around one junction manoeuvre and chosen
round-robin over left turns, right turns and straight crossings at as many junctions as
possible, then driven on through further junctions with seeded choices; route channel omitted.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from d2bc.data.store import EpisodeStore, EpisodeWriter, StoreSpec
from d2bc.envs.driving.bev import BEVConfig
from d2bc.envs.driving.env import DrivingConfig, DrivingEnv
from d2bc.envs.driving.env import env_id as driving_env_id
from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.junctions import MANOEUVRES, Manoeuvre, extend, junction_manoeuvres
from d2bc.envs.driving.routes import Route, leaderboard_routes, route_from_nodes
from d2bc.envs.driving.town import Town
from d2bc.errors import D2BCError
from d2bc.progress import tqdm

TRAINING_ROUTE = 7  # Leaderboard 1.0 Town01 route 7: 1,161 m, five turns
ROUTE_STEPS = 1900  # the paper's "about 1,900 pairs"
ROUTE_FREE_COUNT = 34
# Recorded in each store's metadata: 2 = no route starts inside a junction (1: the backward
# extension could stop inside one, so 13-15 of the 34 route-free demonstrations started there).
DESIGN = 2


def route_free_routes(
    town: Town,
    seed: int = 0,
    count: int = ROUTE_FREE_COUNT,
    before_m: float = 50.0,
    after_m: float = 170.0,
) -> list[Route]:
    """`count` routes, each `before_m` of approach, one chosen manoeuvre, then `after_m` onward."""
    rng = np.random.default_rng(seed)
    by_kind = {kind: [] for kind in MANOEUVRES}
    for m in junction_manoeuvres(town):
        by_kind[m.kind].append(m)
    for kind, items in by_kind.items():
        if not items:
            raise D2BCError(f"{town.name}: no {kind} manoeuvre found in any junction")
        rng.shuffle(items)
    # Round-robin over kinds; within a kind, junctions not yet used come first.
    used: dict[str, set[int]] = {kind: set() for kind in MANOEUVRES}
    chosen: list[Manoeuvre] = []
    while len(chosen) < count:
        kind = MANOEUVRES[len(chosen) % len(MANOEUVRES)]
        pool = [m for m in by_kind[kind] if m not in chosen]
        if not pool:
            raise D2BCError(
                f"{town.name}: only {len(chosen)} distinct manoeuvres for {count} routes"
            )
        fresh = [m for m in pool if m.junction not in used[kind]]
        pick = (fresh or pool)[0]
        used[kind].add(pick.junction)
        chosen.append(pick)
    routes = []
    for i, m in enumerate(chosen):
        nodes = extend(town, list(m.nodes), before_m, rng, forward=False)
        nodes = extend(town, nodes, after_m, rng, forward=True)
        routes.append(route_from_nodes(town, nodes, name=f"free-{i:02d}-{m.kind}-j{m.junction}"))
    return routes


def training_route(town: Town, data_dir: str | None = None) -> Route:
    if town.name != "Town01":
        raise D2BCError(f"the route-conditioned training route is in Town01, not {town.name}")
    return leaderboard_routes(town, data_dir=data_dir)[TRAINING_ROUTE]


def driving_spec(env_id: str, size: int) -> StoreSpec:
    return StoreSpec(
        env_id=env_id,
        obs_shape=(size, size, 3),
        action_names=("steer", "throttle"),
        action_low=(-1.0, 0.0),
        action_high=(1.0, 1.0),
        extras={"speed": (), "pose": (3,)},
        control_hz=10.0,
    )


def collect_driving(
    path: str | Path,
    routes: Sequence[Route],
    config: DrivingConfig,
    max_steps: int | None = None,
    metadata: dict | None = None,
    progress: bool = True,
) -> EpisodeStore:
    """One expert episode per route (episode i = routes[i]); resumes after the last committed one.

    An episode ends when the expert reaches the end of its route, or after `max_steps`; one
    that ends in an infraction is an error naming the route (demonstrations must be clean).
    """
    path = Path(path)
    env_id = driving_env_id(config.town, config.route_conditioned, config.bev.palette)
    spec = driving_spec(env_id, config.bev.size)
    if path.exists():
        store = EpisodeStore.open(path, mode="a")
        if store.spec.env_id != env_id or tuple(store.spec.obs_shape) != spec.obs_shape:
            raise D2BCError(
                f"{path}: holds {store.spec.env_id} frames of shape {store.spec.obs_shape}, "
                f"expected {env_id} at {spec.obs_shape}; use another --out"
            )
        design = (metadata or {}).get("design")
        if design is not None and store.metadata.get("design", 1) != design:
            raise D2BCError(
                f"{path}: holds demonstrations of design {store.metadata.get('design', 1)}, not "
                f"{design} (routes may start inside a junction); use another --out (or delete "
                "the store to collect it again)"
            )
        store.require_metadata(metadata or {})
        names, had = [r.name for r in routes], store.metadata.get("routes", [])
        if names[: len(had)] != had[: len(names)]:
            raise D2BCError(
                f"{path}: holds episodes of routes {had[:3]}..., not {names[:3]}...; use another "
                "--out (or delete the store to collect it again)"
            )
        if len(names) > len(had):
            store.update_metadata({"routes": names})
    else:
        meta = {"expert": "PIDExpert", "routes": [r.name for r in routes], **(metadata or {})}
        store = EpisodeStore.create(path, spec, meta)
    env = DrivingEnv(config)
    todo = list(enumerate(routes))[store.num_episodes :]
    for i, route in tqdm(todo, desc="expert episodes", disable=not progress, unit="route"):
        obs, _ = env.reset(options={"route": route})
        expert, writer = PIDExpert(route.xy), EpisodeWriter(store)
        while not expert.finished and (max_steps is None or len(writer) < max_steps):
            action = expert.act(env.state)
            st = env.state
            writer.add(obs, action, speed=st.speed, pose=[st.x, st.y, st.yaw])
            obs, _, terminated, truncated, info = env.step(action)
            if info["infraction"] is not None:
                writer.discard()
                raise D2BCError(
                    f"route {i} ({route.name}): the expert ended in {info['infraction']} at step "
                    f"{info['steps']}; episodes before it are kept in {path}"
                )
            if terminated or truncated:
                break
        writer.commit()
    return store


def store_town(store: EpisodeStore) -> str:
    """The town a driving store was recorded in, from its environment id."""
    env_id = store.spec.env_id
    for town in ("Town01", "Town02"):
        if f"-{town}-" in env_id:
            return town
    raise D2BCError(f"{store.path}: {env_id!r} is not a d2bc driving store")


def store_coverage(store: EpisodeStore, data_dir: str | None) -> tuple[list[dict], dict]:
    """Per junction approach, how many of the store's demonstrations took each exit, and the
    summary (`junctions.coverage_summary`)."""
    from d2bc.envs.driving.env import load_town
    from d2bc.envs.driving.junctions import (
        coverage_summary,
        junction_coverage,
        starts_in_junction,
    )

    town, _ = load_town(store_town(store), data_dir)
    ends = store.episode_ends
    paths = np.split(store.read("pose"), ends[:-1]) if len(ends) else []
    rows = junction_coverage(town, paths)
    return rows, coverage_summary(rows, starts_in_junction(town, paths))


def demonstration_config(
    town: str, size: int, route_conditioned: bool, data_dir: str | None, palette: str = "paper"
):
    """The environment the expert is recorded in: the run's resolution, no horizon cut."""
    bev = BEVConfig(palette=palette).scaled(size)
    config = DrivingConfig(town=town, bev=bev, horizon=100_000, data_dir=data_dir)
    return config if route_conditioned else config.for_route_free()
