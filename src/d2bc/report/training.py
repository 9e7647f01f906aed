"""Training as the runs recorded it: each run's loss terms and alpha per epoch.

An ablation of Diffusion-2BC's loss weight is read first in what it did to the losses: how far
the generative head trained in the epochs it had, beside Diffusion-BC's in the same epochs.
The exponential schedule gives the generative loss weight 0 in the first epoch (alpha 1.0),
so its denoiser starts a step behind; a schedule's total weight (`diffusion_budget`) does not
show that, its curve does.

    OUT/runs/RUN/metrics.jsonl   read: one line per epoch (loss, mse, dbc or fm, alpha, ...)
    OUT/figures/training.png     written: generative loss, MSE and alpha against epoch
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from pathlib import Path

from d2bc.report.figures import save_figure
from d2bc.report.tables import markdown_table
from d2bc.runs import RunDir

# The generative loss each policy logs under its own name (`generative_term` of DiffusionBC
# and FlowBC); MSE-BC logs none.
GENERATIVE_TERMS = ("dbc", "fm")
# What differs between two trainings of one model: how fast the machine ran them.
TIMING_FIELDS = ("samples_per_s", "epoch_seconds")


def generative_loss(row: Mapping) -> float | None:
    """The epoch's generative (diffusion or flow) loss, None for a deterministic policy."""
    return next((float(row[k]) for k in GENERATIVE_TERMS if k in row), None)


def run_curves(out: Path, runs: Iterable[str]) -> dict[str, list[dict]]:
    """run -> its per-epoch rows, for each run name of `runs` whose folder under OUT/runs holds
    metrics.jsonl (a kept copy may hold only that)."""
    found = {}
    for run in runs:
        folder = RunDir(out / "runs" / run)
        if folder.metrics_file.is_file() and (rows := folder.metrics()):
            found[run] = rows
    return found


def last_generative_loss(out: Path, run: str) -> float | None:
    """The generative loss of a run's last recorded epoch (None: no metrics, or none logged)."""
    curves = run_curves(out, [run])
    return generative_loss(curves[run][-1]) if run in curves else None


def _number(value: float | None, digits: int = 4) -> str:
    return "" if value is None else f"{value:.{digits}f}"


def training_table(curves: Mapping[str, list[dict]], runs: Mapping[str, str]) -> str:
    """One line per run: epochs, the generative loss's summed weight (sum of 1 - alpha over the
    epochs; Diffusion-BC's is its epoch count), its loss at the first, middle and last epoch,
    the last epoch's MSE and the training seconds."""
    body = []
    for run, rows in curves.items():
        middle = rows[(len(rows) - 1) // 2]
        has_generative = generative_loss(rows[-1]) is not None
        budget = sum(1.0 - float(r.get("alpha", 0.0)) for r in rows) if has_generative else None
        mse = [r["mse"] for r in rows if "mse" in r]
        seconds = sum(float(r.get("epoch_seconds", 0.0)) for r in rows)
        body.append([runs[run], run, len(rows), _number(budget, 2),
                     _number(generative_loss(rows[0])),
                     "" if budget is None
                     else f"{_number(generative_loss(middle))} ({middle['epoch']})",
                     _number(generative_loss(rows[-1])),
                     _number(float(mse[-1]) if mse else None), f"{seconds:.0f}"])  # fmt: skip
    header = ["method", "run", "epochs", "generative weight (epochs)", "generative loss, first",
              "middle (epoch)", "last", "MSE, last", "train s"]  # fmt: skip
    return markdown_table(header, body)


def plot_training(
    path: Path, curves: Mapping[str, list[dict]], runs: Mapping[str, str], title: str
) -> None:
    """Three panels against epoch: the generative loss (log scale), the MSE, alpha."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    panels = (("generative loss (dbc / fm)", generative_loss),
              ("MSE (regression head or MSE-BC)", lambda r: r.get("mse")),
              ("alpha (regression weight)", lambda r: r.get("alpha")))  # fmt: skip
    for ax, (name, value) in zip(axes, panels, strict=True):
        for k, (run, rows) in enumerate(curves.items()):
            points = [(int(r["epoch"]), float(v)) for r in rows if (v := value(r)) is not None]
            if points:
                ax.plot(*zip(*points, strict=True), "o-", ms=3, color=f"C{k % 10}",
                        label=f"{runs[run]} ({run})")  # fmt: skip
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("epoch")
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")
    labelled = next((ax for ax in axes if ax.get_legend_handles_labels()[0]), None)
    if labelled is not None:  # the first panel with a line (an MSE-BC-only folder has no loss)
        labelled.legend(fontsize=6, loc="best")
    fig.suptitle(title, fontsize=10)
    save_figure(fig, path)


def plot_training_seeds(path: Path, curves: Mapping[str, Mapping[str, list[dict]]], title: str):
    """`d2bc seeds`' view of training: one panel per seed (an ablation is read within a seed),
    one line per run, the same run name in the same colour in every panel: the generative
    loss, or the MSE of a deterministic run (dashed)."""
    import matplotlib.pyplot as plt

    panels = list(curves)
    runs = list(dict.fromkeys(run for by_run in curves.values() for run in by_run))
    columns = min(len(panels), 3)
    lines = -(-len(panels) // columns)
    fig, grid = plt.subplots(lines, columns, squeeze=False, sharey=True,
                             figsize=(4.6 * columns, 3.4 * lines))  # fmt: skip
    axes = grid.ravel()
    for ax in axes[len(panels) :]:
        ax.set_visible(False)
    for ax, panel in zip(axes, panels, strict=False):
        for run, rows in curves[panel].items():
            generative = generative_loss(rows[-1]) is not None
            value = generative_loss if generative else (lambda r: r.get("mse"))
            points = [(int(r["epoch"]), float(v)) for r in rows if (v := value(r)) is not None]
            if points:
                ax.plot(*zip(*points, strict=True), "o-" if generative else "o--", ms=3,
                        color=f"C{runs.index(run) % 10}",
                        label=run if generative else f"{run} (MSE)")  # fmt: skip
        ax.set_title(panel, fontsize=9)
        ax.set_yscale("log")
        ax.set_xlabel("epoch", fontsize=8)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    axes[0].set_ylabel("training loss (generative; MSE dashed)", fontsize=8)
    fig.suptitle(title, fontsize=9)
    save_figure(fig, path)


def training_section(out: Path, runs: Mapping[str, str], title: str) -> list[str]:
    """The report's "Training" section (Markdown lines), with OUT/figures/training.png; empty
    where no run of `runs` (run -> method) kept its metrics."""
    curves = run_curves(out, runs)
    if not curves:
        return []
    plot_training(out / "figures" / "training.png", curves, runs, title)
    return [
        "## Training",
        "",
        "Each run's loss terms per epoch (`runs/RUN/metrics.jsonl`, the epoch's mean over its "
        "batches). The generative weight is the sum of 1 - alpha over the epochs: how many "
        "epochs' worth of weight the diffusion (or flow) loss had.",
        "",
        training_table(curves, runs),
        "",
        "![training](figures/training.png)",
        "",
    ]
