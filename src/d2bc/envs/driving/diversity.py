"""Route diversity among rollouts from one start (the paper's future work, SPEC section 4).

- decision sequence: the (entry lane, exit lane) pairs of the junctions a trajectory crossed;
- distinct sequences: how many different sequences the rollouts produced;
- route entropy: Shannon entropy (bits) of the empirical distribution of those sequences;
- mean pairwise distance: for each pair of trajectories, both resampled every metre along their
  path, the mean distance between points at equal arc length over their common length.
"""

from __future__ import annotations

import itertools
import math
from collections import Counter
from collections.abc import Sequence

import numpy as np

from d2bc.envs.driving.town import Town
from d2bc.errors import D2BCError

Decision = tuple[tuple[int, int], tuple[int, int]]


def decision_sequence(town: Town, trajectory: np.ndarray) -> tuple[Decision, ...]:
    """The junction manoeuvres along a trajectory, as (road, lane) before -> (road, lane) after."""
    xy = np.asarray(trajectory, np.float64)
    if len(xy) < 2:
        return ()
    heading = np.arctan2(*np.diff(xy, axis=0).T[::-1])
    heading = np.concatenate([heading, heading[-1:]])
    lanes = town.lanes
    nodes = []
    for (x, y), yaw in zip(xy, heading, strict=True):
        try:
            nodes.append(town.nearest_node(x, y, yaw))
        except D2BCError:  # far from any lane heading this way (an off-road ending)
            nodes.append(town.nearest_sample(x, y))
    in_junction = lanes.junction[nodes]
    decisions: list[Decision] = []
    last_outside: int | None = None
    inside = False
    for node, junction in zip(nodes, in_junction, strict=True):
        if junction:
            inside = True
        else:
            if inside and last_outside is not None:
                before = tuple(int(v) for v in lanes.road_lane[last_outside])
                after = tuple(int(v) for v in lanes.road_lane[node])
                decisions.append((before, after))
            inside = False
            last_outside = node
    return tuple(decisions)


def distinct_sequences(sequences: Sequence[tuple]) -> int:
    return len(set(sequences))


def route_entropy(sequences: Sequence[tuple]) -> float:
    """Bits; 0 when every rollout made the same choices, log2(n) when all n differ."""
    if not sequences:
        return 0.0
    counts = np.array(list(Counter(sequences).values()), np.float64)
    p = counts / counts.sum()
    return float(-(p * np.log2(p)).sum()) + 0.0  # no "-0.0"


def resample(trajectory: np.ndarray, step_m: float = 1.0) -> np.ndarray:
    """Points every `step_m` metres along a polyline (its first point included)."""
    xy = np.asarray(trajectory, np.float64)
    if len(xy) < 2:
        return xy[:1]
    cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    s = np.arange(0.0, cum[-1] + 1e-9, step_m)
    return np.stack([np.interp(s, cum, xy[:, 0]), np.interp(s, cum, xy[:, 1])], 1)


def mean_pairwise_distance(trajectories: Sequence[np.ndarray], step_m: float = 1.0) -> float:
    """Metres; 0 for identical paths (or fewer than two trajectories)."""
    paths = [resample(t, step_m) for t in trajectories]
    values = []
    for a, b in itertools.combinations(paths, 2):
        n = min(len(a), len(b))
        values.append(float(np.hypot(*(a[:n] - b[:n]).T).mean()) if n else 0.0)
    return float(np.mean(values)) if values else 0.0


def diversity(town: Town, trajectories: Sequence[np.ndarray]) -> dict[str, float]:
    sequences = [decision_sequence(town, t) for t in trajectories]
    return {
        "distinct_sequences": distinct_sequences(sequences),
        "route_entropy_bits": route_entropy(sequences),
        "mean_pairwise_distance_m": mean_pairwise_distance(trajectories),
        "mean_decisions": float(np.mean([len(s) for s in sequences])) if sequences else math.nan,
    }
