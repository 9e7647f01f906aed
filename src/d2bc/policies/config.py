"""Typed policy configuration: the numbers of SPEC sections 1-2, with the CARLA widths as defaults."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

from d2bc.errors import D2BCError
from d2bc.hardware import PRECISIONS
from d2bc.policies.registry import policy_class, policy_kinds
from d2bc.typed import check as _check
from d2bc.typed import from_dict

SAMPLERS = ("ddpm", "ddim")
FLOW_SOLVERS = ("euler", "midpoint")


@dataclass
class DiffusionConfig:
    """Noise schedule and sampler. Defaults are the paper's CARLA values (Table S3)."""

    num_steps: int = 20
    beta_start: float = 1e-4
    beta_end: float = 2e-2
    sampler: str = "ddpm"
    # DDIM only: number of reverse steps (<= num_steps); None means num_steps.
    ddim_steps: int | None = None
    # "Diffusion-X": M extra noise-free steps at t = 1 after the chain (authors' CARLA code: 16).
    extra_steps: int = 0
    # Noise draws per observation in training (ours; the paper draws 1). The encoder runs once
    # per observation; each draw adds a cheap denoiser pass, lowering the gradient's variance.
    noise_draws: int = 1
    # Classifier-free guidance; the paper's runs use 0 and 0.
    context_dropout: float = 0.0
    guidance_weight: float = 0.0
    # Reference-code quirks, off by default (SPEC section 2).
    double_count_beta1: bool = False
    negate_context: bool = False

    @property
    def sampler_name(self) -> str:
        """The sampler's one spelling in tables, rollout rows and presets: ddpm, diffusion-x16
        (DDPM then 16 Diffusion-X steps), ddim-10 (ddim-10-x16 with Diffusion-X steps)."""
        if self.sampler == "ddim":
            steps = f"ddim-{self.ddim_steps or self.num_steps}"
            return f"{steps}-x{self.extra_steps}" if self.extra_steps else steps
        return f"diffusion-x{self.extra_steps}" if self.extra_steps else "ddpm"

    def validate(self) -> None:
        _check(self.num_steps >= 1, "diffusion.num_steps", self.num_steps, "an integer >= 1")
        _check(
            0 < self.beta_start < self.beta_end < 1,
            "diffusion.beta_start/beta_end",
            (self.beta_start, self.beta_end),
            "0 < beta_start < beta_end < 1",
        )
        _check(self.sampler in SAMPLERS, "diffusion.sampler", self.sampler, f"one of {SAMPLERS}")
        if self.ddim_steps is not None:
            _check(
                1 <= self.ddim_steps <= self.num_steps,
                "diffusion.ddim_steps",
                self.ddim_steps,
                f"between 1 and num_steps={self.num_steps}",
            )
        _check(self.noise_draws >= 1, "diffusion.noise_draws", self.noise_draws, ">= 1")
        _check(self.extra_steps >= 0, "diffusion.extra_steps", self.extra_steps, ">= 0")
        _check(
            0.0 <= self.context_dropout < 1.0,
            "diffusion.context_dropout",
            self.context_dropout,
            "a probability in [0, 1)",
        )
        _check(
            self.guidance_weight >= 0.0, "diffusion.guidance_weight", self.guidance_weight, ">= 0"
        )


@dataclass
class FlowConfig:
    """The flow-matching policies' sampler (`flow_bc`, `flow_2bc`; beyond the paper).

    Training needs no setting here: s ~ U(0, 1) and the straight path x_s = (1 - s) a + s eps
    (rectified flow: Liu et al. 2022; Lipman et al. 2023), with `diffusion.noise_draws` shared
    with the diffusion policies. Sampling integrates dx/ds from s = 1 (noise) to 0 in `steps`
    equal steps. The default, 10 Euler steps (step 0.1), is pi0's (Black et al. 2024)."""

    steps: int = 10
    solver: str = "euler"

    @property
    def sampler_name(self) -> str:
        """euler-10, midpoint-2, ...: the spelling `parse_sampler` reads."""
        return f"{self.solver}-{self.steps}"

    def validate(self) -> None:
        _check(self.steps >= 1, "flow.steps", self.steps, "an integer >= 1")
        _check(self.solver in FLOW_SOLVERS, "flow.solver", self.solver, f"one of {FLOW_SOLVERS}")


SAMPLER_SPELLINGS = "ddpm, diffusion-xM, ddim-K, ddim-K-xM (diffusion); euler-K, midpoint-K (flow)"


