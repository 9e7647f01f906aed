"""Linear-beta DDPM schedule with ancestral (DDPM) and deterministic (DDIM) reverse steps.

Indices are 0-based (`i = 0` is the paper's t = 1), as in diffusers, which the tests use as
an oracle. The coefficients are precomputed once; the reverse steps are a few tensor ops, which
keeps the 20-50 step inference loop cheap.
"""

from __future__ import annotations

import torch
from torch import nn

from d2bc.policies.config import DiffusionConfig


class NoiseSchedule(nn.Module):
    """beta_i linear from beta_start to beta_end over T steps; alpha_bar_i = prod_{s<=i} (1 - beta_s).

    `double_count_beta1` reproduces the reference code, whose alpha_bar includes (1 - beta_1)
    one extra time.
    """

    def __init__(self, config: DiffusionConfig) -> None:
        super().__init__()
        steps = config.num_steps
        betas = torch.linspace(config.beta_start, config.beta_end, steps, dtype=torch.float64)
        alphas = 1.0 - betas
        alpha_bar = torch.cumprod(alphas, dim=0)
        if config.double_count_beta1:
            alpha_bar = alpha_bar * alphas[0]
        self.num_steps = steps
        for name, value in {
            "betas": betas,
            "alphas": alphas,
            "alpha_bar": alpha_bar,
            "sqrt_alpha_bar": alpha_bar.sqrt(),
            "sqrt_one_minus_alpha_bar": (1.0 - alpha_bar).sqrt(),
            "inv_sqrt_alpha": alphas.rsqrt(),
            "eps_coef": betas / (1.0 - alpha_bar).sqrt(),
            "sigma": betas.sqrt(),
        }.items():
            self.register_buffer(name, value.float(), persistent=False)

    def time_input(self, index: torch.Tensor) -> torch.Tensor:
        """The network's time input t/T for 0-based index i (t = i + 1), shape (N, 1)."""
        return ((index.float() + 1.0) / self.num_steps).reshape(-1, 1)

    def add_noise(
        self, action: torch.Tensor, noise: torch.Tensor, index: torch.Tensor
    ) -> torch.Tensor:
        """Forward process: a_t = sqrt(abar_t) a_0 + sqrt(1 - abar_t) eps, per-sample index."""
        return (
            self.sqrt_alpha_bar[index, None] * action
            + self.sqrt_one_minus_alpha_bar[index, None] * noise
        )

    def ddpm_step(
        self, sample: torch.Tensor, eps: torch.Tensor, index: int, noise: torch.Tensor | None
    ) -> torch.Tensor:
        """a <- (a - eps beta_t / sqrt(1 - abar_t)) / sqrt(alpha_t) + sqrt(beta_t) z (no clipping).

        `noise` is z; pass None (or use index 0) for the final, noise-free step.
        """
        mean = (sample - self.eps_coef[index] * eps) * self.inv_sqrt_alpha[index]
        if noise is None or index == 0:
            return mean
        return mean + self.sigma[index] * noise

    def ddim_timesteps(self, num_inference_steps: int) -> list[int]:
        """Evenly spaced ("leading") indices, largest first, as diffusers' DDIMScheduler."""
        ratio = self.num_steps // num_inference_steps
        return [i * ratio for i in reversed(range(num_inference_steps))]

    def ddim_step(
        self, sample: torch.Tensor, eps: torch.Tensor, index: int, prev_index: int
    ) -> torch.Tensor:
        """Deterministic DDIM update (eta = 0) from index to prev_index (-1 means alpha_bar = 1)."""
        abar = self.alpha_bar[index]
        abar_prev = self.alpha_bar[prev_index] if prev_index >= 0 else abar.new_tensor(1.0)
        x0 = (sample - (1.0 - abar).sqrt() * eps) / abar.sqrt()
        return abar_prev.sqrt() * x0 + (1.0 - abar_prev).sqrt() * eps
