"""The one rollout loop: N environments of a task, one batched policy call per step.

Every closed-loop evaluation (driving sweeps, `d2bc drive`, CarRacing) runs through
`run_episodes`. A task brings a `VectorEnv` (its N environments, each for exactly one
episode: unlike gymnasium's auto-resetting vector envs, the protocols need one episode per
environment); the runner builds each environment's policy input with the policy's own
`ObservationSpec`, asks `decide` for all N actions at once and records what every task needs
(rewards, steps, action jitter, policy time). What a task scores (distance, route diversity,
reward above 900) stays with the task.

    frames_0 = envs.reset(options)            one option dict per environment
    loop: obs   = stacks.push(frames)         (N, k*C, H, W) uint8, as in training
          a     = decide(obs)                 (N, action_dim), every environment, every step
          frames, rewards, done, infos = envs.step(a)   finished ones keep their last frame

The policy sees all N environments at every step, finished ones included (their actions are
dropped), so an environment's actions never depend on how many others are still running.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
import torch

from d2bc.policies import Policy
from d2bc.policies.observation import ObservationSpec
from d2bc.progress import tqdm

Decide = Callable[[np.ndarray], np.ndarray]  # (N, k*C, H, W) uint8 -> (N, action_dim)


class VectorEnv(Protocol):
    """N environments stepped together, each for one episode."""

    @property
    def num_envs(self) -> int: ...

    def reset(self, options: Sequence[Mapping[str, Any]]) -> np.ndarray:
        """Start environment i with options[i]; (N, H, W[, C]) uint8 frames."""
        ...

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        """Step the environments still running: (frames, rewards, done, infos); a finished
        environment keeps its last frame and info and earns no reward."""
        ...


@dataclass
class Episodes:
    """What the runner saw of each of the N episodes."""

    steps: np.ndarray  # (N,) steps taken
    rewards: np.ndarray  # (N, max_steps) float32; NaN after an episode's end
    action_jitter: np.ndarray  # (N, action_dim) mean |a_t - a_t-1| of the commanded actions
    infos: list[dict]  # each environment's last info
    policy_seconds: float  # spent in `decide`


def policy_decider(policy: Policy, seed: int, rows: int) -> Decide:
    """`policy` as a `decide` function over batches of `rows` observations (fewer are padded).

    Sampling noise comes from one generator seeded with `seed`, drawn for all `rows` at every
    step, so the same checkpoint and seed give the same episodes, and row i draws the same
    noise whether the other rows are environments or padding. CPU kernels round differently
    for different batch shapes and even for different rows of one batch, so a deterministic
    policy is called once per distinct observation: its episodes from one start are bitwise
    identical to each other and to a single-environment episode.
    """
    generator = torch.Generator(device=policy.device).manual_seed(seed)

    def decide(obs: np.ndarray) -> np.ndarray:
        inverse = np.arange(len(obs))
        batch_rows = max(rows, len(obs))
        if policy.deterministic:
            slot: dict[bytes, int] = {}  # observation bytes -> row of the distinct batch
            inverse = np.array([slot.setdefault(o.tobytes(), len(slot)) for o in obs])
            obs = obs[[int(np.flatnonzero(inverse == j)[0]) for j in range(len(slot))]]
            batch_rows = len(obs)
        batch = torch.from_numpy(np.ascontiguousarray(obs)).to(policy.device)
        if batch_rows > len(batch):
            batch = torch.cat([batch, batch[:1].expand(batch_rows - len(batch), *batch.shape[1:])])
        actions = policy.act(batch, 1, generator)[:, 0].float().cpu().numpy()
        return actions[inverse]

    return decide


def run_episodes(
    decide: Decide,
    envs: VectorEnv,
    options: Sequence[Mapping[str, Any]],
    spec: ObservationSpec,
    max_steps: int,
    progress: bool = False,
    desc: str = "rollouts",
    on_step: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
) -> Episodes:
    """Run one episode in each of `envs` (options[i] starts environment i) until all have
    ended or `max_steps` steps have passed; `on_step(t, frames, done)` sees every step."""
    n = envs.num_envs
    stacks = [spec.frame_stack_for_rollout() for _ in range(n)]
    frames = envs.reset(options)
    obs = np.stack([s.reset(f) for s, f in zip(stacks, frames, strict=True)])
    done = np.zeros(n, bool)
    steps = np.zeros(n, np.int64)
    rewards = np.full((n, max_steps), np.nan, np.float32)
    jitter: np.ndarray | None = None
    previous: np.ndarray | None = None
    infos: list[dict] = [{} for _ in range(n)]
    policy_seconds = 0.0
    bar = tqdm(total=max_steps, desc=desc, disable=not progress, unit="step", leave=False)
    for t in range(max_steps):
        if done.all():
            break
        running = np.flatnonzero(~done)
        start = time.perf_counter()
        actions = decide(obs)
        policy_seconds += time.perf_counter() - start
        if jitter is None or previous is None:  # the first step: nothing to compare with
            jitter, previous = np.zeros(actions.shape), np.zeros(actions.shape, actions.dtype)
        else:
            jitter[running] += np.abs(actions[running] - previous[running])
        previous[running] = actions[running]
        frames, step_rewards, done, infos = envs.step(actions)
        rewards[running, t] = step_rewards[running]
        steps[running] += 1
        for i in running:
            obs[i] = stacks[i].push(frames[i])
        if on_step is not None:
            on_step(t, frames, done)
        bar.update(1)
    bar.close()
    if jitter is None:
        jitter = np.zeros((n, 0))
    jitter = jitter / np.maximum(steps - 1, 1)[:, None]
    return Episodes(steps, rewards, jitter, infos, policy_seconds)
