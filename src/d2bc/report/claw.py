"""Claw figures: the sampled actions over each evaluation image and its mask (as Pearce et al.)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from d2bc.envs.claw.generator import MASK_SIZE, ClawScene


def plot_samples(
    path: Path, title: str, scenes: list[ClawScene], actions: np.ndarray, scores: list[dict]
) -> None:
    """One panel per scene: image, mask outline, and the sampled points (x, y in [0, 1])."""
    fig, axes = plt.subplots(1, len(scenes), figsize=(2.2 * len(scenes), 2.6), squeeze=False)
    for ax, scene, acts, score in zip(axes[0], scenes, actions, scores, strict=True):
        ax.imshow(scene.image, extent=(0, MASK_SIZE, MASK_SIZE, 0), interpolation="nearest")
        ax.contour(
            np.arange(MASK_SIZE) + 0.5,
            np.arange(MASK_SIZE) + 0.5,
            scene.mask.astype(float),
            levels=[0.5],
            colors="white",
            linewidths=0.8,
        )
        ax.scatter(
            acts[:, 0] * MASK_SIZE, acts[:, 1] * MASK_SIZE, s=3, c="black", alpha=0.5, linewidths=0
        )
        ax.set_title(f"d={score['mean_distance']:.2f} cov={score['mode_coverage']:.2f}", fontsize=8)
        ax.set_xlim(0, MASK_SIZE)
        ax.set_ylim(MASK_SIZE, 0)
        ax.set_xticks([])
        ax.set_yticks([])
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
