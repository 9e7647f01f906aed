"""Junctions of a town: the ways through them, the approaches that must choose one, and which
ways a set of demonstrations took.

    Manoeuvre   one entry lane sample -> one exit lane sample through a junction (left, right
                or straight by its heading change)
    Approach    one lane entering one junction with more than one kind of way out; a T-stem
                is an approach whose only ways are left and right (straight ahead is no road)
    coverage    per approach, how many demonstrations took each way (`junction_coverage`)

The route-free demonstrations (`demonstrations.py`), the junction probe
(`d2bc.evaluate.probe`) and the dataset coverage report all read junctions from here, so the
three agree on what a junction, an approach and an exit are.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cache

import numpy as np

from d2bc.envs.driving.town import Town

MANOEUVRES = ("left", "right", "straight")
STRAIGHT_DEG = 30.0  # a heading change below this is straight on
CLEAR_M = 5.0  # a path starts at least this far from the junction it last left


@dataclass(frozen=True)
class Manoeuvre:
    """One way through a junction: from the last lane sample before it to the first after."""

    entry: int
    exit: int
    nodes: tuple[int, ...]
    kind: str  # left | right | straight
    junction: int  # CARLA junction id


def turn_kind(yaw_before: float, yaw_after: float, straight_deg: float = STRAIGHT_DEG) -> str:
    """CARLA's yaw grows clockwise seen from above (y points south): a positive heading change
    is a right turn."""
    change = math.degrees(math.remainder(yaw_after - yaw_before, math.tau))
    return "straight" if abs(change) < straight_deg else "right" if change > 0 else "left"


def junction_id(town: Town, node: int) -> int:
    """The CARLA junction id of a lane sample inside a junction (-1 outside)."""
    return _junction_ids(town).get(int(node), -1)


@cache
def _junction_ids(town: Town) -> dict[int, int]:
    import carla

    ids: dict[int, int] = {}
    for node in np.flatnonzero(town.lanes.junction):
        x, y = town.lanes.xy[node]
        wp = town.map.get_waypoint(carla.Location(float(x), float(y), 0.0))
        ids[int(node)] = int(wp.junction_id) if wp.is_junction else -1
    return ids


def junction_manoeuvres(town: Town, straight_deg: float = STRAIGHT_DEG) -> list[Manoeuvre]:
    """Every entry -> exit path through every junction, classified by its heading change."""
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
                kind = turn_kind(lanes.yaw[entry], lanes.yaw[node], straight_deg)
                if (entry, node) not in seen:  # one path per entry -> exit pair
                    seen.add((entry, node))
                    middle = path[len(path) // 2]
                    found.append(
                        Manoeuvre(entry, node, tuple(path), kind, junction_id(town, middle))
                    )
                continue
            if len(path) < 200:
                stack += [[*path, s] for s in sorted(graph.successors(node)) if s not in path]
    return found


@dataclass(frozen=True)
class Approach:
    """One lane entering one junction, with one representative manoeuvre per kind of exit."""

    junction: int
    road_lane: tuple[int, int]  # (road id, lane id) of the entering lane
    exits: tuple[Manoeuvre, ...]  # one per kind, in MANOEUVRES order

    @property
    def name(self) -> str:
        return f"j{self.junction}:r{self.road_lane[0]}l{self.road_lane[1]}"

    @property
    def kinds(self) -> tuple[str, ...]:
        return tuple(m.kind for m in self.exits)

    @property
    def t_stem(self) -> bool:
        """Left and right only: driving straight on is impossible here."""
        return set(self.kinds) == {"left", "right"}

    @property
    def entry(self) -> int:
        return self.exits[0].entry


def approach_key(town: Town, entry: int, junction: int) -> tuple[int, tuple[int, int]]:
    road, lane = (int(v) for v in town.lanes.road_lane[entry])
    return junction, (road, lane)


@cache
def junction_approaches(town: Town) -> tuple[Approach, ...]:
    """Every approach with more than one kind of exit, sorted by junction and lane. Where a
    lane has several manoeuvres of one kind (CARLA lists some lanes twice), the shortest
    path represents the kind."""
    groups: dict[tuple[int, tuple[int, int]], dict[str, Manoeuvre]] = {}
    for m in junction_manoeuvres(town):
        kinds = groups.setdefault(approach_key(town, m.entry, m.junction), {})
        if m.kind not in kinds or len(m.nodes) < len(kinds[m.kind].nodes):
            kinds[m.kind] = m
    approaches = []
    for (junction, road_lane), kinds in sorted(groups.items()):
        if len(kinds) < 2:
            continue
        exits = tuple(kinds[k] for k in MANOEUVRES if k in kinds)
        approaches.append(Approach(junction, road_lane, exits))
    return tuple(approaches)


def extend(
    town: Town, nodes: list[int], metres: float, rng: np.random.Generator, forward: bool
) -> list[int]:
    """Grow a node list forward (successors) or backward (predecessors) by about `metres`,
    choosing at forks with `rng`. Backward, it goes on until the first node lies `CLEAR_M`
    past the last junction crossed: a path never starts inside one (a demonstration would
    start at rest there), nor on a junction's edge, which CARLA's map still counts in it."""
    graph, xy, junction = town.graph, town.lanes.xy, town.lanes.junction
    length, node = 0.0, nodes[-1] if forward else nodes[0]
    clear = 0.0  # metres since the last junction sample (backward)
    while length < metres or (not forward and clear < CLEAR_M):
        options = sorted(graph.successors(node) if forward else graph.predecessors(node))
        if not options:
            break
        nxt = options[int(rng.integers(len(options)))]
        step = float(np.hypot(*(xy[nxt] - xy[node])))
        length += step
        clear = 0.0 if junction[nxt] else clear + step
        if forward:
            nodes.append(nxt)
        else:
            nodes.insert(0, nxt)
        node = nxt
    return nodes


@dataclass(frozen=True)
class Traversal:
    """One junction crossed by a driven path."""

    junction: int
    road_lane: tuple[int, int]  # the entering lane
    kind: str
    step: int  # the path's step at the last sample before the junction


def crossings(inside: np.ndarray) -> list[tuple[int, int]]:
    """(first, last) index of each run of True in `inside` with a False on both sides: the
    junctions a path crosses (one it starts or ends in has no way in or out)."""
    found, t = [], 0
    while t < len(inside):
        if not inside[t]:
            t += 1
            continue
        end = t
        while end + 1 < len(inside) and inside[end + 1]:
            end += 1
        if t > 0 and end + 1 < len(inside):
            found.append((t, end))
        t = end + 1
    return found


def traversals(town: Town, poses: np.ndarray) -> list[Traversal]:
    """The junctions a driven path (T, 3: x, y, yaw) crossed, in order; a path that starts or
    ends inside a junction does not count that junction."""
    lanes = town.lanes
    nodes = [town.nearest_node(float(x), float(y), float(yaw), radius=6.0) for x, y, yaw in poses]
    found = []
    for t, end in crossings(lanes.junction[nodes]):
        before, after = nodes[t - 1], nodes[end + 1]
        middle = nodes[(t + end) // 2]
        junction, road_lane = approach_key(town, before, junction_id(town, middle))
        kind = turn_kind(lanes.yaw[before], lanes.yaw[after])
        found.append(Traversal(junction, road_lane, kind, t - 1))
    return found


def junction_coverage(town: Town, paths: Iterable[np.ndarray]) -> list[dict]:
    """Per approach (every multi-exit approach of the town, then any other that was crossed):
    how many of the driven `paths` took each exit. One row per approach, tidy."""
    counts: dict[tuple[int, tuple[int, int]], Counter] = {}
    for path in paths:
        for tr in traversals(town, np.asarray(path, np.float64)):
            counts.setdefault((tr.junction, tr.road_lane), Counter())[tr.kind] += 1
    rows, listed = [], set()
    for a in junction_approaches(town):
        key = (a.junction, a.road_lane)
        listed.add(key)
        rows.append(_coverage_row(a.name, a.junction, a.kinds, a.t_stem, counts.get(key)))
    for (junction, road_lane), c in sorted(counts.items()):
        if (junction, road_lane) not in listed:
            name = f"j{junction}:r{road_lane[0]}l{road_lane[1]}"
            rows.append(_coverage_row(name, junction, tuple(sorted(c)), False, c))
    return rows


def _coverage_row(name, junction, kinds, t_stem, counts: Counter | None) -> dict:
    counts = counts or Counter()
    row = {"approach": name, "junction": junction, "exits": "/".join(kinds), "t_stem": t_stem}
    row.update({f"demos_{k}": int(counts.get(k, 0)) for k in MANOEUVRES})
    row["demos"] = sum(counts.values())
    row["exits_demonstrated"] = sum(1 for k in kinds if counts.get(k, 0) > 0)
    return row


# How a store's demonstrations took a T-stem (a row with `_coverage_row`'s counts).
DEMONSTRATED = ("both ways", "left only", "right only", "neither")


def stem_demonstrated(row: dict) -> str | None:
    """Which of `DEMONSTRATED` a row's demos_left / demos_right counts say; None where they
    are blank (not known: another town, a store gone)."""
    if row.get("demos_left", "") == "" or row.get("demos_right", "") == "":
        return None
    left, right = int(row["demos_left"]) > 0, int(row["demos_right"]) > 0
    return DEMONSTRATED[0 if left and right else 1 if left else 2 if right else 3]


def is_t_stem(row: dict) -> bool:
    """A row's `t_stem`, a bool or its CSV text."""
    return str(row["t_stem"]) in ("True", "true", "1")


