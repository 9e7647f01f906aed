"""Maps actions between environment units and the [-1, 1] range the networks see."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import nn


class ActionNormalizer(nn.Module):
    """Affine map of [low, high] onto [-1, 1] per dimension; saved with the policy's weights.

    `low`/`high` come either from the environment's action bounds or from the dataset's
    minimum and maximum (see `d2bc.data.dataset.action_range`). Executed actions are clipped
    separately, to the environment's bounds, by the policy.
    """

    def __init__(self, low: Sequence[float], high: Sequence[float]) -> None:
        super().__init__()
        low_t = torch.as_tensor(low, dtype=torch.float32)
        high_t = torch.as_tensor(high, dtype=torch.float32)
        # A constant dimension (low == high) would divide by zero: give it unit half-range.
        half = torch.where(high_t > low_t, (high_t - low_t) / 2, torch.ones_like(low_t))
        self.register_buffer("center", (high_t + low_t) / 2)
        self.register_buffer("half_range", half)

    def normalize(self, action: torch.Tensor) -> torch.Tensor:
        return (action - self.center) / self.half_range

    def unnormalize(self, action: torch.Tensor) -> torch.Tensor:
        return action * self.half_range + self.center

    def to_dict(self) -> dict[str, list[float]]:
        return {
            "low": (self.center - self.half_range).tolist(),
            "high": (self.center + self.half_range).tolist(),
        }
