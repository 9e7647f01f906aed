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


def _row(ours, index, **sampler):
    """The reverse_steps row of the step at `index` (its first occurrence)."""
    indices, rows = ours.reverse_steps(DiffusionConfig(num_steps=T, **sampler))
    return rows[indices.index(index)]


@pytest.mark.parametrize("index", [0, 1, 7, T - 1])
def test_ddpm_reverse_step_matches(ours, index):
    ref = oracle_ddpm()
    g = torch.Generator().manual_seed(index)
    sample = torch.randn(32, 2, generator=g)
    eps = torch.randn(32, 2, generator=g)
    out = ref.step(eps, index, sample, generator=torch.Generator().manual_seed(99)).prev_sample
    # diffusers draws its noise with torch.randn(shape, generator) on the CPU.
    z = torch.randn(sample.shape, generator=torch.Generator().manual_seed(99))
    step = ours.reverse_step(sample, eps, _row(ours, index), z)
    torch.testing.assert_close(step, out, atol=1e-5, rtol=1e-5)


def test_reverse_steps_tabulate_the_chain(ours):
    """DDPM runs T..1 with noise on every step but the last; Diffusion-X appends noise-free
    copies of the last step; rows are cached per sampler setting, not shared across them."""
    indices, rows = ours.reverse_steps(DiffusionConfig(num_steps=T, extra_steps=3))
    assert indices == [*reversed(range(T)), 0, 0, 0]
    assert (rows[: T - 1, 3] > 0).all() and (rows[T - 1 :, 3] == 0).all()
    torch.testing.assert_close(rows[T:], rows[T - 1 : T].expand(3, 4))
    ddim_indices, ddim_rows = ours.reverse_steps(DiffusionConfig(num_steps=T, sampler="ddim"))
    assert ddim_indices == list(reversed(range(T))) and (ddim_rows[:, 3] == 0).all()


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
    indices, rows = ours.reverse_steps(
        DiffusionConfig(num_steps=T, sampler="ddim", ddim_steps=steps)
    )
    assert indices == ref.timesteps.tolist()
    g = torch.Generator().manual_seed(steps)
    a_ref = a_ours = torch.randn(16, 2, generator=g)
    for t, row in zip(indices, rows, strict=True):
        eps = torch.sin(a_ours * (t + 1))  # any deterministic stand-in for the network
        a_ref = ref.step(torch.sin(a_ref * (t + 1)), t, a_ref, eta=0.0).prev_sample
        a_ours = ours.reverse_step(a_ours, eps, row, torch.zeros_like(a_ours))
        torch.testing.assert_close(a_ours, a_ref, atol=1e-5, rtol=0)


def test_double_counted_beta1_quirk():
    plain = NoiseSchedule(DiffusionConfig(num_steps=T))
    quirk = NoiseSchedule(DiffusionConfig(num_steps=T, double_count_beta1=True))
    torch.testing.assert_close(quirk.alpha_bar, plain.alpha_bar * (1 - 1e-4))


def test_time_input_is_t_over_T(ours):
    torch.testing.assert_close(
        ours.time_input(torch.tensor([0, T - 1])), torch.tensor([[1 / T], [1.0]])
    )
