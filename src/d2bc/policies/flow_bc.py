"""Flow-BC and Flow-2BC: the diffusion policies' encoder and token Transformer as a conditional
flow-matching (rectified flow) action head. Beyond the paper, and opt-in: the paper's
experiments train them only where a preset names them.

Training draws s ~ U(0, 1) and eps ~ N(0, I) per sample, forms the straight path
x_s = (1 - s) a + s eps between the action a and the noise, and regresses the network's
output on its velocity dx/ds = eps - a (Liu et al. 2022; Lipman et al. 2023). Sampling
integrates dx/ds backwards from s = 1 to 0 in `policy.flow.steps` equal steps (Euler, or the
explicit midpoint rule at two network passes per step). The network is `TransformerDenoiser`
with s in its time input, so an Euler step x <- x - h v has the reverse-chain form of
`NoiseSchedule.reverse_steps` (a, b, c, d) = (1, h, 0, 0): it runs in the compiled CPU chain.
The midpoint rule runs the compiled step once per pass from a Python loop.
"""

from __future__ import annotations

import torch

from d2bc.errors import D2BCError
from d2bc.policies.auxiliary import AuxiliaryRegression
from d2bc.policies.base import LossTerms, Policy
from d2bc.policies.config import PolicyConfig
from d2bc.policies.denoiser import TransformerDenoiser
from d2bc.policies.diffusion_bc import repeat_draws
from d2bc.policies.mse_bc import regression_loss
from d2bc.policies.normalizer import ActionNormalizer
from d2bc.policies.registry import register_policy


def euler_steps(steps: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The times s_k = 1 - k/steps of an Euler integration from 1 to 0, shape (steps, 1), and
    each step as a reverse-chain row (1, 1/steps, 0, 0), shape (steps, 4)."""
    times = 1.0 - torch.arange(steps, dtype=torch.float64) / steps
    rows = torch.zeros((steps, 4), dtype=torch.float64)
    rows[:, 0], rows[:, 1] = 1.0, 1.0 / steps
    return times.float().reshape(-1, 1), rows.float()


@register_policy
class FlowBCPolicy(Policy):
    kind, name = "flow_bc", "Flow-BC"
    sampling = "flow: initial noise in one draw per call; Euler in the compiled chain on CPUs"
    sampler_family = "flow"
    generative_term = "fm"
    opt_in = True

    def __init__(self, config: PolicyConfig, normalizer: ActionNormalizer | None = None) -> None:
        super().__init__(config, normalizer)
        d = config.diffusion
        if d.context_dropout > 0 or d.guidance_weight > 0:
            raise D2BCError(
                f"policy.kind = {config.kind!r}: flow policies take no classifier-free guidance "
                f"(policy.diffusion.context_dropout = {d.context_dropout}, guidance_weight = "
                f"{d.guidance_weight}): expected 0 and 0"
            )
        self.denoiser = TransformerDenoiser(config)

    def generative_loss(self, features: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """The flow-matching loss: s and eps drawn independently per sample (and per draw,
        with `diffusion.noise_draws` > 1: the mean over draws)."""
        features, target = repeat_draws(features, target, self.config.diffusion.noise_draws)
        s = torch.rand((target.shape[0], 1), device=target.device)
        noise = torch.randn_like(target)
        path = (1.0 - s) * target + s * noise
        return regression_loss(self.denoiser(features, path, s), noise - target)

    def loss_from_features(
        self, features: torch.Tensor, target: torch.Tensor, alpha: float
    ) -> LossTerms:
        fm = self.generative_loss(features, target)
        return {"loss": fm, "fm": fm}

    def sample_from_features(
        self, features: torch.Tensor, num_samples: int, generator: torch.Generator | None
    ) -> torch.Tensor:
        cfg, denoiser, device = self.config.flow, self.denoiser, features.device
        obs_token = denoiser.observation_token(features).repeat_interleave(num_samples, 0)
        shape = (features.shape[0] * num_samples, self.config.action_dim)
        sample = torch.randn(shape, generator=generator, device=device)
        times, rows = euler_steps(cfg.steps)
        times = times.to(device)
        if cfg.solver == "euler":
            noise = torch.zeros((cfg.steps, *shape), device=device)
            sample = denoiser.reverse_process(sample, noise, times, obs_token, rows.to(device))
        else:  # midpoint: x <- x - h v(x - (h / 2) v(x, s), s - h / 2)
            h = 1.0 / cfg.steps
            half = torch.cat([times, times - h / 2], dim=1).reshape(-1, 1)
            tokens, position = denoiser.time_token(half), denoiser.action_position(half)
            for k in range(cfg.steps):
                v = denoiser.predict_noise(sample, tokens[2 * k], obs_token, position)
                middle = sample - (h / 2) * v
                sample = sample - h * denoiser.predict_noise(
                    middle, tokens[2 * k + 1], obs_token, position
                )
        return sample.view(features.shape[0], num_samples, -1)


@register_policy
class Flow2BCPolicy(AuxiliaryRegression, FlowBCPolicy):
    """Flow-BC plus Diffusion-2BC's auxiliary regression head, trained with weight alpha:
    L = alpha L_MSE + (1 - alpha) L_FM, the head used in training only."""

    kind, name = "flow_2bc", "Flow-2BC"