def parse_sampler(name: str) -> tuple[str, dict[str, Any]]:
    """A sampler's spelling (`DiffusionConfig.sampler_name`, `FlowConfig.sampler_name`) as
    (the config section it sets, "diffusion" or "flow"; the fields it sets there)."""
    parts = name.split("-")

    def count(text: str) -> int | None:
        return int(text) if text.isdigit() and int(text) >= 1 else None

    def extra(text: str) -> int | None:
        return int(text[1:]) if text[:1] == "x" and text[1:].isdigit() else None

    fields: dict[str, Any] | None = None
    if name == "ddpm":
        fields = {"sampler": "ddpm", "extra_steps": 0}
    elif len(parts) == 2 and parts[0] == "diffusion" and extra(parts[1]) is not None:
        fields = {"sampler": "ddpm", "extra_steps": extra(parts[1])}
    elif parts[0] == "ddim" and len(parts) in (2, 3) and count(parts[1]):
        m = extra(parts[2]) if len(parts) == 3 else 0
        if m is not None:
            fields = {"sampler": "ddim", "ddim_steps": count(parts[1]), "extra_steps": m}
    elif len(parts) == 2 and parts[0] in FLOW_SOLVERS and count(parts[1]):
        return "flow", {"solver": parts[0], "steps": count(parts[1])}
    if fields is None:
        raise D2BCError(f"sampler {name!r} is invalid: expected one of {SAMPLER_SPELLINGS}")
    return "diffusion", fields


@dataclass
class PolicyConfig:
    """Architecture of one policy. Environments change shapes and widths here, never in code."""

    kind: str = "diffusion_2bc"
    obs_shape: tuple[int, int, int] = (4, 192, 192)  # channels, height, width
    action_dim: int = 2
    action_low: tuple[float, ...] = (-1.0, 0.0)
    action_high: tuple[float, ...] = (1.0, 1.0)
    action_names: tuple[str, ...] = ("steer", "throttle")
    encoder_channels: tuple[int, int] = (64, 128)
    # AvgPool2d kernel after the two residual blocks; 0: sized from the store's frames when a
    # run starts (`train.trainer.resolve_config`: a 6 x 6 map, the paper's 192 px -> 6)
    encoder_pool: int = 8
    mse_hidden: tuple[int, ...] = (2304, 1024, 64)
    embed_dim: int = 128
    token_dim: int = 64
    num_blocks: int = 4
    num_heads: int = 16
    ff_dim: int = 256
    aux_hidden: tuple[int, ...] = (2048, 512, 128, 32)
    aux_dropout: float = 0.3
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    flow: FlowConfig = field(
        default_factory=FlowConfig, metadata={"absent": {"steps": 10, "solver": "euler"}}
    )
    # The encoder's precision in `act` (the denoiser stays fp32: in bf16 its tiny steps run
    # slower on CPUs, and rounding would compound over the steps). Configs saved before this
    # field existed ran fp32, and load so.
    inference_precision: str = field(default="auto", metadata={"absent": "fp32"})

    @property
    def sampler_name(self) -> str:
        """The spelling of the sampler `act` runs ("" for a deterministic policy)."""
        family = policy_class(self.kind).sampler_family
        return getattr(self, family).sampler_name if family else ""

    @property
    def feature_dim(self) -> int:
        """Flattened encoder width: two 2x max-pools, then an average pool of `encoder_pool`."""
        _, h, w = self.obs_shape
        side_h = (h // 4) // self.encoder_pool
        side_w = (w // 4) // self.encoder_pool
        return self.encoder_channels[1] * side_h * side_w

    def validate(self) -> None:
        kinds = policy_kinds()
        _check(self.kind in kinds, "policy.kind", self.kind, f"one of {kinds}")
        _check(
            len(self.obs_shape) == 3 and all(int(s) > 0 for s in self.obs_shape),
            "policy.obs_shape",
            self.obs_shape,
            "three positive integers (channels, height, width)",
        )
        _check(self.action_dim >= 1, "policy.action_dim", self.action_dim, ">= 1")
        for name in ("action_low", "action_high", "action_names"):
            value = getattr(self, name)
            _check(
                len(value) == self.action_dim,
                f"policy.{name}",
                value,
                f"{self.action_dim} entries (one per action dimension)",
            )
        _check(
            all(lo < hi for lo, hi in zip(self.action_low, self.action_high, strict=True)),
            "policy.action_low/action_high",
            (self.action_low, self.action_high),
            "low < high in every dimension",
        )
        _check(self.encoder_pool >= 0, "policy.encoder_pool", self.encoder_pool,
               ">= 1, or 0 to size it from the frames")  # fmt: skip
        _check(
            self.encoder_pool == 0 or self.feature_dim > 0,
            "policy.obs_shape",
            self.obs_shape,
            f"height and width of at least {4 * self.encoder_pool} for encoder_pool={self.encoder_pool}",
        )
        for name in ("embed_dim", "token_dim", "num_blocks", "num_heads", "ff_dim"):
            _check(getattr(self, name) >= 1, f"policy.{name}", getattr(self, name), ">= 1")
        _check(0.0 <= self.aux_dropout < 1.0, "policy.aux_dropout", self.aux_dropout, "in [0, 1)")
        _check(
            self.inference_precision in PRECISIONS,
            "policy.inference_precision",
            self.inference_precision,
            f"one of {PRECISIONS}",
        )
        self.diffusion.validate()
        self.flow.validate()

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(
        cls, data: dict[str, Any], source: str = "policy config", complete: bool = False
    ) -> PolicyConfig:
        """Typed and checked; `complete` for a saved policy, where a missing key is an error."""
        return from_dict(cls, data, source, complete)
