"""A CARLA town from its OpenDRIVE file, with a lane-level routing graph.

`carla.Map` (from the `carla` wheel, no server needed) provides waypoints, topology, lane
types and junctions. On top of it, every driving lane is sampled densely (about 1 m); each
sample is a node of a directed networkx graph whose edges follow the lanes and their
successors through junctions. Routes are shortest paths in that graph.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import networkx as nx
import numpy as np
from scipy.spatial import cKDTree

from d2bc.envs.driving.assets import resolve_asset
from d2bc.errors import D2BCError

TOWNS = ("Town01", "Town02")


def _carla():
    try:
        import carla
    except ImportError as exc:  # pragma: no cover - carla is a dependency
        raise D2BCError(
            "the driving simulator needs the `carla` wheel (Python 3.10-3.12): pip install carla==0.9.16"
        ) from exc
    return carla


ROADSIDE_TYPES = ("shoulder", "sidewalk", "border")


def roadside(xodr: str) -> tuple[float, float, bool]:
    """(narrowest shoulder + sidewalk + border width beside the outermost driving lane of any
    road outside junctions; narrowest width from that lane to the first sidewalk, i.e. to the
    kerb; both metres; whether the map has Parking lanes), read from OpenDRIVE.

    Beyond the first width lies what the `roadside` collision proxy treats as an obstacle
    (kerbside buildings, walls, fences); the second is where the `kerb` proxy ends an episode
    (the raised sidewalk, which CARLA registers as a `static.sidewalk` collision). Widths are
    the lanes' constant `a` coefficients at each lane section (Town01/02: shoulder 0.3 m,
    sidewalk 4.0 m everywhere).
    """
    root = ET.fromstring(xodr)
    widths, kerbs, parking = [], [], False
    for road in root.iter("road"):
        for section in road.iter("laneSection"):
            for side in ("left", "right"):
                lanes = section.find(side)
                if lanes is None:
                    continue
                types = [lane.get("type") for lane in lanes.iter("lane")]
                parking = parking or "parking" in types
                if road.get("junction", "-1") != "-1" or "driving" not in types:
                    continue
                width, kerb = 0.0, None
                outward = sorted(lanes.iter("lane"), key=lambda lane: abs(int(lane.get("id"))))
                for lane in outward:
                    w = lane.find("width")
                    if lane.get("type") == "sidewalk" and kerb is None:
                        kerb = width
                    if lane.get("type") in ROADSIDE_TYPES and w is not None:
                        width += float(w.get("a", 0.0))
                widths.append(width)
                kerbs.append(width if kerb is None else kerb)
    return (min(widths) if widths else 0.0), (min(kerbs) if kerbs else 0.0), parking


@dataclass
class LaneSamples:
    """Dense samples of every driving lane: position, heading, lane identity, junction flag."""

    xy: np.ndarray  # (N, 2) metres, CARLA frame (x east, y south; yaw clockwise from x)
    yaw: np.ndarray  # (N,) radians
    width: np.ndarray  # (N,) lane width, metres
    road_lane: np.ndarray  # (N, 2) int: road_id, lane_id
    junction: np.ndarray  # (N,) bool
    broken_left: np.ndarray  # (N,) bool: the lane's left marking is broken (a centre line)


class Town:
    """One CARLA map: the carla.Map, its dense lane samples and the routing graph."""

    def __init__(
        self,
        name: str,
        xodr: str | Path | None = None,
        data_dir: str | Path | None = None,
        resolution: float = 1.0,
    ) -> None:
        if xodr is None and name not in TOWNS:
            raise D2BCError(f"town {name!r} is unknown: expected one of {TOWNS} (or pass xodr)")
        carla = _carla()
        self.name = name
        # Known towns are checked against their sha256; another map is taken as given.
        known = name in TOWNS
        self.path = resolve_asset(name, xodr, data_dir) if known else Path(xodr)
        xodr_text = self.path.read_text()
        self.map = carla.Map(name, xodr_text)
        self.roadside_width, self.kerb_width, self.has_parking = roadside(xodr_text)
        self.resolution = resolution
        self.lanes, self.graph = self._build_graph(resolution)
        self._tree = cKDTree(self.lanes.xy)

    # ------------------------------------------------------------------ graph
    def _build_graph(self, resolution: float) -> tuple[LaneSamples, nx.DiGraph]:
        xy, yaw, width, road_lane, junction, broken = [], [], [], [], [], []
        carla = _carla()
        broken_types = {carla.LaneMarkingType.Broken, carla.LaneMarkingType.BrokenBroken,
                        carla.LaneMarkingType.BrokenSolid}  # fmt: skip
        segments: list[tuple[int, int, tuple[float, float]]] = []  # first, last node, exit xy
        graph = nx.DiGraph()
        for entry, exit_ in self.map.get_topology():
            points = [entry, *entry.next_until_lane_end(resolution)]
            start = len(xy)
            for wp in points:
                t = wp.transform
                xy.append((t.location.x, t.location.y))
                yaw.append(np.deg2rad(t.rotation.yaw))
                width.append(wp.lane_width)
                road_lane.append((wp.road_id, wp.lane_id))
                junction.append(wp.is_junction)
                broken.append(wp.left_lane_marking.type in broken_types)
            stop = len(xy) - 1
            for i in range(start, stop):
                graph.add_edge(i, i + 1, length=float(np.hypot(*np.subtract(xy[i + 1], xy[i]))))
            exit_loc = exit_.transform.location
            segments.append((start, stop, (exit_loc.x, exit_loc.y)))
        # A segment continues into every segment that starts where it ends.
        firsts = np.array([xy[first] for first, _, _ in segments])
        starts_tree = cKDTree(firsts)
        for first, last, exit_xy in segments:
            for j in starts_tree.query_ball_point(exit_xy, 0.5):
                successor = segments[j][0]
                if successor != first:
                    d = float(np.hypot(*np.subtract(xy[successor], xy[last])))
                    graph.add_edge(last, successor, length=d)
        lanes = LaneSamples(
            np.asarray(xy, np.float64),
            np.asarray(yaw, np.float64),
            np.asarray(width, np.float64),
            np.asarray(road_lane, np.int64),
            np.asarray(junction, bool),
            np.asarray(broken, bool),
        )
        for n in range(len(lanes.xy)):
            graph.add_node(n)
        return lanes, graph

    # ------------------------------------------------------------------ queries
    def nearest_node(
        self, x: float, y: float, yaw: float | None = None, radius: float = 4.0
    ) -> int:
        """The lane sample nearest to (x, y), among those heading within 90 degrees of `yaw`."""
        candidates = self._tree.query_ball_point((x, y), radius)
        if yaw is not None:
            candidates = [c for c in candidates if np.cos(self.lanes.yaw[c] - yaw) > 0]
        if not candidates:
            dist, index = self._tree.query((x, y))
            if yaw is None and dist <= 3 * radius:
                return int(index)
            raise D2BCError(f"{self.name}: no driving lane near ({x:.1f}, {y:.1f}) heading {yaw}")
        d = np.hypot(*(self.lanes.xy[candidates] - (x, y)).T)
        return int(candidates[int(np.argmin(d))])

    def nearest_sample(self, x: float, y: float) -> int:
        """The lane sample closest to (x, y), whatever its heading."""
        return int(self._tree.query((x, y))[1])

    def shortest_path(self, start: int, goal: int) -> list[int]:
        try:
            return nx.shortest_path(self.graph, start, goal, weight="length")
        except nx.NetworkXNoPath as exc:
            raise D2BCError(f"{self.name}: no route from node {start} to node {goal}") from exc

    def extent(self) -> tuple[float, float, float, float]:
        """(xmin, ymin, xmax, ymax) of all lanes, metres."""
        lo, hi = self.lanes.xy.min(0), self.lanes.xy.max(0)
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])
