"""A conditional bimodal toy task: MSE-BC regresses to the mean, diffusion keeps both modes."""

from __future__ import annotations

import pytest
import torch

from conftest import tiny_policy_config
from d2bc.policies import build_policy

MODES = {0: 0.8, 1: 0.4}  # image class -> the two valid actions are +m and -m


def toy_batch(n: int, g: torch.Generator) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    cls = torch.randint(0, 2, (n,), generator=g)
    obs = torch.full((n, 2, 16, 16), 40, dtype=torch.uint8)
    obs[cls == 1] = 210
    obs = (obs.int() + torch.randint(-30, 30, obs.shape, generator=g)).clamp(0, 255).to(torch.uint8)
    sign = torch.randint(0, 2, (n,), generator=g) * 2 - 1
    magnitude = torch.tensor([MODES[0], MODES[1]])[cls]
    return {"obs": obs, "action": (sign * magnitude)[:, None]}, cls


def train_toy(kind: str, steps: int = 700, alpha: float = 0.3):
    torch.manual_seed(0)
    policy = build_policy(tiny_policy_config(kind, num_steps=20))
    opt = torch.optim.Adam(policy.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(0)
    for _ in range(steps):
        batch, _ = toy_batch(64, g)
        loss = policy.loss(batch, alpha)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return policy


@pytest.fixture(scope="module")
def eval_obs():
    batch, cls = toy_batch(8, torch.Generator().manual_seed(123))
    return batch["obs"], cls


def test_mse_bc_predicts_near_the_mean(eval_obs):
    obs, _ = eval_obs
    actions = train_toy("mse_bc").act(obs, 1)
    assert actions.abs().max() < 0.25


@pytest.mark.parametrize("kind", ["diffusion_bc", "diffusion_2bc"])
def test_diffusion_covers_both_modes(kind, eval_obs):
    obs, cls = eval_obs
    policy = train_toy(kind)
    actions = policy.act(obs, 200, torch.Generator().manual_seed(0))[..., 0]
    for i in range(len(obs)):
        m = MODES[int(cls[i])]
        near_plus = ((actions[i] - m).abs() < 0.2).float().mean()
        near_minus = ((actions[i] + m).abs() < 0.2).float().mean()
        assert near_plus >= 0.35, (i, near_plus.item())
        assert near_minus >= 0.35, (i, near_minus.item())
