"""Routes: dense (about 1 m) polylines through the lane graph.

Sources: the CARLA Leaderboard 1.0 route files (sparse waypoints, connected here by shortest
paths, as the Leaderboard's route interpolation does), shortest routes between two locations,
and a seeded random route generator with length and turn constraints.
"""

from __future__ import annotations

import itertools
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np

from d2bc.envs.driving.assets import resolve_asset
from d2bc.envs.driving.town import Town
from d2bc.errors import D2BCError


@dataclass
class Route:
    """A drivable polyline; `nodes` index the town's lane samples."""

    town: str
    nodes: list[int]
    xy: np.ndarray  # (N, 2)
    yaw: np.ndarray  # (N,)
    name: str = ""

    @property
    def length(self) -> float:
        return float(self.cumulative[-1])

    @cached_property
    def cumulative(self) -> np.ndarray:
        """Arc length at each point (computed once: a route's points never change)."""
        steps = np.hypot(*np.diff(self.xy, axis=0).T) if len(self.xy) > 1 else np.zeros(0)
        return np.concatenate([[0.0], np.cumsum(steps)])


def advance(route: Route, index: int, x: float, y: float, window: int = 50) -> int:
    """The route point a car at (x, y) has reached: the nearest of the `window` points from
    `index` on (progress never goes back; one definition for the environment and the
    Leaderboard agent)."""
    ahead = route.xy[index : index + window]
    return index + int(np.argmin(np.hypot(*(ahead - (x, y)).T)))


def ahead_of(route: Route, index: int, metres: float) -> np.ndarray:
    """(M, 2) the route from point `index` to `metres` further on: what the BEV draws."""
    cum = route.cumulative
    end = int(np.searchsorted(cum, cum[index] + metres))
    return route.xy[index : end + 1]


def route_from_nodes(town: Town, nodes: list[int], name: str = "") -> Route:
    nodes = [n for i, n in enumerate(nodes) if i == 0 or n != nodes[i - 1]]
    xy = town.lanes.xy[nodes]
    keep = np.concatenate([[True], np.hypot(*np.diff(xy, axis=0).T) > 1e-3])
    nodes = [n for n, k in zip(nodes, keep, strict=True) if k]
    return Route(town.name, nodes, town.lanes.xy[nodes], town.lanes.yaw[nodes], name)


def route_through(town: Town, waypoints: list[tuple[float, float, float]], name: str = "") -> Route:
    """Shortest route visiting (x, y, yaw_radians) waypoints in order."""
    if len(waypoints) < 2:
        raise D2BCError(f"route {name!r}: needs at least two waypoints")
    anchors = [town.nearest_node(x, y, yaw) for x, y, yaw in waypoints]
    nodes: list[int] = [anchors[0]]
    for a, b in itertools.pairwise(anchors):
        nodes += town.shortest_path(a, b)[1:]
    return route_from_nodes(town, nodes, name)


LOOP_NEAR_M = 10.0  # a plan point this close to the last kept one ...
LOOP_FACTOR = 2.0  # ... whose lane-graph path is longer than this x the gap + LOOP_SLACK_M
LOOP_SLACK_M = 20.0  # is behind it or on an overlapping lane: a loop, not a route


def route_from_plan(
    town: Town, waypoints: list[tuple[float, float, float]], name: str = ""
) -> Route:
    """A route through a plan of any density: the Leaderboard's global plan (dense, about
    1 m, then downsampled) as well as a route file's sparse waypoints.

    `route_through` anchors each point at its nearest lane sample; Town01 and Town02 hold
    lanes sampled twice at the same place (coincident chains of the lane graph), and an
    anchor on the other chain is reached only around a block, so a plan fed back grew
    2.7-190x too long. Here each point is anchored, among the samples as near as its
    nearest (within 0.5 m) heading its way, at the one the route so far reaches soonest
    along the lane graph. Points inside junctions are skipped (their lanes overlap; the way
    between the lanes before and after is the way through), and so is a point the route
    reaches only by a path longer than LOOP_FACTOR x its distance + LOOP_SLACK_M while it
    lies within LOOP_NEAR_M (behind the last one: a dense plan's rounding, not a route)."""
    import networkx as nx

    if len(waypoints) < 2:
        raise D2BCError(f"route {name!r}: needs at least two waypoints")
    keep = [i for i, (x, y, yaw) in enumerate(waypoints)
            if i in (0, len(waypoints) - 1) or not town.lanes.junction[town.nearest_node(x, y, yaw)]]  # fmt: skip
    points = [waypoints[i] for i in keep]
    sources = _anchors(town, *points[0])  # coincident samples: whichever leads on is the route
    nodes = [sources[0]]
    last_xy = np.asarray(points[0][:2], np.float64)
    for x, y, yaw in points[1:]:
        options = _anchors(town, x, y, yaw)
        gap = float(np.hypot(x - last_xy[0], y - last_xy[1]))
        cutoff = LOOP_FACTOR * gap + LOOP_SLACK_M
        lengths, paths = nx.multi_source_dijkstra(town.graph, set(sources), cutoff=cutoff,
                                                  weight="length")  # fmt: skip
        reached = [c for c in options if c in lengths]
        if not reached and gap < LOOP_NEAR_M:
            continue  # a loop: skip the point
        if not reached:  # a sparse plan whose points are far apart along the lanes
            lengths, paths = nx.multi_source_dijkstra(town.graph, set(sources), weight="length")
            reached = [c for c in options if c in lengths]
            if not reached:
                raise D2BCError(f"{town.name}: route {name!r} has no way from ({last_xy[0]:.1f}, "
                                f"{last_xy[1]:.1f}) to ({x:.1f}, {y:.1f})")  # fmt: skip
        path = paths[min(reached, key=lengths.__getitem__)]
        nodes[-1] = path[0]  # the source it left from: the last point's coincident sample
        nodes += path[1:]
        sources, last_xy = [path[-1]] + [c for c in options if c != path[-1]], np.array([x, y])
    return route_from_nodes(town, nodes, name)


