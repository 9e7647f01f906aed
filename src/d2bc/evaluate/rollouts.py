"""Closed-loop rollouts of one policy in N vehicles at once: one batched policy call per step."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch
from tqdm.auto import tqdm

from d2bc.data.dataset import FrameStack
from d2bc.envs.driving.env import DrivingConfig
from d2bc.envs.driving.vector import DrivingVectorEnv
from d2bc.policies import Policy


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


def rollout(
    policy: Policy,
    config: DrivingConfig,
    options: list[dict],
    frame_stack: int,
    grayscale: bool,
    seed: int,
    progress: bool = False,
    desc: str = "rollouts",
) -> tuple[list[Rollout], float]:
    """Drive every `options` entry ({"route": ...} or {"start": ...}) to its end.

    Returns the rollouts and the seconds spent in policy calls. Sampling noise comes from one
    generator seeded with `seed`, so the same checkpoint and seed give the same rollouts.
    """
    envs = DrivingVectorEnv(len(options), config)
    frames = envs.reset(options)
    stacks = [FrameStack(frame_stack, grayscale) for _ in options]
    obs = np.stack([s.reset(f) for s, f in zip(stacks, frames, strict=True)])
    generator = torch.Generator(device=policy.device).manual_seed(seed)
    actions = np.zeros((len(options), 2), np.float32)
    policy_seconds = 0.0
    bar = tqdm(total=config.horizon, desc=desc, disable=not progress, unit="step", leave=False)
    while not envs.done.all():
        running = np.flatnonzero(~envs.done)
        start = time.perf_counter()
        batch = torch.from_numpy(obs[running]).to(policy.device)
        actions[running] = policy.act(batch, 1, generator)[:, 0].float().cpu().numpy()
        policy_seconds += time.perf_counter() - start
        frames, _, _ = envs.step(actions)
        for i in running:
            obs[i] = stacks[i].push(frames[i])
        bar.update(1)
    bar.close()
    results = []
    for env, info, opts in zip(envs.envs, envs.infos, options, strict=True):
        finished = info["ending"] in ("horizon", "route_completed")
        results.append(
            Rollout(
                distance=float(info["distance"]),
                completion=1.0 if finished else float(info["horizon_completion"]),
                route_completion=float(info["route_completion"]),
                ending=str(info["ending"]),
                infraction=info["infraction"],
                steps=int(info["steps"]),
                trajectory=np.asarray(env.trajectory, np.float32),
                route=opts["route"].name if "route" in opts else "",
            )
        )
    return results, policy_seconds
