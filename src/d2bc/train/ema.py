"""An exponential moving average of a policy's weights, updated after every optimiser step.

    decay_t = min(decay, (1 + t) / (10 + t)),  t = updates so far; 0 at the first (a copy)
    shadow  <- decay_t * shadow + (1 - decay_t) * parameter     (parameters)
    shadow  <- buffer                                           (BatchNorm statistics, counters)

The warm-up is diffusers' `EMAModel` default (`use_ema_warmup=False`), which is also
diffusion_policy's practice for BatchNorm buffers (copied, not averaged); `tests/test_ema.py`
keeps diffusers as the oracle. The trainer saves the shadow weights beside the raw ones in every
checkpoint (`ema.safetensors`), evaluation loads them when present, and the trainer state holds
the shadow and its update count, so a resumed run continues it exactly.
"""

from __future__ import annotations

import torch
from torch import nn


class WeightAverage:
    def __init__(self, module: nn.Module, decay: float) -> None:
        self.decay = decay
        self.updates = 0
        self.parameters = {name for name, _ in module.named_parameters()}
        self.shadow = {k: v.detach().clone() for k, v in module.state_dict().items()}

    def current_decay(self) -> float:
        t = self.updates
        return 0.0 if t == 0 else min(self.decay, (1 + t) / (10 + t))

    @torch.no_grad()
    def update(self, module: nn.Module) -> None:
        decay = self.current_decay()
        for name, value in module.state_dict().items():
            shadow = self.shadow[name]
            if name in self.parameters and value.is_floating_point():
                shadow.lerp_(value.detach().to(shadow.dtype), 1.0 - decay)
            else:
                shadow.copy_(value)
        self.updates += 1

    def state_dict(self) -> dict:
        return {"updates": self.updates, "decay": self.decay, "shadow": self.shadow}

    def load_state_dict(self, state: dict) -> None:
        self.updates = int(state["updates"])
        for name, value in state["shadow"].items():
            self.shadow[name].copy_(value)
