"""Schedules for Diffusion-2BC's loss weight alpha, set once per epoch (paper Eq. 6, Table S3)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from d2bc.errors import D2BCError

ALPHA_SCHEDULES = ("fixed", "exponential", "cosine", "linear")


@dataclass
class AlphaSchedule:
    """`fixed` holds `value`; the others go from `start` at epoch 0 to `end` at epoch E.

    exponential: alpha_e = start * exp(-k e), k = ln(start / end) / E (paper: 1.0 -> 0.01);
    cosine: half-cosine from start to end; linear: straight line from start to end.
    """

    name: str = "fixed"
    value: float = 0.3
    start: float = 1.0
    end: float = 0.01

    def validate(self) -> None:
        if self.name not in ALPHA_SCHEDULES:
            raise D2BCError(
                f"alpha.name = {self.name!r} is invalid: expected one of {ALPHA_SCHEDULES}"
            )
        for field in ("value", "start", "end"):
            v = getattr(self, field)
            if not 0.0 <= v <= 1.0:
                raise D2BCError(f"alpha.{field} = {v!r} is invalid: expected a weight in [0, 1]")
        if self.name == "exponential" and not (self.start > 0 and self.end > 0):
            raise D2BCError("alpha: the exponential schedule needs start > 0 and end > 0")

    def __call__(self, epoch: int, total_epochs: int) -> float:
        if self.name == "fixed":
            return self.value
        progress = min(max(epoch / max(total_epochs, 1), 0.0), 1.0)
        if self.name == "exponential":
            return self.start * math.exp(-math.log(self.start / self.end) * progress)
        if self.name == "cosine":
            return self.end + (self.start - self.end) * 0.5 * (1.0 + math.cos(math.pi * progress))
        return self.start + (self.end - self.start) * progress
