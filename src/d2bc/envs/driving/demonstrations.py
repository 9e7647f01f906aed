"""The paper's two CARLA demonstration sets (Sec. 5.3, Fig. 3), and the loop that records them.

Route-conditioned: the PID expert on one Leaderboard Town01 route (`TRAINING_ROUTE`), its first
`ROUTE_STEPS` steps, with the planned route drawn in the BEV.
Route-free: 34 deterministic Town01 routes, each built around one junction manoeuvre and chosen
round-robin over left turns, right turns and straight crossings at as many junctions as
possible, then driven on through further junctions with seeded choices; route channel omitted.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from d2bc.data.store import EpisodeStore, EpisodeWriter, StoreSpec
from d2bc.envs.driving.bev import BEVConfig
from d2bc.envs.driving.env import DrivingConfig, DrivingEnv
from d2bc.envs.driving.env import env_id as driving_env_id
from d2bc.envs.driving.expert import PIDExpert
from d2bc.envs.driving.junctions import MANOEUVRES, Manoeuvre, extend, junction_manoeuvres
from d2bc.envs.driving.noiser import INFRACTION_MARGIN_STEPS, NOISERS, ActionNoiser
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


def training_route(town: Town, data_dir: str | None = None, index: int = TRAINING_ROUTE) -> Route:
    """Leaderboard Town01 route `index` (the paper's presets: route 7; docs/results/routes.md
    lists every route's manoeuvres)."""
    if town.name != "Town01":
        raise D2BCError(f"the route-conditioned training route is in Town01, not {town.name}")
    routes = leaderboard_routes(town, data_dir=data_dir)
    if not 0 <= index < len(routes):
        raise D2BCError(
            f"training_route {index}: expected a Leaderboard Town01 route 0-{len(routes) - 1}"
        )
    return routes[index]


def driving_spec(env_id: str, size: int, executed: bool = False) -> StoreSpec:
    """`executed`: also store the action the car executed (recovery demonstrations: the
    perturbed one; the label `action` stays the clean expert's)."""
    extras = {"speed": (), "pose": (3,)}
    if executed:
        extras["executed"] = (2,)
    return StoreSpec(
        env_id=env_id,
        obs_shape=(size, size, 3),
        action_names=("steer", "throttle"),
        action_low=(-1.0, 0.0),
        action_high=(1.0, 1.0),
        extras=extras,
        control_hz=10.0,
    )


@dataclass(frozen=True)
class Recovery:
    """Perturbed episodes beside each route's clean one (`noiser.py`): `episodes` per route,
    with the named `noise` setting, seeded by the collection seed."""

    noise: str = "d2bc"
    episodes: int = 2

    def __post_init__(self) -> None:
        if self.noise not in NOISERS:
            raise D2BCError(f"recovery noise {self.noise!r}: expected one of {NOISERS}")
        if self.episodes < 1:
            raise D2BCError(f"recovery episodes {self.episodes!r}: expected >= 1 per route")


def episode_plan(routes: Sequence[Route], recovery: Recovery | None) -> list[tuple[Route, int]]:
    """(route, k) per episode: each route's clean episode (k = 0), then its perturbed ones."""
    each = 0 if recovery is None else recovery.episodes
    return [(r, k) for r in routes for k in range(each + 1)]


def episode_name(route: Route, k: int, recovery: Recovery | None) -> str:
    return route.name if k == 0 or recovery is None else f"{route.name}+{recovery.noise}-{k}"


def collect_driving(
    path: str | Path,
    routes: Sequence[Route],
    config: DrivingConfig,
    max_steps: int | None = None,
    metadata: dict | None = None,
    progress: bool = True,
    recovery: Recovery | None = None,
    seed: int = 0,
) -> EpisodeStore:
    """One expert episode per route, and with `recovery` its perturbed ones after it
    (`episode_plan`); resumes after the last committed episode.

    An episode ends when the expert reaches the end of its route, or after `max_steps`. A
    clean one that ends in an infraction is an error naming the route (demonstrations must
    be clean); a perturbed one is kept up to INFRACTION_MARGIN_STEPS before it (the store's
    metadata `recovery_truncated` says which and where). A perturbed episode's noise is
    seeded by (seed, its episode index), so the same seed gives the same store.
    """
    path = Path(path)
    env_id = driving_env_id(config.town, config.route_conditioned, config.bev.palette)
    spec = driving_spec(env_id, config.bev.size, executed=recovery is not None)
    plan = episode_plan(routes, recovery)
    if recovery is not None:
        metadata = {**(metadata or {}), "recovery": {"noise": recovery.noise,
                    "episodes_per_route": recovery.episodes, "seed": seed,
                    "infraction_margin_steps": INFRACTION_MARGIN_STEPS}}  # fmt: skip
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
        if tuple(store.spec.extras) != tuple(spec.extras):
            raise D2BCError(f"{path}: holds {'recovery' if 'executed' in store.spec.extras else 'clean'} "
                            "demonstrations, not the ones asked for; use another --out")  # fmt: skip
        names = [episode_name(r, k, recovery) for r, k in plan]
        had = store.metadata.get("routes", [])
        if names[: len(had)] != had[: len(names)]:
            raise D2BCError(
                f"{path}: holds episodes of routes {had[:3]}..., not {names[:3]}...; use another "
                "--out (or delete the store to collect it again)"
            )
        if len(names) > len(had):
            store.update_metadata({"routes": names})
    else:
        names = [episode_name(r, k, recovery) for r, k in plan]
        meta = {"expert": "PIDExpert", "routes": names, **(metadata or {})}
        store = EpisodeStore.create(path, spec, meta)
    env = DrivingEnv(config)
    todo = list(enumerate(plan))[store.num_episodes :]
    for i, (route, k) in tqdm(todo, desc="expert episodes", disable=not progress, unit="episode"):
        noiser = ActionNoiser(recovery.noise, [seed, i]) if recovery and k else None
        obs, _ = env.reset(options={"route": route})
        expert, writer = PIDExpert(route.xy), EpisodeWriter(store)
        while not expert.finished and (max_steps is None or len(writer) < max_steps):
            action = expert.act(env.state)  # the label: the clean expert at this state
            st = env.state
            executed = action if noiser is None else noiser(action, st.speed)
            extras = {} if recovery is None else {"executed": executed}
            writer.add(obs, action, speed=st.speed, pose=[st.x, st.y, st.yaw], **extras)
            obs, _, terminated, truncated, info = env.step(executed)
            if info["infraction"] is not None:
                if noiser is None:
                    writer.discard()
                    raise D2BCError(
                        f"route {i} ({route.name}): the expert ended in {info['infraction']} at "
                        f"step {info['steps']}; episodes before it are kept in {path}"
                    )
                writer.keep_first(len(writer) - INFRACTION_MARGIN_STEPS)
                cut = dict(store.metadata.get("recovery_truncated", {}))
                cut[str(i)] = {"infraction": info["infraction"], "step": info["steps"]}
                store.update_metadata({"recovery_truncated": cut})
                break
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


def lane_offsets(store: EpisodeStore, data_dir: str | None) -> dict[str, np.ndarray]:
    """Per step of a driving store, how far off its lane the car was: the signed lateral
    offset from the nearest lane centre heading its way (m, + to the right) and the heading
    error against that lane (deg), split into clean and perturbed episodes (recovery
    demonstrations: do they hold the states off the expert's line they are for?)."""
    from d2bc.envs.driving.env import load_town

    town, _ = load_town(store_town(store), data_dir)
    pose = store.read("pose").astype(np.float64)
    lanes = town.lanes
    nodes = np.array([town.nearest_node(x, y, yaw, radius=6.0) for x, y, yaw in pose])
    d = pose[:, :2] - lanes.xy[nodes]
    lane_yaw = lanes.yaw[nodes]
    lateral = -np.sin(lane_yaw) * d[:, 0] + np.cos(lane_yaw) * d[:, 1]
    heading = np.degrees(np.angle(np.exp(1j * (pose[:, 2] - lane_yaw))))
    names = store.metadata.get("routes", [])
    ends = store.episode_ends
    perturbed = np.zeros(len(pose), bool)
    for i, (lo, hi) in enumerate(zip([0, *ends[:-1]], ends, strict=True)):
        perturbed[lo:hi] = "+" in (names[i] if i < len(names) else "")
    inside = lanes.junction[nodes]  # lane centres overlap in junctions: read outside them
    out = {}
    for kind, mask in (("clean", ~perturbed & ~inside), ("perturbed", perturbed & ~inside)):
        out[f"{kind}_lateral_m"], out[f"{kind}_heading_deg"] = lateral[mask], heading[mask]
    return out


def offset_rows(offsets: dict[str, np.ndarray]) -> list[dict]:
    """`lane_offsets` summarised: per kind of episode, the steps outside junctions and the
    50th / 90th / 99th percentile and maximum of |lateral offset| and |heading error|."""
    rows = []
    for kind in ("clean", "perturbed"):
        lateral, heading = offsets[f"{kind}_lateral_m"], offsets[f"{kind}_heading_deg"]
        if not len(lateral):
            continue
        row: dict = {"episodes": kind, "steps": len(lateral)}
        for name, values in (("lateral_m", np.abs(lateral)), ("heading_deg", np.abs(heading))):
            for q in (50, 90, 99):
                row[f"{name}_p{q}"] = round(float(np.percentile(values, q)), 3)
            row[f"{name}_max"] = round(float(values.max()), 3)
        rows.append(row)
    return rows


def route_survey(town: Town, routes: Sequence[Route], steps: int = ROUTE_STEPS,
                 data_dir: str | None = None) -> list[dict]:  # fmt: skip
    """Per route, what its first `steps` expert steps (a route-conditioned store's clean
    episode) ask of a driver: metres driven, junction turns, crossings and curves
    (`manoeuvres.route_manoeuvres`) and the share of steps whose label steers harder than
    0.2; then the same counts over the whole route."""
    from d2bc.envs.driving.manoeuvres import route_manoeuvres

    config = demonstration_config(town.name, 64, True, data_dir)
    env, rows = DrivingEnv(config), []
    for route in routes:
        env.reset(options={"route": route})
        expert, steer = PIDExpert(route.xy), []
        while not expert.finished and len(steer) < steps:
            action = expert.act(env.state)
            steer.append(float(action[0]))
            *_, terminated, truncated, info = env.step(action)
            if terminated or truncated:
                break
        driven = float(info["route_completion"]) * route.length
        first = route_manoeuvres(town, route, driven)
        whole = route_manoeuvres(town, route)
        rows.append({"route": route.name, "length_m": round(route.length), "steps": len(steer),
                     "driven_m": round(driven), **first,
                     "steer_over_0.2": round(float(np.mean(np.abs(steer) > 0.2)), 3),
                     **{f"whole {k}": v for k, v in whole.items()}})  # fmt: skip
    return rows
