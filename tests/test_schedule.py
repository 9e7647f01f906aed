"""The hand-written schedule against diffusers' DDPMScheduler / DDIMScheduler (test-only oracle)."""

from __future__ import annotations

import pytest
import torch

from d2bc.policies import DiffusionConfig
from d2bc.policies.schedule import NoiseSchedule

diffusers = pytest.importorskip("diffusers")

T = 20


def oracle_ddpm():
    return diffusers.DDPMScheduler(
        num_train_timesteps=T,
        beta_start=1e-4,
        beta_end=2e-2,
        beta_schedule="linear",
        variance_type="fixed_large",
        clip_sample=False,
        prediction_type="epsilon",
    )


@pytest.fixture
def ours():
    return NoiseSchedule(DiffusionConfig(num_steps=T, beta_start=1e-4, beta_end=2e-2))


def test_betas_and_alpha_bar_match(ours):
    ref = oracle_ddpm()
    torch.testing.assert_close(ours.betas, ref.betas.float(), atol=1e-7, rtol=0)
    torch.testing.assert_close(ours.alpha_bar, ref.alphas_cumprod.float(), atol=1e-6, rtol=0)


def test_forward_noising_matches(ours):
    ref = oracle_ddpm()
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(64, 2, generator=g)
    noise = torch.randn(64, 2, generator=g)
    index = torch.randint(0, T, (64,), generator=g)
    expected = ref.add_noise(x0, noise, index)
    torch.testing.assert_close(ours.add_noise(x0, noise, index), expected, atol=1e-5, rtol=0)


@pytest.mark.parametrize("index", [0, 1, 7, T - 1])
def test_ddpm_reverse_step_matches(ours, index):
    ref = oracle_ddpm()
    g = torch.Generator().manual_seed(index)
    sample = torch.randn(32, 2, generator=g)
    eps = torch.randn(32, 2, generator=g)
    out = ref.step(eps, index, sample, generator=torch.Generator().manual_seed(99)).prev_sample
    # diffusers draws its noise with torch.randn(shape, generator) on the CPU.
    z = torch.randn(sample.shape, generator=torch.Generator().manual_seed(99))
    torch.testing.assert_close(ours.ddpm_step(sample, eps, index, z), out, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("steps", [T, 5, 1])
def test_ddim_chain_matches(ours, steps):
    ref = diffusers.DDIMScheduler(
        num_train_timesteps=T,
        beta_start=1e-4,
        beta_end=2e-2,
        beta_schedule="linear",
        clip_sample=False,
        set_alpha_to_one=True,
        prediction_type="epsilon",
    )
    ref.set_timesteps(steps)
    assert ours.ddim_timesteps(steps) == ref.timesteps.tolist()
    g = torch.Generator().manual_seed(steps)
    a_ref = a_ours = torch.randn(16, 2, generator=g)
    indices = ours.ddim_timesteps(steps)
    for j, t in enumerate(indices):
        eps = torch.sin(a_ours * (t + 1))  # any deterministic stand-in for the network
        a_ref = ref.step(torch.sin(a_ref * (t + 1)), t, a_ref, eta=0.0).prev_sample
        prev = indices[j + 1] if j + 1 < len(indices) else -1
        a_ours = ours.ddim_step(a_ours, eps, t, prev)
        torch.testing.assert_close(a_ours, a_ref, atol=1e-5, rtol=0)


def test_double_counted_beta1_quirk():
    plain = NoiseSchedule(DiffusionConfig(num_steps=T))
    quirk = NoiseSchedule(DiffusionConfig(num_steps=T, double_count_beta1=True))
    torch.testing.assert_close(quirk.alpha_bar, plain.alpha_bar * (1 - 1e-4))


def test_time_input_is_t_over_T(ours):
    torch.testing.assert_close(
        ours.time_input(torch.tensor([0, T - 1])), torch.tensor([[1 / T], [1.0]])
    )
