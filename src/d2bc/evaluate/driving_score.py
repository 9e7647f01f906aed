"""The CARLA Leaderboard 1.0 driving score of the embedded simulator's rollouts.

The Leaderboard's statistics manager (carla-simulator/leaderboard, branch leaderboard-1.0,
leaderboard/utils/statistics_manager.py) scores a route as

    driving score = route completion (%) x infraction penalty,   penalty = product over events

with these coefficients (its PENALTY_* constants; an earlier revision of the file had 0.80,
0.70, 0.50, 0.90 and 0.95, the 1.0 release these):

    collision with a pedestrian 0.50, a vehicle 0.60, the static layout 0.65,
    red light 0.70, stop sign 0.80,
    outside the route's lanes x (1 - percentage of the route driven there / 100),
    route deviation, blocked agent, timeout: no penalty (the route ends; completion counts)

Here an episode ends at its first infraction (the protocols' termination), and the embedded
simulator has no pedestrians, vehicles, lights or signs, so a rollout's penalty is at most one
event: its collision (with the layout: 0.65), or its time outside the lanes (outside-lane and
wrong-lane steps as a share of its steps, times the share of the route it completed: the
Leaderboard's percentage of route length, under a constant speed). A Leaderboard run scores
traffic and continues after collisions; this is the same formula on this project's episodes,
not a Leaderboard result.
"""

from __future__ import annotations

from collections.abc import Mapping

PENALTY = {
    "collision_pedestrian": 0.50,
    "collision_vehicle": 0.60,
    "collision_static": 0.65,
    "red_light": 0.70,
    "stop": 0.80,
}


def driving_score(row: Mapping) -> dict[str, float]:
    """{"route_completion", "penalty", "driving_score"} (completion and score in %) of one
    rollout row (rollouts.csv: route_completion, ending, steps, the lane-step counts)."""
    ending = str(row["ending"])
    completion = 100.0 if ending == "route_completed" else 100.0 * float(row["route_completion"])
    penalty = 1.0
    if ending == "collision":
        penalty *= PENALTY["collision_static"]
    steps = max(int(float(row.get("steps") or 0)), 1)
    outside = float(row.get("outside_lane_steps") or 0) + float(row.get("wrong_lane_steps") or 0)
    if ending in ("outside_lane", "wrong_lane"):
        outside = max(outside, 1.0)  # the step that ended it
    percentage = min(100.0, 100.0 * min(outside / steps, 1.0) * completion / 100.0)
    penalty *= 1.0 - percentage / 100.0
    return {"route_completion": completion, "penalty": penalty,
            "driving_score": max(completion * penalty, 0.0)}  # fmt: skip
