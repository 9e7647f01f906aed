"""CarRacing figures: reward histograms (paper Fig. S1) and cumulative reward (Fig. S2)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from d2bc.report.figures import save_figure


def plot_histograms(path: Path, rows: Sequence[dict], methods: Sequence[str], line: float) -> None:
    """One panel per method: the reward distribution of its first model, the success line dashed."""
    fig, axes = plt.subplots(1, len(methods), figsize=(3.3 * len(methods), 2.8), squeeze=False)
    for ax, method in zip(axes[0], methods, strict=True):
        first = min(r["run"] for r in rows if r["method"] == method)
        scores = np.array([float(r["score"]) for r in rows if r["run"] == first])
        ax.hist(scores, bins=20, color="tab:gray" if method == "expert" else "tab:blue", alpha=0.8)
        ax.axvline(line, color="red", ls="--", lw=1)
        ax.set_title(f"{method}: {scores.mean():.1f} ± {scores.std():.1f}", fontsize=9)
        ax.set_xlabel("episode reward")
    axes[0][0].set_ylabel("tracks")
    save_figure(fig, path)


def plot_cumulative(path: Path, episodes: Path, methods: Sequence[str], count: int) -> None:
    """Cumulative reward against environment step for `count` episodes of one model per method."""
    files = {}
    for file in sorted(episodes.glob("*.npz")):
        with np.load(file) as data:
            method = json.loads(str(data["label"]))["method"]
            if method not in files:
                files[method] = (data["rewards"][:count], data["steps"][:count])
    fig, axes = plt.subplots(1, len(methods), figsize=(3.3 * len(methods), 2.8), squeeze=False)
    for ax, method in zip(axes[0], methods, strict=True):
        rewards, steps = files[method]
        for r, n in zip(rewards, steps, strict=True):
            ax.plot(np.arange(1, n + 1), np.cumsum(r[:n]), lw=0.8)
        ax.axhline(900, color="red", ls="--", lw=1)
        ax.set_title(method, fontsize=9)
        ax.set_xlabel("step")
    axes[0][0].set_ylabel("cumulative reward")
    save_figure(fig, path)
