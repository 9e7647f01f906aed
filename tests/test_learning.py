"""A conditional bimodal toy task: MSE-BC regresses to the mean, diffusion and flow matching
keep both modes."""

from __future__ import annotations

import contextlib
import functools
from dataclasses import replace

import pytest
import torch

from conftest import tiny_policy_config
from d2bc.policies import FlowConfig, build_policy

MODES = {0: 0.8, 1: 0.4}  # image class -> the two valid actions are +m and -m


def toy_batch(n: int, g: torch.Generator) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
    cls = torch.randint(0, 2, (n,), generator=g)
    obs = torch.full((n, 2, 16, 16), 40, dtype=torch.uint8)
    obs[cls == 1] = 210
    obs = (obs.int() + torch.randint(-30, 30, obs.shape, generator=g)).clamp(0, 255).to(torch.uint8)
    sign = torch.randint(0, 2, (n,), generator=g) * 2 - 1
    magnitude = torch.tensor([MODES[0], MODES[1]])[cls]
    return {"obs": obs, "action": (sign * magnitude)[:, None]}, cls


@contextlib.contextmanager
def one_thread():
    """The toy's arithmetic on one thread, as in `make test`'s workers, so that a run of this
    file alone trains the same models (the thread count changes float reductions)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(before)


# 1,000 steps: at 700 the margins were thin enough that an AVX-512 CPU left Diffusion-2BC's
# in-mode share at 79.0-79.5%, under the 80% bar; at 1,000 its smallest share there is 91.5%.
@functools.cache
def train_toy(kind: str, steps: int = 1000, alpha: float = 0.3):
    torch.manual_seed(0)
    # fp32 at inference too: the test is of what was learnt, not of bf16 encoders (`auto`).
    policy = build_policy(
        replace(tiny_policy_config(kind, num_steps=20), inference_precision="fp32")
    )
    opt = torch.optim.Adam(policy.parameters(), lr=2e-3)
    g = torch.Generator().manual_seed(0)
    with one_thread():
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
    with one_thread():
        actions = train_toy("mse_bc").act(obs, 1)
    assert actions.abs().max() < 0.25


@pytest.mark.parametrize(
    ("kind", "sampler"),
    [
        ("diffusion_bc", None),
        ("diffusion_2bc", None),
        ("flow_bc", None),  # 10 Euler steps
        ("flow_bc", ("midpoint", 5)),  # as many network passes as 10 Euler steps
        ("flow_2bc", None),
    ],
)
def test_generative_policies_cover_both_modes(kind, sampler, eval_obs):
    obs, cls = eval_obs
    policy = train_toy(kind)
    own = policy.config.flow
    if sampler:  # the cached policy, sampled another way (restored after)
        policy.config.flow = FlowConfig(steps=sampler[1], solver=sampler[0])
    try:
        with one_thread():
            actions = policy.act(obs, 200, torch.Generator().manual_seed(0))[..., 0]
    finally:
        policy.config.flow = own
    for i in range(len(obs)):
        m = MODES[int(cls[i])]
        near_plus = ((actions[i] - m).abs() < 0.2).float().mean()
        near_minus = ((actions[i] + m).abs() < 0.2).float().mean()
        # Both modes kept (a one-mode policy leaves one near 0), and little mass between
        # them (an averaging one puts it near 0); the balance is the model's learnt weight.
        assert near_plus >= 0.3, (i, near_plus.item())
        assert near_minus >= 0.3, (i, near_minus.item())
        assert near_plus + near_minus >= 0.8, (i, (near_plus + near_minus).item())
