"""Driving rollouts: one policy in N vehicles at once through the shared runner, scored as the
driving protocols score them (distance, completion, endings, steering jitter)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from d2bc.envs.driving.env import DrivingConfig
from d2bc.envs.driving.junctions import junction_id
from d2bc.envs.driving.manoeuvres import ended_at, segments
from d2bc.envs.driving.town import Town
from d2bc.envs.driving.vector import DrivingVectorEnv
from d2bc.evaluate.commands import Guidance, command_decider
from d2bc.evaluate.runner import policy_decider, run_episodes
from d2bc.policies import Policy
from d2bc.policies.observation import ObservationSpec


@dataclass
class Rollout:
    distance: float  # metres, sum of planar displacements
    completion: float  # fraction of the horizon driven (1.0 also when the route was completed)
    route_completion: float
    ending: str
    infraction: str | None
    steps: int
    trajectory: np.ndarray  # (steps + 1, 2) metres
    route: str = ""  # the route's name, when one was driven
    steer_jitter: float = 0.0  # mean |steer_t - steer_t-1| of the commanded steering
    outside_lane_steps: int = 0  # steps the outside-lane criterion was active
    wrong_lane_steps: int = 0
    kerb_distance_m: float | None = None  # the distance had the kerb ended it (`collision_at`)
    end_junction: int = -1  # the junction within END_JUNCTION_M of where it ended, else -1
    # Where the `paper` termination variant would have ended it (the same rollout up to
    # there: `InfractionMonitor.paper_ending`); its own values where no criterion fired.
    paper_ending: str = ""
    paper_completion: float = 0.0
    paper_route_completion: float = 0.0
    paper_distance: float = 0.0
    paper_end_xy: tuple[float, float] = (0.0, 0.0)
    # Route-conditioned: the place along its route where it ended (`manoeuvres.PLACES`), and
    # where the paper variant would have; "" without a route.
    ended_at: str = ""
    paper_ended_at: str = ""


END_JUNCTION_M = 8.0


def end_junction(town: Town, xy) -> int:
    """The junction whose nearest lane sample lies within END_JUNCTION_M of `xy`, else -1:
    where a rollout that left the road at a junction ended."""
    junctions = np.flatnonzero(town.lanes.junction)
    d = np.hypot(*(town.lanes.xy[junctions] - np.asarray(xy, np.float64)).T)
    nearest = int(np.argmin(d))
    return junction_id(town, int(junctions[nearest])) if d[nearest] <= END_JUNCTION_M else -1


def rollout(
    policy: Policy,
    config: DrivingConfig,
    options: list[dict],
    spec: ObservationSpec,
    seed: int,
    progress: bool = False,
    desc: str = "rollouts",
    batch_size: int | None = None,
    guidance: Guidance | None = None,
    watch=None,
) -> tuple[list[Rollout], float]:
    """Drive every `options` entry ({"route": ...} or {"start": ...}) to its end.

    `spec` says how frames become the policy's input (as in its training). Returns the
    rollouts and the seconds spent in policy calls. The policy call is padded to `batch_size`
    rows (default N); see `runner.policy_decider` for why rollouts do not depend on the batch.
    With `guidance`, the routes' navigation commands pick among the policy's samples
    (`commands.command_decider`). `watch` (a `closed_loop.JunctionRecorder`) sees every step
    without changing it.
    """
    envs = DrivingVectorEnv(len(options), config)
    rows = max(batch_size or len(options), len(options))
    if guidance is None:
        decide = policy_decider(policy, seed, rows)
    else:
        decide, _ = command_decider(policy, seed, rows, envs, guidance, envs.envs[0].town)
    on_step = None
    if watch is not None:
        decide, on_step = watch.wrap(decide, envs), watch.on_step
    episodes = run_episodes(
        decide, envs, options, spec, config.horizon, progress, desc, on_step=on_step
    )
    results = []
    for i, (env, info, opts) in enumerate(zip(envs.envs, episodes.infos, options, strict=True)):
        finished = info["ending"] in ("horizon", "route_completed")
        completion = 1.0 if finished else float(info["horizon_completion"])
        paper = info.get("paper_end")
        if paper is None:  # no criterion fired: the paper variant ends it as it ended
            paper = {"ending": info["ending"], "steps": info["steps"],
                     "distance": info["distance"], "route_completion": info["route_completion"],
                     "x": info["x"], "y": info["y"]}  # fmt: skip
            paper_completion = completion
        else:
            paper_completion = paper["steps"] / config.horizon
        places = ("", "")
        if "route" in opts:
            route = opts["route"]
            parts = segments(env.town, route)
            places = tuple(
                ended_at(env.town, route, rc * route.length, d, parts)
                for rc, d in ((info["route_completion"], info["distance"]),
                              (paper["route_completion"], paper["distance"]))
            )  # fmt: skip
        results.append(
            Rollout(
                distance=float(info["distance"]),
                completion=completion,
                route_completion=float(info["route_completion"]),
                ending=str(info["ending"]),
                infraction=info["infraction"],
                steps=int(info["steps"]),
                trajectory=np.asarray(env.trajectory, np.float32),
                route=opts["route"].name if "route" in opts else opts.get("name", ""),
                steer_jitter=float(episodes.action_jitter[i, 0]),
                outside_lane_steps=int(info.get("outside_lane_steps", 0)),
                wrong_lane_steps=int(info.get("wrong_lane_steps", 0)),
                kerb_distance_m=float(info.get("kerb_distance", info["distance"])),
                end_junction=end_junction(env.town, env.trajectory[-1]),
                paper_ending=str(paper["ending"]),
                paper_completion=float(paper_completion),
                paper_route_completion=float(paper["route_completion"]),
                paper_distance=float(paper["distance"]),
                paper_end_xy=(float(paper["x"]), float(paper["y"])),
                ended_at=places[0],
                paper_ended_at=places[1],
            )
        )
    return results, episodes.policy_seconds
