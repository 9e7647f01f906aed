"""The paper's two CARLA demonstration sets (Sec. 5.3, Fig. 3), and the loop that records them.

Route-conditioned: the PID expert on one Leaderboard Town01 route (`TRAINING_ROUTE`), its first
`ROUTE_STEPS` steps, with the planned route drawn in the BEV.
Route-free: 34 deterministic Town01 routes, each built around one junction manoeuvre and chosen
round-robin over left turns, right turns and straight crossings at as many junctions as
possible, then driven on through further junctions with seeded choices; route channel omitted.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from d2bc.data.store import EpisodeStore, EpisodeWriter, StoreSpec
from d2bc.envs.driving.bev import BEVConfig
from d2bc.envs.driving.env import DrivingConfig, DrivingEnv
from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.routes import Route, leaderboard_routes, route_from_nodes
from d2bc.envs.driving.town import Town
from d2bc.errors import D2BCError
from d2bc.progress import tqdm

TRAINING_ROUTE = 7  # Leaderboard 1.0 Town01 route 7: 1,161 m, five turns
ROUTE_STEPS = 1900  # the paper's "about 1,900 pairs"
ROUTE_FREE_COUNT = 34
MANOEUVRES = ("left", "right", "straight")


@dataclass(frozen=True)
class Manoeuvre:
    """One way through a junction: from the last lane sample before it to the first after."""

    entry: int
    exit: int
    nodes: tuple[int, ...]
    kind: str  # left | right | straight
    junction: int  # CARLA junction id


def junction_manoeuvres(town: Town, straight_deg: float = 30.0) -> list[Manoeuvre]:
    """Every entry -> exit path through every junction, classified by its heading change.

    CARLA's yaw grows clockwise seen from above (y points south), so a positive change is a
    right turn.
    """
    import carla

    lanes, graph = town.lanes, town.graph
    found: list[Manoeuvre] = []
    seen: set[tuple[int, int]] = set()
    for entry in range(len(lanes.xy)):
        if lanes.junction[entry]:
            continue
        # Depth-first through the junction's lane samples (its lanes may fork and rejoin).
        stack = [[entry, s] for s in sorted(graph.successors(entry)) if lanes.junction[s]]
        while stack:
            path = stack.pop()
            node = path[-1]
            if not lanes.junction[node]:
                change = math.degrees(math.remainder(lanes.yaw[node] - lanes.yaw[entry], math.tau))
                kind = (
                    "straight" if abs(change) < straight_deg else "right" if change > 0 else "left"
                )
                if (entry, node) not in seen:  # one path per entry -> exit pair
                    seen.add((entry, node))
                    x, y = lanes.xy[path[len(path) // 2]]
                    wp = town.map.get_waypoint(carla.Location(float(x), float(y), 0.0))
                    found.append(Manoeuvre(entry, node, tuple(path), kind, int(wp.junction_id)))
                continue
            if len(path) < 200:
                stack += [[*path, s] for s in sorted(graph.successors(node)) if s not in path]
    return found


def _extend(town: Town, nodes: list[int], metres: float, rng: np.random.Generator, forward: bool):
    """Grow a node list forward (successors) or backward (predecessors) by about `metres`."""
    graph, xy = town.graph, town.lanes.xy
    length, node = 0.0, nodes[-1] if forward else nodes[0]
    while length < metres:
        options = sorted(graph.successors(node) if forward else graph.predecessors(node))
        if not options:
            break
        nxt = options[int(rng.integers(len(options)))]
        length += float(np.hypot(*(xy[nxt] - xy[node])))
        if forward:
            nodes.append(nxt)
        else:
            nodes.insert(0, nxt)
        node = nxt
    return nodes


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
        nodes = _extend(town, list(m.nodes), before_m, rng, forward=False)
        nodes = _extend(town, nodes, after_m, rng, forward=True)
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
    variant = "Route" if config.route_conditioned else "RouteFree"
    env_id = f"d2bc/BEVDriving-{config.town}-{variant}-v0"
    spec = driving_spec(env_id, config.bev.size)
    if path.exists():
        store = EpisodeStore.open(path, mode="a")
        if store.spec.env_id != env_id or tuple(store.spec.obs_shape) != spec.obs_shape:
            raise D2BCError(
                f"{path}: holds {store.spec.env_id} frames of shape {store.spec.obs_shape}, "
                f"expected {env_id} at {spec.obs_shape}; use another --out"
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


def demonstration_config(town: str, size: int, route_conditioned: bool, data_dir: str | None):
    """The environment the expert is recorded in: the run's resolution, no horizon cut."""
    config = DrivingConfig(
        town=town, bev=BEVConfig().scaled(size), horizon=100_000, data_dir=data_dir
    )
    return config if route_conditioned else config.for_route_free()
