"""What every policy offers: `loss(batch, alpha)` for training, `act(obs, num_samples)` for
control on batches, and `reset()` / `select_action(obs)` for one environment's raw observations.

Training and evaluation talk to policies only through these two methods, so a new policy is one
new module and its `@register_policy` (see `d2bc.policies.registry`). Networks work on actions normalised to [-1, 1]; `act` returns environment units,
clipped to the environment's bounds.
"""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import torch
from torch import nn

from d2bc.data.frames import FrameStack
from d2bc.errors import D2BCError
from d2bc.hardware import resolve_precision
from d2bc.policies.config import PolicyConfig
from d2bc.policies.encoder import VisualEncoder
from d2bc.policies.normalizer import ActionNormalizer
from d2bc.policies.observation import ObservationSpec

LossTerms = dict[str, torch.Tensor]


class Policy(nn.Module):
    """Shared visual encoder, action normaliser and observation handling."""

    kind: str = ""  # the configuration's policy.kind
    name: str = ""  # the method's name in tables and figures
    # The same observation always gives the same action (no sampling noise): rollouts may then
    # evaluate each distinct observation once, and no sampler applies.
    deterministic: bool = False
    uses_alpha: bool = False  # trained with Diffusion-2BC's loss weight schedule train.alpha
    # Names how a sampling policy turns a generator into actions (its noise stream and chain).
    # It is part of every result's fingerprint: change it with the stream, and rollouts of the
    # earlier one are evaluated again, never mixed in. Deterministic policies leave it empty.
    sampling: str = ""
    # The config section (policy.diffusion, policy.flow) that holds the sampler `act` runs,
    # which an evaluation's sampler spelling (`parse_sampler`) may replace; "" for none.
    sampler_family: str = ""
    # Opt-in policies are trained only by experiments that name them (their `methods`): the
    # paper's experiments compare the paper's methods; d2bc's own beyond them are opt-in.
    opt_in: bool = False

    @classmethod
    def build(
        cls, config: PolicyConfig, normalizer: ActionNormalizer | None, for_inference: bool
    ) -> Policy:
        """A fresh policy; `for_inference` may drop parts used only in training."""
        return cls(config, normalizer)

    def __init__(self, config: PolicyConfig, normalizer: ActionNormalizer | None = None) -> None:
        super().__init__()
        config.validate()
        self.config = config
        self.encoder = VisualEncoder(
            config.obs_shape[0], config.encoder_channels, config.encoder_pool
        )
        self.normalizer = normalizer or ActionNormalizer(config.action_low, config.action_high)
        self.register_buffer("action_low", torch.tensor(config.action_low), persistent=False)
        self.register_buffer("action_high", torch.tensor(config.action_high), persistent=False)
        self.channels_last = False
        # How environment frames become this policy's input: set by `load_policy` from the
        # saved config (None for a policy built in code); `select_action` needs it.
        self.observation: ObservationSpec | None = None
        self._stack: FrameStack | None = None
        self._generator: torch.Generator | None = None

    @property
    def device(self) -> torch.device:
        return self.action_low.device

    def use_channels_last(self) -> Policy:
        """Store conv weights and inputs channels-last (faster convolutions on CPU and GPU)."""
        self.channels_last = True
        return self.to(memory_format=torch.channels_last)

    def prepare_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """uint8 frames in [0, 255] or floats in [0, 1], shape (B, C, H, W) -> float on device."""
        if tuple(obs.shape[1:]) != tuple(self.config.obs_shape):
            raise D2BCError(
                f"observation shape {tuple(obs.shape)} does not match the policy's "
                f"(batch, {', '.join(map(str, self.config.obs_shape))})"
            )
        obs = obs.to(self.device, non_blocking=True)
        obs = obs.float().div_(255.0) if obs.dtype == torch.uint8 else obs.float()
        if self.channels_last:
            obs = obs.contiguous(memory_format=torch.channels_last)
        return obs

    def loss(self, batch: dict[str, torch.Tensor], alpha: float = 0.0) -> LossTerms:
        """Training loss on a batch {"obs", "action"} (action in environment units).

        Returns {"loss": total, ...named terms}; alpha weights the regression term where the
        policy has one (Diffusion-2BC).
        """
        features = self.encoder(self.prepare_obs(batch["obs"]))
        target = self.normalizer.normalize(batch["action"].to(self.device).float())
        return self.loss_from_features(features, target, alpha)

    def loss_from_features(
        self, features: torch.Tensor, target: torch.Tensor, alpha: float
    ) -> LossTerms:
        raise NotImplementedError

    def sample_from_features(
        self, features: torch.Tensor, num_samples: int, generator: torch.Generator | None
    ) -> torch.Tensor:
        """Normalised actions, shape (B, num_samples, action_dim)."""
        raise NotImplementedError

    @torch.no_grad()
    def act(
        self,
        obs: torch.Tensor,
        num_samples: int = 1,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Actions in environment units, clipped to its bounds: shape (B, num_samples, action_dim).

        The encoder runs once per call, however many samples or denoising steps follow.
        """
        if num_samples < 1:
            raise D2BCError(f"num_samples = {num_samples} is invalid: expected >= 1")
        with evaluation_mode(self):
            dtype = resolve_precision(self.config.inference_precision, self.device)
            with torch.autocast(self.device.type, dtype=dtype, enabled=dtype is not None):
                features = self.encoder(self.prepare_obs(obs))
            actions = self.sample_from_features(features.float(), num_samples, generator)
        actions = self.normalizer.unnormalize(actions.float())
        return torch.maximum(torch.minimum(actions, self.action_high), self.action_low)

    # ------------------------------------------------ one environment, step by step
    def reset(self, seed: int | None = None) -> None:
        """Start an episode: the next `select_action` begins a fresh frame stack; `seed`
        seeds the sampling noise (the same seed and observations give the same actions)."""
        self._stack = None
        self._generator = None
        if seed is not None:
            self._generator = torch.Generator(device=self.device).manual_seed(int(seed))

    def select_action(self, obs) -> np.ndarray:
        """One observation as the environment returns it (numpy uint8, (H, W, 3) RGB or (H, W)
        luma; a torch tensor is taken too) -> one action, numpy float32 (action_dim,) in the
        environment's units. Builds the frame stack and preprocessing from the saved
        observation spec, exactly as rollouts and training do; call `reset()` at each
        episode's start."""
        spec = self.observation
        if spec is None:
            raise D2BCError("select_action: this policy has no observation spec (load it with "
                            "d2bc.policies.load_policy from a folder saved by `d2bc train`)")  # fmt: skip
        frame = obs.detach().cpu().numpy() if isinstance(obs, torch.Tensor) else obs
        if not isinstance(frame, np.ndarray):
            raise D2BCError(f"select_action: observation is a {type(obs).__name__}; expected a "
                            "numpy array as the environment returns it")  # fmt: skip
        size = spec.size
        wanted = [(size, size, 3), (size, size)] if spec.grayscale else [(size, size, 3)]
        if frame.dtype != np.uint8 or tuple(frame.shape) not in wanted:
            raise D2BCError(
                f"select_action: observation of shape {tuple(frame.shape)} and dtype "
                f"{frame.dtype}; this policy takes uint8 frames of shape "
                f"{' or '.join(map(str, wanted))} (environment {spec.env_id or 'unknown'})"
            )
        if self._stack is None:
            self._stack = spec.frame_stack_for_rollout()
            stacked = self._stack.reset(frame)
        else:
            stacked = self._stack.push(frame)
        batch = torch.from_numpy(np.ascontiguousarray(stacked))[None]
        return self.act(batch, 1, self._generator)[0, 0].cpu().numpy().astype(np.float32)

    def inference_state_dict(self) -> dict[str, torch.Tensor]:
        """Weights needed at inference (training-only parts excluded)."""
        return self.state_dict()


@contextmanager
def evaluation_mode(module: nn.Module):
    """Run in eval mode (BatchNorm running statistics, no dropout), then restore the mode.

    A module already in eval mode is left alone: switching every submodule costs about 3 ms
    per call, a tenth of a 192 px action."""
    was_training = module.training
    if not was_training and not any(m.training for m in module.modules()):
        yield
        return
    module.eval()
    try:
        yield
    finally:
        module.train(was_training)
