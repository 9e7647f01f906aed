"""The Claw page: Table 4 beside the paper, and the sampled actions over each evaluation image
and its mask (as Pearce et al.)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from d2bc.envs.claw.generator import MASK_SIZE, ClawScene
from d2bc.report import paper_values
from d2bc.report.tables import markdown_table, write_page
from d2bc.report.training import training_section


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


def write_report(
    out: Path, rows: list[dict], per_scene: list[dict], scenes: list[ClawScene]
) -> Path:
    """out/results.md and one figure per run from the results tables (a row per run, a row per
    run and scene), the evaluation scenes and the sampled actions in out/samples/."""
    lines = [
        "# Claw (paper Table 4)",
        "",
        "Mean Euclidean distance from each sampled action to the nearest valid point, in mask "
        "pixels (1/64 of the image width; 0 inside an object), in both readings of the paper: "
        "to the nearest valid pixel centre and to the valid region itself, over 7 held-out scenes x "
        f"{rows[0]['samples_per_scene']} samples. Mode coverage (ours): fraction of a scene's "
        "objects that receive at least 5% of the samples. Paper values for reference; their "
        "scenes, unit conversion and data differ from ours.",
        "",
    ]
    table = []
    for row in rows:
        paper = paper_values.CLAW.get(row["method"])
        frac = float(row["data_fraction"])
        paper_value = None if paper is None else paper[0 if frac == 1.0 else 1]
        table.append(
            [row["method"], f"{frac:.0%}", float(row["mean_distance"]),
             float(row.get("exact_distance", "nan")), paper_value,
             float(row["mode_coverage"]), float(row["inside_rate"])]
        )  # fmt: skip
    header = ["method", "data", "to pixel centres (px)", "to the region (px)", "paper",
              "mode coverage", "inside rate"]  # fmt: skip
    lines += [markdown_table(header, table), ""]
    runs = {row["run"]: f"{row['method']}, {float(row['data_fraction']):.0%} data" for row in rows}
    lines += [*training_section(out, runs, "Claw: training, per run"), "## Samples", ""]
    for row in rows:
        actions = np.load(out / "samples" / f"{row['run']}.npz")["actions"]
        scores = [r for r in per_scene if r["run"] == row["run"]]
        scores = [{k: float(r[k]) for k in ("mean_distance", "mode_coverage")} for r in scores]
        figure = out / "figures" / f"samples_{row['run']}.png"
        title = f"{row['method']}, {float(row['data_fraction']):.0%} data"
        plot_samples(figure, title, scenes, actions, scores)
        lines += [f"![{title}](figures/{figure.name})", ""]
    return write_page(out / "results.md", lines)
