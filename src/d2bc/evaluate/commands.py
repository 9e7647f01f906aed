"""Command-guided mode selection: a route-free policy driven along a route by navigation
commands, without retraining (beyond the paper, which names it as future work).

A route-free policy trained on demonstrations that take every exit has several modes at a
junction. A navigation command from the route picks one at inference:

    command     the manoeuvre (left, straight, right) of the next junction on the route when
                its entry is at most `lookahead_m` ahead or the car is inside it; else follow
    sampling    the policy draws `samples` actions for every observation, every step
    selection   follow: the first sample (the policy's own draw); a turn: the sample whose
                steering is at the command's quantile among them (`QUANTILES`: left 1/6,
                straight 1/2, right 5/6, the middles of the lowest, middle and highest thirds;
                CARLA steers right with positive values), at the rank `Guidance.ranks` gives:
                "mirrored" (default) takes rank floor(q (N - 1) + 1/2) for q <= 1/2 and its
                mirror N - 1 - rank(1 - q) above, so left and right sit equally far from their
                ends (4th-lowest and 4th-highest of 16); "half-even", the rule as first
                measured, took round(q (N - 1)) with Python's halves to even (3rd-lowest left,
                4th-highest right)

This is this project's rule, chosen before any evaluation: the samples are not reweighted
and the sampler is not guided; a mode holding at least a third of the samples on its side is
the one taken. A deterministic policy's samples are all one action, so a command cannot
change it: MSE-BC under commands drives exactly as without them. The look-ahead of 20 m is
this project's choice too (the expert starts its turn look-ahead 7.5 m before a turn; the
probe's window opens 8 m before the entry).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from fractions import Fraction

import numpy as np
import torch

from d2bc.envs.driving.junctions import crossings, turn_kind
from d2bc.envs.driving.routes import Route
from d2bc.envs.driving.town import Town
from d2bc.errors import D2BCError
from d2bc.evaluate.runner import Decide, policy_decider
from d2bc.policies import Policy

# Exact fractions: in floats 1 - 5/6 is not 1/6, and a rank on a half would tip either way.
QUANTILES = {"left": Fraction(1, 6), "straight": Fraction(1, 2), "right": Fraction(5, 6)}
COMMANDS = ("follow", *QUANTILES)
RANKS = ("mirrored", "half-even")


def quantile_rank(q: Fraction, n: int, ranks: str = "mirrored") -> int:
    """The 0-based rank among `n` sorted samples that quantile `q` takes under rule `ranks`."""
    if ranks == "half-even":
        return round(q * (n - 1))
    if q > 0.5:
        return n - 1 - quantile_rank(1 - q, n)
    return math.floor(q * (n - 1) + Fraction(1, 2))


@dataclass(frozen=True)
class Guidance:
    """How commands steer a sampling policy (its fields go into the results' fingerprint)."""

    samples: int = 16
    lookahead_m: float = 20.0
    ranks: str = "mirrored"  # or "half-even", the first measurement's rule (see the module)

    def __post_init__(self) -> None:
        if self.ranks not in RANKS:
            raise D2BCError(f"guidance ranks {self.ranks!r}: expected one of {RANKS}")
        if self.samples < 1:
            raise D2BCError(f"guidance samples {self.samples}: expected at least 1")


@dataclass(frozen=True)
class RouteJunction:
    """One junction the route crosses: route indices of its last point before and first after."""

    entry: int
    exit: int
    kind: str  # left | straight | right


def route_junctions(town: Town, route: Route) -> list[RouteJunction]:
    """The junctions along `route`, in order (one that the route starts or ends in is left out:
    it has no manoeuvre)."""
    inside = town.lanes.junction[np.asarray(route.nodes)]
    return [
        RouteJunction(t - 1, end + 1, turn_kind(float(route.yaw[t - 1]), float(route.yaw[end + 1])))
        for t, end in crossings(inside)
    ]


def command_at(route: Route, junctions: list[RouteJunction], index: int, lookahead_m: float) -> str:
    """The command at route point `index`: the next junction's manoeuvre once its entry is
    within `lookahead_m` (and until its exit), else "follow"."""
    here = route.cumulative[index]
    for j in junctions:
        if j.exit <= index:
            continue
        return j.kind if route.cumulative[j.entry] - here <= lookahead_m else "follow"
    return "follow"


def command_labeller(town: Town, lookahead_m: float):
    """`env -> its current command`, for the closed-loop probe's `label` (a driving env on a
    route; the route's junctions are found once per route)."""
    cache: dict[int, tuple[Route, list[RouteJunction]]] = {}

    def label(env) -> str:
        if id(env.route) not in cache:
            cache[id(env.route)] = (env.route, route_junctions(town, env.route))
        route, junctions = cache[id(env.route)]
        return command_at(route, junctions, env.route_index, lookahead_m)

    return label


def select(actions: np.ndarray, commands: list[str], ranks: str = "mirrored") -> np.ndarray:
    """(B, N, action_dim) samples -> (B, action_dim): per row, the sample its command picks."""
    chosen = actions[:, 0].copy()
    for row, command in enumerate(commands):
        if command == "follow":
            continue
        steer = actions[row, :, 0]
        rank = quantile_rank(QUANTILES[command], len(steer), ranks)
        chosen[row] = actions[row, int(np.argsort(steer, kind="stable")[rank])]
    return chosen


def command_decider(
    policy: Policy, seed: int, rows: int, envs, guidance: Guidance, town: Town
) -> tuple[Decide, list[str]]:
    """A `decide` over `envs` (a `DrivingVectorEnv` driving routes) that acts on each
    environment's current command; also the list it appends every step's commands to (for
    the record: how often each command was active). Padding rows, as in `policy_decider`,
    keep each environment's noise independent of how many others still run."""
    generator = torch.Generator(device=policy.device).manual_seed(seed)
    command_of = command_labeller(town, guidance.lookahead_m)
    seen: list[str] = []
    # One action per observation: a command cannot pick among samples. The unguided decider
    # then gives the same bits (it evaluates each distinct observation once).
    unguided = policy_decider(policy, seed, rows) if policy.deterministic else None

    def decide(obs: np.ndarray) -> np.ndarray:
        commands = [command_of(env) for env in envs.envs]
        seen.extend(commands)
        if unguided is not None:
            return unguided(obs)
        batch = torch.from_numpy(np.ascontiguousarray(obs)).to(policy.device)
        if rows > len(batch):
            batch = torch.cat([batch, batch[:1].expand(rows - len(batch), *batch.shape[1:])])
        actions = policy.act(batch, guidance.samples, generator)[: len(obs)].float().cpu().numpy()
        return select(actions, commands, guidance.ranks)

    return decide, seen
