"""The method: one shared visual encoder and three policies (MSE-BC, Diffusion-BC, Diffusion-2BC)."""

from __future__ import annotations

from d2bc.errors import D2BCError
from d2bc.policies.alpha import ALPHA_SCHEDULES, AlphaSchedule
from d2bc.policies.base import Policy
from d2bc.policies.config import POLICY_KINDS, DiffusionConfig, PolicyConfig
from d2bc.policies.diffusion_bc import Diffusion2BCPolicy, DiffusionBCPolicy
from d2bc.policies.io import load_policy, save_policy
from d2bc.policies.mse_bc import MSEBCPolicy
from d2bc.policies.normalizer import ActionNormalizer

POLICIES: dict[str, type[Policy]] = {
    cls.kind: cls for cls in (MSEBCPolicy, DiffusionBCPolicy, Diffusion2BCPolicy)
}


def build_policy(
    config: PolicyConfig,
    normalizer: ActionNormalizer | None = None,
    for_inference: bool = False,
) -> Policy:
    """A fresh policy of `config.kind`; `for_inference` drops training-only parts."""
    if config.kind not in POLICIES:
        raise D2BCError(f"policy.kind = {config.kind!r} is invalid: expected one of {POLICY_KINDS}")
    cls = POLICIES[config.kind]
    if cls is Diffusion2BCPolicy:
        return Diffusion2BCPolicy(config, normalizer, with_aux_head=not for_inference)
    return cls(config, normalizer)


__all__ = [
    "ALPHA_SCHEDULES",
    "POLICIES",
    "POLICY_KINDS",
    "ActionNormalizer",
    "AlphaSchedule",
    "Diffusion2BCPolicy",
    "DiffusionBCPolicy",
    "DiffusionConfig",
    "MSEBCPolicy",
    "Policy",
    "PolicyConfig",
    "build_policy",
    "load_policy",
    "save_policy",
]
