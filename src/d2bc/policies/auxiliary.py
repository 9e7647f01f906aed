"""The 2BC recipe, for any generative policy: an auxiliary regression head on the shared
encoder's features, trained with weight alpha beside the generative loss.

    L = alpha L_MSE + (1 - alpha) L_gen

The head shapes the encoder during training only: `act` never runs it and the saved inference
artefact leaves it out. Diffusion-2BC is this on Diffusion-BC (L_gen = L_DBC); Flow-2BC on
Flow-BC (L_gen the flow-matching loss).

    @register_policy
    class My2BCPolicy(AuxiliaryRegression, MyGenerativePolicy):
        kind, name = "my_2bc", "My-2BC"

The generative policy provides `generative_loss(features, target)` and names its term in
`generative_term` (the loss logs show it).
"""

from __future__ import annotations

import torch

from d2bc.policies.base import LossTerms
from d2bc.policies.config import PolicyConfig
from d2bc.policies.encoder import mlp
from d2bc.policies.mse_bc import regression_loss
from d2bc.policies.normalizer import ActionNormalizer


class AuxiliaryRegression:
    """Mixin before a generative `Policy` subclass in the bases (see the module docstring)."""

    uses_alpha = True
    generative_term: str

    @classmethod
    def build(cls, config: PolicyConfig, normalizer: ActionNormalizer | None, for_inference: bool):
        return cls(config, normalizer, with_aux_head=not for_inference)

    def __init__(
        self,
        config: PolicyConfig,
        normalizer: ActionNormalizer | None = None,
        with_aux_head: bool = True,
    ) -> None:
        super().__init__(config, normalizer)  # type: ignore[call-arg]
        self.aux_head = (
            mlp(
                [config.feature_dim, *config.aux_hidden, config.action_dim],
                batch_norm=True,
                dropout=config.aux_dropout,
            )
            if with_aux_head
            else None
        )

    def loss_from_features(
        self, features: torch.Tensor, target: torch.Tensor, alpha: float
    ) -> LossTerms:
        if self.aux_head is None:
            name = type(self).name  # type: ignore[attr-defined]
            raise RuntimeError(f"this {name} policy was loaded for inference (no aux head)")
        generative = self.generative_loss(features, target)  # type: ignore[attr-defined]
        mse = regression_loss(self.aux_head(features), target)
        loss = alpha * mse + (1.0 - alpha) * generative
        return {"loss": loss, "mse": mse, self.generative_term: generative}

    def inference_state_dict(self) -> dict[str, torch.Tensor]:
        state = super().inference_state_dict()  # type: ignore[misc]
        return {k: v for k, v in state.items() if not k.startswith("aux_head.")}
