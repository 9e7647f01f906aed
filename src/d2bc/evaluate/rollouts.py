"""Closed-loop rollouts of one policy in N vehicles at once: one batched policy call per step."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from d2bc.data.dataset import FrameStack
from d2bc.envs.driving.env import DrivingConfig
from d2bc.envs.driving.vector import DrivingVectorEnv
from d2bc.policies import Policy
from d2bc.policies.observation import ObservationSpec
from d2bc.progress import tqdm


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


def _act(policy: Policy, obs: np.ndarray, rows: int, generator: torch.Generator) -> np.ndarray:
    """One action per observation; (N, action_dim)."""
    n = len(obs)
    inverse = np.arange(n)
    if policy.deterministic:
        slot: dict[bytes, int] = {}  # observation bytes -> row of the distinct batch
        inverse = np.array([slot.setdefault(o.tobytes(), len(slot)) for o in obs])
        obs = obs[[int(np.flatnonzero(inverse == j)[0]) for j in range(len(slot))]]
        rows = len(obs)
    batch = torch.from_numpy(np.ascontiguousarray(obs)).to(policy.device)
    if rows > len(batch):
        batch = torch.cat([batch, batch[:1].expand(rows - len(batch), *batch.shape[1:])])
    actions = policy.act(batch, 1, generator)[:, 0].float().cpu().numpy()
    return actions[inverse]


def rollout(
    policy: Policy,
    config: DrivingConfig,
    options: list[dict],
    spec: ObservationSpec,
    seed: int,
    progress: bool = False,
    desc: str = "rollouts",
    batch_size: int | None = None,
) -> tuple[list[Rollout], float]:
    """Drive every `options` entry ({"route": ...} or {"start": ...}) to its end.

    `spec` says how frames become the policy's input (as in its training). Returns the
    rollouts and the seconds spent in policy calls. Sampling noise comes from one
    generator seeded with `seed`, so the same checkpoint and seed give the same rollouts. The
    policy sees all N vehicles at every step, finished ones included (their actions are
    dropped), so a rollout's actions never depend on how many others are still running; the
    call is padded to `batch_size` rows (default N). CPU kernels round differently for
    different batch shapes and even for different rows of one batch, so a deterministic policy
    is called once per distinct observation: its rollouts from one start are bitwise identical
    to each other and to a single-vehicle rollout.
    """
    n = len(options)
    rows = max(batch_size or n, n)
    envs = DrivingVectorEnv(n, config)
    frames = envs.reset(options)
    stacks = [FrameStack(spec.frame_stack, spec.grayscale, spec.stack_start) for _ in options]
    obs = np.stack([s.reset(f) for s, f in zip(stacks, frames, strict=True)])
    generator = torch.Generator(device=policy.device).manual_seed(seed)
    previous = np.zeros(n, np.float32)
    jitter = np.zeros(n)
    policy_seconds = 0.0
    bar = tqdm(total=config.horizon, desc=desc, disable=not progress, unit="step", leave=False)
    step = 0
    while not envs.done.all():
        running = np.flatnonzero(~envs.done)
        start = time.perf_counter()
        actions = _act(policy, obs, rows, generator)
        policy_seconds += time.perf_counter() - start
        if step > 0:
            jitter[running] += np.abs(actions[running, 0] - previous[running])
        previous[running] = actions[running, 0]
        frames, _, _ = envs.step(actions)
        for i in running:
            obs[i] = stacks[i].push(frames[i])
        step += 1
        bar.update(1)
    bar.close()
    results = []
    for i, (env, info, opts) in enumerate(zip(envs.envs, envs.infos, options, strict=True)):
        finished = info["ending"] in ("horizon", "route_completed")
        steps = int(info["steps"])
        results.append(
            Rollout(
                distance=float(info["distance"]),
                completion=1.0 if finished else float(info["horizon_completion"]),
                route_completion=float(info["route_completion"]),
                ending=str(info["ending"]),
                infraction=info["infraction"],
                steps=steps,
                trajectory=np.asarray(env.trajectory, np.float32),
                route=opts["route"].name if "route" in opts else "",
                steer_jitter=float(jitter[i] / max(steps - 1, 1)),
                outside_lane_steps=int(info.get("outside_lane_steps", 0)),
                wrong_lane_steps=int(info.get("wrong_lane_steps", 0)),
            )
        )
    return results, policy_seconds
