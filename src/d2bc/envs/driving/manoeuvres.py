"""What a route asks of a driver, metre by metre: junction turns, crossings, curves, straights.

Used twice: to tabulate a training route's manoeuvres (docs/results/routes.md: does it turn
both ways?), and to say where along its route a rollout ended (`ended_at`: did the policy
fail on a straight, at a left turn, on a curve?).

A junction passage is a run of the route's lane samples inside a junction; its kind is the
heading change from the sample before it to the sample after it (`junctions.turn_kind`:
below 30 deg straight). Outside junctions a sample lies on a curve where the route's heading
changes by more than CURVE_DEG over the CURVE_WINDOW_M centred on it. An ending counts as at
a junction from APPROACH_M before its entry to APPROACH_M past its exit (a car that fails a
turn leaves the road while still turning in or out of it). These thresholds are this
project's choices, fixed before any policy was scored with them.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from d2bc.envs.driving.junctions import turn_kind
from d2bc.envs.driving.routes import Route
from d2bc.envs.driving.town import Town

CURVE_WINDOW_M = 10.0
CURVE_DEG = 15.0
APPROACH_M = 8.0
NEAR_START_M = 15.0  # an ending this close to the start (distance driven) is a failed start
PLACES = ("near start", "straight road", "left turn", "right turn", "straight crossing",
          "left curve", "right curve")  # fmt: skip
JUNCTION_PLACES = {"left": "left turn", "right": "right turn", "straight": "straight crossing"}


@dataclass(frozen=True)
class Segment:
    """[start_m, end_m) along a route, of one kind (`PLACES` but "near start")."""

    kind: str
    start_m: float
    end_m: float


def segments(town: Town, route: Route) -> list[Segment]:
    """The route's junction passages and curves, in order; what lies between is straight."""
    s = route.cumulative
    inside = town.lanes.junction[np.asarray(route.nodes)]
    # Map node indices to route points: route points are the nodes' samples, in order.
    passages: list[Segment] = []
    i, n = 0, len(inside)
    while i < n:
        if not inside[i]:
            i += 1
            continue
        j = i
        while j + 1 < n and inside[j + 1]:
            j += 1
        before, after = max(i - 1, 0), min(j + 1, n - 1)
        kind = turn_kind(float(route.yaw[before]), float(route.yaw[after]))
        passages.append(Segment(JUNCTION_PLACES[kind], float(s[before]), float(s[after])))
        i = j + 1
    curved = np.where(_near(route, inside), 0, _curved(route))
    curves = []
    for start, stop in _runs(curved != 0):
        sign = int(np.sign(np.sum(curved[start:stop])))
        kind = "right curve" if sign > 0 else "left curve"  # CARLA's yaw grows clockwise
        curves.append(Segment(kind, float(s[start]), float(s[stop - 1])))
    return sorted(passages + curves, key=lambda g: g.start_m)


def _curved(route: Route) -> np.ndarray:
    """Per route point: +1 (right) / -1 (left) where the heading changes by more than
    CURVE_DEG over the window centred on it, else 0."""
    s, yaw = route.cumulative, np.unwrap(route.yaw.astype(np.float64))
    half = CURVE_WINDOW_M / 2
    lo = np.searchsorted(s, s - half)
    hi = np.clip(np.searchsorted(s, s + half), 0, len(s) - 1)
    change = np.degrees(yaw[hi] - yaw[lo])
    return np.where(np.abs(change) > CURVE_DEG, np.sign(change), 0).astype(np.int8)


def _near(route: Route, inside: np.ndarray) -> np.ndarray:
    """Per route point: a junction sample lies within half the curve window of it (the
    window would read the junction's turn as a curve)."""
    s = route.cumulative
    if not inside.any():
        return np.zeros(len(s), bool)
    js = s[inside]
    k = np.clip(np.searchsorted(js, s), 1, len(js) - 1) if len(js) > 1 else np.zeros(len(s), int)
    nearest = np.minimum(np.abs(js[k] - s), np.abs(js[np.maximum(k - 1, 0)] - s))
    return nearest <= CURVE_WINDOW_M / 2


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def ended_at(town: Town, route: Route, along_m: float, driven_m: float,
             parts: list[Segment] | None = None) -> str:  # fmt: skip
    """Where a rollout ended: "near start" within NEAR_START_M driven, else the place at
    `along_m` metres along `route` (a junction from APPROACH_M before it to APPROACH_M past
    it; junctions win over curves)."""
    if driven_m < NEAR_START_M:
        return "near start"
    parts = segments(town, route) if parts is None else parts
    for g in parts:
        if (
            g.kind in JUNCTION_PLACES.values()
            and g.start_m - APPROACH_M <= along_m <= g.end_m + APPROACH_M
        ):
            return g.kind
    for g in parts:
        if g.kind.endswith("curve") and g.start_m <= along_m <= g.end_m:
            return g.kind
    return "straight road"


def route_manoeuvres(town: Town, route: Route, upto_m: float | None = None) -> dict[str, float]:
    """How many of each junction passage and curve the route holds (up to `upto_m` along
    it), and the curves' total heading change in degrees."""
    upto = route.length if upto_m is None else upto_m
    parts = [g for g in segments(town, route) if g.start_m < upto]
    counts = Counter(g.kind for g in parts)
    row: dict[str, float] = {k: counts.get(k, 0) for k in PLACES[2:]}
    s, yaw = route.cumulative, np.unwrap(route.yaw.astype(np.float64))
    for side in ("left", "right"):
        total = 0.0
        for g in parts:
            if g.kind == f"{side} curve":
                a, b = np.searchsorted(s, g.start_m), np.searchsorted(s, min(g.end_m, upto))
                total += abs(math.degrees(yaw[min(b, len(s) - 1)] - yaw[a]))
        row[f"{side} curve deg"] = round(total, 1)
    return row
