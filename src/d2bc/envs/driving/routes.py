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
