"""The quality-versus-latency curve: one trained policy under each sampler it takes
(`d2bc sample-sweep`). Beyond the paper, which samples with DDPM only.

For each policy and sampler the task measures its quality (Claw: mean distance and mode
coverage; route-free driving: the junction probe's commitment), and this module measures
milliseconds per action on this machine, two ways:

    batch 1   one observation, one sample: a controller acting in one environment
    batched   `BATCH` observations, one sample each, in one call: the per-action share of a
              vectorised evaluation (`VectorEnv`'s case)

Every configuration is timed side by side, after warm-up calls (the first call builds the
compiled CPU step; a sampler's time tokens are cached on its first call): in rounds that
each time every configuration in turn, the median over rounds (`latencies_ms`). The
observations are random frames of the policy's input shape: the time does not depend on what
they show.

Every sampler offered here runs on the compiled CPU chain where the chain applies (float32 on
a CPU, outside autocast): DDPM, Diffusion-X and DDIM as `NoiseSchedule.reverse_steps` rows,
Euler flow steps as rows (1, h, 0, 0). The midpoint rule (`midpoint-K`, not in the default
list) runs the compiled step once per network pass from a Python loop. `chain` says which.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from d2bc.errors import D2BCError
from d2bc.policies import load_policy, parse_sampler
from d2bc.policies.io import read_policy_config, saved_config, with_sampler
from d2bc.policies.registry import method_name, policy_class

# The issue's list: DDPM over all T steps, the authors' Diffusion-X (M = 16), DDIM with
# 1, 2, 5 and 10 steps, flow matching with 1, 2, 4 and 8 Euler steps.
DEFAULT_SAMPLERS = ("ddpm", "diffusion-x16", "ddim-1", "ddim-2", "ddim-5", "ddim-10",
                    "euler-1", "euler-2", "euler-4", "euler-8")  # fmt: skip
BATCH = 32  # observations in one batched call
DETERMINISTIC = "(deterministic)"  # the sampler column of a policy that samples nothing


@dataclass(frozen=True)
class SweepPolicy:
    """One saved policy of the sweep and the samplers it takes from the asked-for list."""

    path: Path
    label: str  # its name in tables: the run (and epoch where a checkpoint)
    kind: str
    samplers: tuple[str, ...]


def plan(policies: Sequence[tuple[Path, str]], samplers: Sequence[str]) -> list[SweepPolicy]:
    """Each (policy folder, label) with the samplers of `samplers` it takes (a deterministic
    policy: its one action). Every spelling is parsed, and every sampler built on its policy's
    schedule (configurations only, no weights read), before any work: a misspelt or impossible
    one is refused by name."""
    families = {name: parse_sampler(name)[0] for name in samplers}
    found = []
    for path, label in policies:
        kind = read_policy_config(path)["kind"]
        family = policy_class(kind).sampler_family
        own = tuple(n for n in samplers if families[n] == family) if family else (DETERMINISTIC,)
        config = saved_config(path)
        for name in own:
            if name != DETERMINISTIC:
                with_sampler(config, name, path)  # refuses e.g. ddim-50 on a 20-step schedule
        found.append(SweepPolicy(path, label, kind, own))
    if not any(p.samplers for p in found):
        raise D2BCError(f"none of the samplers {list(samplers)} applies to any of the policies")
    return found


def chain(name: str) -> str:
    """How the sampler runs on a CPU: "compiled chain" (one call for every step) or
    "compiled step" (one call per network pass)."""
    if name == DETERMINISTIC:
        return ""
    family, fields = parse_sampler(name)
    return "compiled step" if family == "flow" and fields["solver"] != "euler" else "compiled chain"


def network_passes(policy) -> int:
    """Network passes per action: the denoiser's (diffusion, flow) or 1 (a deterministic head)."""
    family = type(policy).sampler_family
    if family == "flow":
        cfg = policy.config.flow
        return cfg.steps * (2 if cfg.solver == "midpoint" else 1)
    if family == "diffusion":
        indices, _ = policy.schedule.reverse_steps(policy.config.diffusion)
        return len(indices)
    return 1


