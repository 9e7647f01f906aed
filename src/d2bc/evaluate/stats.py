"""Confidence intervals for evaluation means."""

from __future__ import annotations

import numpy as np


def bootstrap_ci(
    values, seed: int = 0, draws: int = 1000, level: float = 0.95
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean of `values` (independent units: frames,
    approaches, starts). One value gives a zero-width interval; none gives NaN."""
    values = np.asarray(values, np.float64)
    if len(values) < 2:
        v = float(values.mean()) if len(values) else float("nan")
        return v, v
    rng = np.random.default_rng(seed)
    means = values[rng.integers(len(values), size=(draws, len(values)))].mean(1)
    tail = 100 * (1 - level) / 2
    lo, hi = np.percentile(means, [tail, 100 - tail])
    return float(lo), float(hi)
