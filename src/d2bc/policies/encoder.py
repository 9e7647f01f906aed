"""The visual encoder shared by all three policies (SPEC section 1, paper Table S2)."""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn


class ResidualConvBlock(nn.Module):
    """Two 3x3 conv + BatchNorm + GELU; output (skip + conv2) / sqrt(2).

    The skip is the block input when channel counts match, else the first conv's output.
    """

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.same_channels = in_channels == out_channels
        self.conv1 = nn.Sequential(
            nn.Conv2d(in_channels, out_channels, 3, 1, 1), nn.BatchNorm2d(out_channels), nn.GELU()
        )
        self.conv2 = nn.Sequential(
            nn.Conv2d(out_channels, out_channels, 3, 1, 1), nn.BatchNorm2d(out_channels), nn.GELU()
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.conv1(x)
        x2 = self.conv2(x1)
        skip = x if self.same_channels else x1
        return (skip + x2) / math.sqrt(2.0)


class VisualEncoder(nn.Module):
    """Residual block (64) -> MaxPool2 -> residual block (128) -> MaxPool2 -> AvgPool -> flatten.

    A 4 x 192 x 192 input gives 128 x 6 x 6 = 4,608 features.
    """

    def __init__(self, in_channels: int, channels: tuple[int, int], pool: int) -> None:
        super().__init__()
        c1, c2 = channels
        self.net = nn.Sequential(
            ResidualConvBlock(in_channels, c1),
            nn.MaxPool2d(2),
            ResidualConvBlock(c1, c2),
            nn.MaxPool2d(2),
            nn.AvgPool2d(pool),
            nn.Flatten(),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs)


def mlp(
    dims: list[int],
    activation: type[nn.Module] = nn.ReLU,
    batch_norm: bool = False,
    dropout: float = 0.0,
) -> nn.Sequential:
    """Linear layers through `dims`; after each hidden layer [BatchNorm] + activation [+ Dropout]."""
    layers: list[nn.Module] = []
    for i, (d_in, d_out) in enumerate(itertools.pairwise(dims)):
        layers.append(nn.Linear(d_in, d_out))
        if i < len(dims) - 2:
            if batch_norm:
                layers.append(nn.BatchNorm1d(d_out))
            layers.append(activation())
            if dropout > 0:
                layers.append(nn.Dropout(dropout))
    return nn.Sequential(*layers)
