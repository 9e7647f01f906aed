"""The method: one shared visual encoder and three policies (MSE-BC, Diffusion-BC, Diffusion-2BC),
and two beyond the paper (Flow-BC, Flow-2BC)."""

from __future__ import annotations

from d2bc.policies.alpha import ALPHA_SCHEDULES, AlphaSchedule
from d2bc.policies.base import Policy
from d2bc.policies.config import DiffusionConfig, FlowConfig, PolicyConfig, parse_sampler
from d2bc.policies.diffusion_bc import Diffusion2BCPolicy, DiffusionBCPolicy
from d2bc.policies.flow_bc import Flow2BCPolicy, FlowBCPolicy
from d2bc.policies.io import load_policy, save_policy
from d2bc.policies.mse_bc import MSEBCPolicy
from d2bc.policies.normalizer import ActionNormalizer
from d2bc.policies.registry import (
    load_plugins,
    method_name,
    method_order,
    method_slug,
    policy_class,
    policy_kinds,
    register_policy,
)

load_plugins()  # policies registered by installed packages or $D2BC_PLUGINS, after the built-ins


def build_policy(
    config: PolicyConfig,
    normalizer: ActionNormalizer | None = None,
    for_inference: bool = False,
) -> Policy:
    """A fresh policy of `config.kind`; `for_inference` drops training-only parts."""
    return policy_class(config.kind).build(config, normalizer, for_inference)


__all__ = [
    "ALPHA_SCHEDULES",
    "ActionNormalizer",
    "AlphaSchedule",
    "Diffusion2BCPolicy",
    "DiffusionBCPolicy",
    "DiffusionConfig",
    "Flow2BCPolicy",
    "FlowBCPolicy",
    "FlowConfig",
    "MSEBCPolicy",
    "Policy",
    "PolicyConfig",
    "build_policy",
    "load_policy",
    "method_name",
    "method_order",
    "method_slug",
    "parse_sampler",
    "policy_class",
    "policy_kinds",
    "register_policy",
    "save_policy",
]
