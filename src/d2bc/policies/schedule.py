"""Linear-beta DDPM schedule with ancestral (DDPM) and deterministic (DDIM) reverse steps.

Indices are 0-based (`i = 0` is the paper's t = 1), as in diffusers, which the tests use as
an oracle. A sampling call is a table of per-step update coefficients (`reverse_steps`), which
the PyTorch loop and the compiled CPU loop both apply.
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
        }.items():
            self.register_buffer(name, value.float(), persistent=False)
        self._float64 = (betas, alphas, alpha_bar)  # CPU, for `reverse_steps`
        self._reverse: dict[tuple, tuple[list[int], torch.Tensor]] = {}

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

    def ddim_timesteps(self, num_inference_steps: int) -> list[int]:
        """Evenly spaced ("leading") indices, largest first, as diffusers' DDIMScheduler."""
        ratio = self.num_steps // num_inference_steps
        return [i * ratio for i in reversed(range(num_inference_steps))]

    def reverse_steps(self, config: DiffusionConfig) -> tuple[list[int], torch.Tensor]:
        """The steps of one sampling call: each one's index i (the network's time input) and its
        update x <- a (x - b eps) + c eps + d z as a row (a, b, c, d) of a (steps, 4) tensor.

        DDPM (ancestral, variance beta_i, no clipping): a = 1 / sqrt(alpha_i),
        b = beta_i / sqrt(1 - abar_i), c = 0, d = sqrt(beta_i), and d = 0 at i = 0. DDIM
        (eta = 0) from i to the next index p (p = -1: abar = 1): a = sqrt(abar_p / abar_i),
        b = sqrt(1 - abar_i), c = sqrt(1 - abar_p), d = 0. Diffusion-X appends `extra_steps`
        noise-free DDPM steps at i = 0. One form for every sampler keeps the sampling loop, in
        PyTorch or compiled, free of branches. The coefficients are formed in float64, once
        per sampler setting (about 200 us, a tenth of a sampling call).
        """
        key = (config.sampler, config.ddim_steps, config.extra_steps)
        if key not in self._reverse:
            self._reverse[key] = self._reverse_steps(config)
        indices, rows = self._reverse[key]
        return list(indices), rows

    def _reverse_steps(self, config: DiffusionConfig) -> tuple[list[int], torch.Tensor]:
        betas, alphas, alpha_bar = self._float64

        def ddpm(i: int) -> tuple:
            noise = betas[i].sqrt() if i > 0 else 0.0
            return alphas[i].rsqrt(), betas[i] / (1 - alpha_bar[i]).sqrt(), 0.0, noise

        if config.sampler == "ddim":
            indices = self.ddim_timesteps(config.ddim_steps or self.num_steps)
            nexts = [*(alpha_bar[i] for i in indices[1:]), torch.tensor(1.0, dtype=torch.float64)]
            rows = [((p / alpha_bar[i]).sqrt(), (1 - alpha_bar[i]).sqrt(), (1 - p).sqrt(), 0.0)
                    for i, p in zip(indices, nexts, strict=True)]  # fmt: skip
        else:
            indices = list(reversed(range(self.num_steps)))
            rows = [ddpm(i) for i in indices]
        indices += [0] * config.extra_steps
        rows += [ddpm(0)] * config.extra_steps
        return indices, torch.tensor([[float(v) for v in row] for row in rows]).float()

    @staticmethod
    def reverse_step(
        sample: torch.Tensor, eps: torch.Tensor, row: torch.Tensor, noise: torch.Tensor
    ) -> torch.Tensor:
        """One update of `reverse_steps`: a (x - b eps) + c eps + d z."""
        a, b, c, d = row
        return a * (sample - b * eps) + c * eps + d * noise
