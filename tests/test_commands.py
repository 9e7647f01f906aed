"""Command-guided mode selection: the route's commands, the selection rule, its wiring into
a rollout, and `d2bc guide` end to end at test size."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from d2bc.envs.driving.routes import Route
from d2bc.errors import D2BCError
from d2bc.evaluate.commands import (
    QUANTILES,
    Guidance,
    command_at,
    command_decider,
    command_labeller,
    quantile_rank,
    route_junctions,
    select,
)


def _route_with_a_left_turn():
    """20 points 1 m apart heading east (yaw 0), a junction at points 8-11 where the route
    turns to heading north (CARLA's y points south: yaw -90 deg is a left turn)."""
    yaw = np.array([0.0] * 10 + [-math.pi / 2] * 10)
    xy = np.cumsum(np.stack([np.cos(yaw), np.sin(yaw)], 1), axis=0)
    junction = np.zeros(20, bool)
    junction[8:12] = True
    town = SimpleNamespace(lanes=SimpleNamespace(junction=junction))
    return town, Route("T", list(range(20)), xy, yaw)


def test_a_route_gives_its_junctions_manoeuvre_within_the_look_ahead_only():
    town, route = _route_with_a_left_turn()
    junctions = route_junctions(town, route)
    assert [(j.entry, j.exit, j.kind) for j in junctions] == [(7, 12, "left")]
    commands = [command_at(route, junctions, i, lookahead_m=3.0) for i in range(20)]
    assert commands[:4] == ["follow"] * 4  # the entry (point 7) is more than 3 m ahead
    assert commands[4:12] == ["left"] * 8  # within 3 m of the entry, and inside
    assert commands[12:] == ["follow"] * 8  # past the exit


def test_the_labeller_names_each_cars_current_command():
    town, route = _route_with_a_left_turn()
    label = command_labeller(town, lookahead_m=3.0)
    assert [label(SimpleNamespace(route=route, route_index=i)) for i in (0, 5, 12)] == [
        "follow", "left", "follow"
    ]  # fmt: skip


def test_selection_takes_the_commands_quantile_of_the_steering_samples():
    steer = np.array([0.9, -0.8, 0.1, -0.7, 0.8, 0.0, -0.6])  # three modes, unsorted
    actions = np.stack([steer, np.linspace(0, 1, 7)], -1)[None].repeat(4, 0)
    chosen = select(actions, ["follow", "left", "straight", "right"])
    assert chosen[0, 0] == 0.9  # follow: the first sample, the policy's own draw
    assert chosen[1, 0] == -0.7  # left: the 1/6 quantile (rank 1 of 0-6)
    assert chosen[2, 0] == 0.0  # straight: the median
    assert chosen[3, 0] == 0.8  # right: the 5/6 quantile
    np.testing.assert_array_equal(chosen[:, 1], np.linspace(0, 1, 7)[[0, 3, 5, 4]])  # whole rows


@pytest.mark.parametrize("n", [1, 2, 7, 15, 16, 17, 64])
def test_mirrored_ranks_put_left_and_right_equally_far_from_their_ends(n):
    left, right = (quantile_rank(QUANTILES[c], n) for c in ("left", "right"))
    assert left == n - 1 - right
    assert 0 <= left <= quantile_rank(QUANTILES["straight"], n) <= right <= n - 1


def test_the_first_measurements_rule_is_kept_and_is_asymmetric_at_16_samples():
    assert [quantile_rank(QUANTILES[c], 16) for c in QUANTILES] == [3, 8, 12]
    assert [quantile_rank(QUANTILES[c], 16, "half-even") for c in QUANTILES] == [2, 8, 12]
    steer = np.linspace(-1, 1, 16)[::-1].copy()  # sorted descending: ranks are not indices
    actions = np.stack([steer, steer], -1)[None].repeat(2, 0)
    mirrored = select(actions, ["left", "right"])[:, 0]
    np.testing.assert_allclose(mirrored, [-1 + 3 * 2 / 15, 1 - 3 * 2 / 15])
    assert select(actions, ["left"], "half-even")[0, 0] == -1 + 2 * 2 / 15


def test_guidance_refuses_an_unknown_rank_rule_and_too_few_samples():
    with pytest.raises(D2BCError, match="ranks 'nearest'"):
        Guidance(ranks="nearest")
    with pytest.raises(D2BCError, match="samples 0"):
        Guidance(samples=0)


class _TwoModePolicy:
    """Samples steering -0.5 or +0.5 at random: a policy with two modes everywhere."""

    deterministic = False
    device = torch.device("cpu")

    def act(self, obs, num_samples, generator):
        signs = torch.randint(0, 2, (len(obs), num_samples), generator=generator) * 2 - 1
        return torch.stack([0.5 * signs, torch.full_like(signs, 0.4)], -1).float()


def test_the_decider_steers_each_environment_by_its_own_command():
    town, route = _route_with_a_left_turn()
    envs = SimpleNamespace(envs=[SimpleNamespace(route=route, route_index=i) for i in (0, 6)])
    decide, seen = command_decider(_TwoModePolicy(), 0, 2, envs, Guidance(16, 3.0), town)
    for _ in range(5):
        actions = decide(np.zeros((2, 1, 4, 4), np.uint8))
        assert actions[1, 0] == -0.5  # under "left": the left mode, every step
    assert seen[:2] == ["follow", "left"]
