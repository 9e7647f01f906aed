"""The CarRacing page: Table S1 beside the paper, reward histograms (Fig. S1) and cumulative
reward (Fig. S2)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from d2bc.policies.registry import method_order
from d2bc.report import paper_values
from d2bc.report.figures import save_figure
from d2bc.report.tables import markdown_table, write_page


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


def method_scores(rows: list[dict]) -> dict[str, np.ndarray]:
    """Every method's episode scores, the expert first, then the registered methods."""
    order = ["expert", *method_order()]
    return {
        m: np.array([float(r["score"]) for r in rows if r["method"] == m])
        for m in order
        if any(r["method"] == m for r in rows)
    }


def write_report(out: Path, rows: list[dict], success: float) -> Path:
    """out/report.md and its figures from the results table (one row per model and track) and
    the episodes' reward curves in out/episodes/."""
    by_method = method_scores(rows)
    methods = list(by_method)
    table = []
    for method, scores in by_method.items():
        models = len({r["run"] for r in rows if r["method"] == method})
        paper = paper_values.CARRACING.get(method)
        table.append([
            method, models, len(scores), f"{scores.mean():.2f} ± {scores.std():.2f}",
            f"{100 * np.mean(scores > success):.0f}%",
            "" if paper is None else f"{paper[0]:.2f} ± {paper[1]:.2f}",
            "" if paper is None or paper[2] is None else f"{paper[2]:.0f}%",
        ])  # fmt: skip
    header = [
        "method",
        "models",
        "episodes",
        "reward",
        "above 900",
        "paper reward",
        "paper above 900",
    ]
    tracks = len({r["track_seed"] for r in rows})
    plot_histograms(out / "figures" / "reward_histograms.png", rows, methods, success)
    plot_cumulative(out / "figures" / "cumulative_reward.png", out / "episodes", methods, 20)
    lines = [
        "# CarRacing (paper Table S1)",
        "",
        f"Reward on {tracks} seeded random tracks not used for collection (gymnasium "
        "CarRacing-v3, 1,000-step limit); mean ± std over all episodes of all models of a "
        "method. The expert row is our scripted driver on the same tracks; the paper's expert "
        "value is that of its demonstrations.",
        "",
        markdown_table(header, table),
        "",
        "![histograms](figures/reward_histograms.png)",
        "",
        "![cumulative](figures/cumulative_reward.png)",
        "",
    ]
    return write_page(out / "report.md", lines)
