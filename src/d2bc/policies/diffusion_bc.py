"""Diffusion-BC: encoder features condition a Transformer that predicts the action noise."""

from __future__ import annotations

import torch

from d2bc.policies.auxiliary import AuxiliaryRegression
from d2bc.policies.base import LossTerms, Policy
from d2bc.policies.config import PolicyConfig
from d2bc.policies.denoiser import TransformerDenoiser
from d2bc.policies.mse_bc import regression_loss
from d2bc.policies.normalizer import ActionNormalizer
from d2bc.policies.registry import register_policy
from d2bc.policies.schedule import NoiseSchedule


def repeat_draws(
    features: torch.Tensor, target: torch.Tensor, draws: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Each observation's features and target `draws` times (`diffusion.noise_draws`): the
    encoder ran once, the generative loss averages over that many noise draws."""
    return (features.repeat(draws, 1), target.repeat(draws, 1)) if draws > 1 else (features, target)


@register_policy
class DiffusionBCPolicy(Policy):
    kind, name = "diffusion_bc", "Diffusion-BC"
    # d2bc 0.1 drew each step's noise on its own and ran a NumPy step on CPUs.
    sampling = "noise in one draw per call; compiled chain on CPUs"
    sampler_family = "diffusion"
    generative_term = "dbc"

    def __init__(self, config: PolicyConfig, normalizer: ActionNormalizer | None = None) -> None:
        super().__init__(config, normalizer)
        self.denoiser = TransformerDenoiser(config)
        self.schedule = NoiseSchedule(config.diffusion)

    def diffusion_loss(self, features: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """L_DBC: a timestep and a noise vector drawn independently per sample (and per draw,
        with `noise_draws` > 1: the mean over draws, an unbiased estimate of the same loss).
        """
        features, target = repeat_draws(features, target, self.config.diffusion.noise_draws)
        batch = target.shape[0]
        index = torch.randint(0, self.schedule.num_steps, (batch,), device=target.device)
        noise = torch.randn_like(target)
        noisy = self.schedule.add_noise(target, noise, index)
        p_drop = self.config.diffusion.context_dropout
        drop = torch.rand(batch, device=target.device) < p_drop if p_drop > 0 else None
        predicted = self.denoiser(features, noisy, self.schedule.time_input(index), drop)
        return regression_loss(predicted, noise)

    generative_loss = diffusion_loss  # what the 2BC head's `AuxiliaryRegression` weighs

    def loss_from_features(
        self, features: torch.Tensor, target: torch.Tensor, alpha: float
    ) -> LossTerms:
        dbc = self.diffusion_loss(features, target)
        return {"loss": dbc, "dbc": dbc}

    def sample_from_features(
        self, features: torch.Tensor, num_samples: int, generator: torch.Generator | None
    ) -> torch.Tensor:
        """Reverse diffusion from a_T ~ N(0, I); DDPM (variance beta_t) or DDIM, then M extra
        noise-free steps at t = 1 (Diffusion-X), as `NoiseSchedule.reverse_steps` tabulates.
        The observation token is computed once, and all the noise is drawn up front.
        """
        cfg = self.config.diffusion
        schedule, denoiser = self.schedule, self.denoiser
        obs_token = denoiser.observation_token(features).repeat_interleave(num_samples, 0)
        guided = cfg.guidance_weight > 0
        if guided:
            drop_all = torch.ones(features.shape[0], dtype=torch.bool, device=features.device)
            unconditional = denoiser.observation_token(features, drop_all)
            obs_token = torch.cat([obs_token, unconditional.repeat_interleave(num_samples, 0)])

        indices, coefficients = schedule.reverse_steps(cfg)
        time_input = schedule.time_input(torch.tensor(indices, device=features.device))
        shape = (features.shape[0] * num_samples, self.config.action_dim)
        sample = torch.randn(shape, generator=generator, device=features.device)
        # Every step's z in one draw, zero for the noise-free steps (rows found on the CPU,
        # so that a GPU call never waits on a boolean mask).
        noisy = torch.nonzero(coefficients[:, 3]).flatten()
        noise = torch.zeros((len(indices), *shape), device=features.device)
        noise[noisy.to(features.device)] = torch.randn(
            (len(noisy), *shape), generator=generator, device=features.device
        )
        sample = denoiser.reverse_process(
            sample,
            noise,
            time_input,
            obs_token,
            coefficients.to(features.device),
            cfg.guidance_weight if guided else 0.0,
        )
        return sample.view(features.shape[0], num_samples, -1)


@register_policy
class Diffusion2BCPolicy(AuxiliaryRegression, DiffusionBCPolicy):
    """Diffusion-BC plus an auxiliary regression head trained with weight alpha (the paper's
    method): L = alpha L_MSE + (1 - alpha) L_DBC, the head used in training only."""

    kind, name = "diffusion_2bc", "Diffusion-2BC"