def _anchors(town: Town, x: float, y: float, yaw: float, tolerance_m: float = 0.5) -> list[int]:
    """The lane samples heading within 90 deg of `yaw` as near (x, y) as its nearest one."""
    nearest = town.nearest_node(x, y, yaw)  # refuses a point far from any lane, naming it
    lanes = town.lanes
    best = float(np.hypot(*(lanes.xy[nearest] - (x, y))))
    near = np.flatnonzero(np.hypot(*(lanes.xy - (x, y)).T) <= best + tolerance_m)
    return [int(n) for n in near if np.cos(lanes.yaw[n] - yaw) > 0] or [nearest]


def parse_leaderboard_routes(path: str | Path, town: str | None = None) -> list[dict]:
    """[{id, town, waypoints: [(x, y, yaw_radians)]}] from a Leaderboard 1.0 routes XML file."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise D2BCError(f"{path}: not a readable routes XML file ({exc})") from exc
    routes = []
    for element in root.iter("route"):
        if town is not None and element.get("town") != town:
            continue
        try:
            points = [
                (float(w.get("x")), float(w.get("y")), np.deg2rad(float(w.get("yaw"))))
                for w in element.iter("waypoint")
            ]
        except (TypeError, ValueError) as exc:
            raise D2BCError(f"{path}: route {element.get('id')} has a malformed waypoint") from exc
        routes.append({"id": element.get("id"), "town": element.get("town"), "waypoints": points})
    return routes


# The Leaderboard 1.0 file that holds each town's routes.
ROUTE_FILES = {"Town01": "routes_training", "Town02": "routes_testing"}


def leaderboard_routes(
    town: Town, path: str | Path | None = None, data_dir: str | Path | None = None
) -> list[Route]:
    """The town's Leaderboard routes, from `path` or from the town's file in the data directory."""
    if path is None:
        if town.name not in ROUTE_FILES:
            raise D2BCError(f"{town.name}: no Leaderboard route file is known; pass its path")
        path = resolve_asset(ROUTE_FILES[town.name], data_dir=data_dir)
    return [
        route_through(town, r["waypoints"], name=f"leaderboard-{r['id']}")
        for r in parse_leaderboard_routes(path, town.name)
    ]


def turn_count(town: Town, route: Route, threshold_deg: float = 45.0) -> int:
    """Junction traversals whose heading changes by more than `threshold_deg`."""
    junction = town.lanes.junction[route.nodes]
    turns, i = 0, 0
    while i < len(route.nodes):
        if junction[i]:
            j = i
            while j + 1 < len(route.nodes) and junction[j + 1]:
                j += 1
            before, after = route.yaw[max(i - 1, 0)], route.yaw[min(j + 1, len(route.nodes) - 1)]
            if abs(np.rad2deg(np.angle(np.exp(1j * (after - before))))) > threshold_deg:
                turns += 1
            i = j + 1
        else:
            i += 1
    return turns


def random_route(
    town: Town,
    rng: np.random.Generator,
    min_length: float = 200.0,
    max_length: float = 1000.0,
    min_turns: int = 0,
    max_tries: int = 200,
) -> Route:
    """A seeded random drive: start anywhere, take random successors at every fork, until the
    length is reached; retried until it satisfies the length and turn constraints.
    """
    graph = town.graph
    for attempt in range(max_tries):
        node = int(rng.integers(len(town.lanes.xy)))
        if town.lanes.junction[node]:
            continue
        nodes, length = [node], 0.0
        target = rng.uniform(min_length, max_length)
        while length < target:
            successors = list(graph.successors(node))
            if not successors:
                break
            nxt = successors[int(rng.integers(len(successors)))]
            length += graph.edges[node, nxt]["length"]
            nodes.append(nxt)
            node = nxt
        route = route_from_nodes(town, nodes, name=f"random-{attempt}")
        if route.length >= min_length and turn_count(town, route) >= min_turns:
            return route
    raise D2BCError(
        f"{town.name}: no random route of {min_length:.0f}-{max_length:.0f} m with >= {min_turns} "
        f"turns in {max_tries} tries"
    )