def by_stem_coverage(rows: list[dict], keys: tuple[str, ...]) -> list[tuple[tuple, str, list]]:
    """T-stem rows (`is_t_stem`) grouped by `keys` and `stem_demonstrated`, as (key values,
    demonstrated, rows) in key then `DEMONSTRATED` order; rows whose coverage is not known are
    left out."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        if is_t_stem(r) and (demonstrated := stem_demonstrated(r)):
            groups.setdefault((tuple(r[k] for k in keys), demonstrated), []).append(r)
    order = sorted(groups, key=lambda g: (*map(str, g[0]), DEMONSTRATED.index(g[1])))
    return [(who, demonstrated, groups[who, demonstrated]) for who, demonstrated in order]


def coverage_summary(rows: list[dict], starts_in_junction: int) -> dict:
    """The few numbers a reader checks first: how many multi-exit approaches were crossed at
    all, with every exit shown, and how many demonstrations start inside a junction."""
    multi = [r for r in rows if "/" in r["exits"]]
    stems = [r for r in multi if r["t_stem"]]
    return {
        "approaches": len(multi),
        "approaches_crossed": sum(1 for r in multi if r["demos"] > 0),
        "approaches_every_exit": sum(
            1 for r in multi if r["exits_demonstrated"] == r["exits"].count("/") + 1
        ),
        "t_stems": len(stems),
        "t_stems_both_ways": sum(1 for r in stems if r["exits_demonstrated"] == 2),
        "starts_in_junction": starts_in_junction,
    }


def starts_in_junction(town: Town, paths: Iterable[np.ndarray]) -> int:
    """How many paths begin inside a junction (CARLA's `Waypoint.is_junction` there)."""
    import carla

    count = 0
    for path in paths:
        x, y = (float(v) for v in np.asarray(path)[0, :2])
        count += bool(town.map.get_waypoint(carla.Location(x, y, 0.0)).is_junction)
    return count
