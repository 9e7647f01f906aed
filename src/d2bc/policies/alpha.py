"""Schedules for Diffusion-2BC's loss weight alpha, set once per epoch (paper Eq. 6, Table S3)
or, as a diagnostic beyond the paper, once per optimiser step."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from d2bc.typed import check

ALPHA_SCHEDULES = ("fixed", "exponential", "cosine", "linear")
ALPHA_UPDATES = ("epoch", "step")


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
    # The epochs the schedule decays over (None: the run's train.epochs); a run longer than
    # this holds `end` afterwards, e.g. to match Diffusion-BC's diffusion budget
    # (`matched_epochs`).
    decay_epochs: int | None = field(default=None, metadata={"absent": None})
    # How often alpha moves along the curve: once per epoch (the paper's Algorithm 1, line 2)
    # or at every optimiser step. Per epoch, a short run holds alpha = start for a whole epoch
    # (1/8 of an 8-epoch run, 1/700 of the paper's); per step it holds it for one step, the
    # paper's curve over the same share of training (a diagnostic of short training, not the
    # paper's method).
    update: str = field(default="epoch", metadata={"absent": "epoch"})

    def validate(self) -> None:
        check(self.name in ALPHA_SCHEDULES, "train.alpha.name", self.name,
              f"one of {ALPHA_SCHEDULES}")  # fmt: skip
        for name in ("value", "start", "end"):
            v = getattr(self, name)
            check(0.0 <= v <= 1.0, f"train.alpha.{name}", v, "a weight in [0, 1]")
        check(self.name != "exponential" or (self.start > 0 and self.end > 0),
              "train.alpha.start/end", (self.start, self.end),
              "both > 0 for the exponential schedule")  # fmt: skip
        check(self.decay_epochs is None or self.decay_epochs >= 1, "train.alpha.decay_epochs",
              self.decay_epochs, ">= 1 or null")  # fmt: skip
        check(self.update in ALPHA_UPDATES, "train.alpha.update", self.update,
              f"one of {ALPHA_UPDATES}")  # fmt: skip

    def __call__(self, epoch: float, total_epochs: int) -> float:
        """alpha at `epoch` epochs into training (0-based; a fraction within an epoch when
        `update` is "step")."""
        if self.name == "fixed":
            return self.value
        total = self.decay_epochs or total_epochs
        progress = min(max(epoch / max(total, 1), 0.0), 1.0)
        if self.name == "exponential":
            return self.start * math.exp(-math.log(self.start / self.end) * progress)
        if self.name == "cosine":
            return self.end + (self.start - self.end) * 0.5 * (1.0 + math.cos(math.pi * progress))
        return self.start + (self.end - self.start) * progress


def alpha_label(alpha: AlphaSchedule) -> str:
    """How tables name a schedule: "fixed 0.3", "exponential", "exponential, 11 epochs"..."""
    label = "fixed " + format(alpha.value, "g") if alpha.name == "fixed" else alpha.name
    if alpha.update == "step" and alpha.name != "fixed":
        label += " per step"
    return label if alpha.decay_epochs is None else f"{label} over {alpha.decay_epochs} epochs"


def diffusion_budget(alpha: AlphaSchedule, epochs: int) -> float:
    """The diffusion loss's weight summed over a run, sum of (1 - alpha_e), in epochs:
    Diffusion-BC's is `epochs`; the paper's exponential schedule over 8 epochs gives 5.74."""
    return sum(1.0 - alpha(e, epochs) for e in range(epochs))


def matched_epochs(alpha: AlphaSchedule, epochs: int) -> int:
    """The fewest epochs over which `alpha`, still decaying over `epochs` and holding its end
    value afterwards, gives the diffusion loss Diffusion-BC's budget of `epochs` epochs: the
    definition of the "budget-matched" Diffusion-2BC of the driving ablation."""
    fixed = AlphaSchedule(alpha.name, alpha.value, alpha.start, alpha.end, epochs)
    total = epochs
    while diffusion_budget(fixed, total) < epochs - 1e-9:
        total += 1
    return total
