"""MSE-BC: the deterministic baseline, encoder -> MLP 4608 -> 2304 -> 1024 -> 64 -> d_a."""

from __future__ import annotations

import torch

from d2bc.policies.base import LossTerms, Policy
from d2bc.policies.config import PolicyConfig
from d2bc.policies.encoder import mlp
from d2bc.policies.normalizer import ActionNormalizer
from d2bc.policies.registry import register_policy


def regression_loss(prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """B^-1 sum_i ||prediction_i - target_i||^2 (paper Algorithm 1)."""
    return (prediction - target).square().sum(dim=-1).mean()


@register_policy
class MSEBCPolicy(Policy):
    kind, name = "mse_bc", "MSE-BC"
    deterministic = True

    def __init__(self, config: PolicyConfig, normalizer: ActionNormalizer | None = None) -> None:
        super().__init__(config, normalizer)
        self.head = mlp([config.feature_dim, *config.mse_hidden, config.action_dim])

    def loss_from_features(
        self, features: torch.Tensor, target: torch.Tensor, alpha: float
    ) -> LossTerms:
        mse = regression_loss(self.head(features), target)
        return {"loss": mse, "mse": mse}

    def sample_from_features(
        self, features: torch.Tensor, num_samples: int, generator: torch.Generator | None
    ) -> torch.Tensor:
        return self.head(features).unsqueeze(1).expand(-1, num_samples, -1)