def _inputs(policy, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Random frames of the policy's input shape: one, and a batch of `BATCH`."""
    g = torch.Generator().manual_seed(seed)
    shape = tuple(policy.config.obs_shape)
    one = torch.randint(0, 256, (1, *shape), generator=g, dtype=torch.uint8)
    many = torch.randint(0, 256, (BATCH, *shape), generator=g, dtype=torch.uint8)
    return one.to(policy.device), many.to(policy.device)


def _call_seconds(policy, obs: torch.Tensor, calls: int, generator) -> float:
    """The median wall time of `calls` act calls on `obs`."""
    seconds = []
    for _ in range(calls):
        start = time.perf_counter()
        policy.act(obs, 1, generator)
        seconds.append(time.perf_counter() - start)
    return float(np.median(seconds))


def latencies_ms(
    policies: Sequence[Any], repeats: int, rounds: int = 5, seed: int = 0, warmup: int = 3
) -> list[tuple[float, float]]:
    """Per policy: (ms per action at batch 1, ms per action in a batch of `BATCH`).

    Measured side by side: `rounds` rounds, each timing every policy in turn (`repeats`
    calls, their median), and the median over rounds. A slow spell of a shared machine then
    lands on every policy of a round alike instead of on whichever ran during it."""
    inputs = [_inputs(p, seed) for p in policies]
    generators = [torch.Generator(device=p.device).manual_seed(seed) for p in policies]
    for policy, (one, many), g in zip(policies, inputs, generators, strict=True):
        for _ in range(warmup):  # compiles the CPU step, caches the sampler's time tokens
            policy.act(one, 1, g)
            policy.act(many, 1, g)
    calls = max(1, repeats // rounds)
    times = np.zeros((rounds, len(policies), 2))
    for r in range(rounds):
        for i, (policy, (one, many), g) in enumerate(zip(policies, inputs, generators,
                                                         strict=True)):  # fmt: skip
            times[r, i] = (_call_seconds(policy, one, calls, g),
                           _call_seconds(policy, many, calls, g) / BATCH)  # fmt: skip
    median = 1000 * np.median(times, axis=0)
    return [(float(a), float(b)) for a, b in median]


# policy -> the task's quality columns for it (e.g. mean_distance, mode_coverage)
Quality = Callable[[Any], dict[str, float]]


def sweep_rows(
    policies: Sequence[SweepPolicy],
    quality: Quality,
    device: torch.device,
    precision: str | None,
    repeats: int,
    progress: Callable[[str], None] = lambda _: None,
) -> list[dict[str, Any]]:
    """One row per policy and sampler: its quality, latencies (`latencies_ms`, every
    configuration side by side) and how it ran."""
    rows, loaded = [], []
    for entry in policies:
        for name in entry.samplers:
            sampler = None if name == DETERMINISTIC else name
            progress(f"{entry.label} {name}")
            policy = load_policy(entry.path, device, precision, sampler=sampler)
            start = time.perf_counter()
            scores = quality(policy)
            quality_s = time.perf_counter() - start
            loaded.append(policy)
            rows.append(
                {
                    "method": method_name(entry.kind),
                    "run": entry.label,
                    "sampler": name,
                    "network_passes": network_passes(policy),
                    **{k: round(float(v), 4) for k, v in scores.items()},
                    "chain": chain(name),
                    "quality_s": round(quality_s, 1),
                }
            )
    progress(f"latencies: {len(loaded)} configurations side by side")
    for row, (batch1, batched) in zip(rows, latencies_ms(loaded, repeats), strict=True):
        row["ms_per_action_batch1"] = round(batch1, 3)
        row[f"ms_per_action_batch{BATCH}"] = round(batched, 3)
    return rows
