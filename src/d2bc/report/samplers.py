"""The sample sweep's page and figure: pure functions of its tidy table.

DIR/sample_sweep.csv            one row per policy and sampler: quality, ms per action, chain
DIR/sample_sweep.md             the table, how it was measured, the figure
DIR/figures/sample_sweep.png    quality against ms per action (batch 1), a line per policy
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from d2bc.evaluate.samplers import BATCH
from d2bc.report.figures import plt, save_figure
from d2bc.report.tables import markdown_table, write_page

FIGURE = "figures/sample_sweep.png"


def plot_curve(path: Path, rows: Sequence[dict], quality: dict[str, str]) -> None:
    """One panel per quality column (its label in `quality`): each policy's samplers as
    points joined in order of latency, named by sampler, on a log time axis."""
    fig, axes = plt.subplots(1, len(quality), figsize=(5.2 * len(quality), 4.2), squeeze=False)
    runs = list(dict.fromkeys(r["run"] for r in rows))
    for ax, (column, label) in zip(axes[0], quality.items(), strict=True):
        for run in runs:
            mine = sorted((r for r in rows if r["run"] == run),
                          key=lambda r: float(r["ms_per_action_batch1"]))  # fmt: skip
            x = [float(r["ms_per_action_batch1"]) for r in mine]
            y = [float(r[column]) for r in mine]
            ax.plot(x, y, marker="o", label=f"{mine[0]['method']} ({run})")
            for r, xi, yi in zip(mine, x, y, strict=True):
                ax.annotate(str(r["sampler"]), (xi, yi), fontsize=7, xytext=(3, 3),
                            textcoords="offset points")  # fmt: skip
        ax.set_xscale("log")
        ax.set_xlabel("ms per action, batch 1 (log)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path)


def write_sweep_page(
    out: Path, rows: Sequence[dict], quality: dict[str, str], settings: dict[str, str], title: str
) -> Path:
    """sample_sweep.md and its figure from the sweep's rows."""
    plot_curve(out / FIGURE, rows, quality)
    header = ["method", "run", "sampler", "network passes", *quality.values(),
              "ms/action batch 1", f"ms/action batch {BATCH}", "CPU path"]  # fmt: skip
    table = [
        [r["method"], r["run"], r["sampler"], r["network_passes"],
         *(float(r[c]) for c in quality), float(r["ms_per_action_batch1"]),
         float(r[f"ms_per_action_batch{BATCH}"]), r["chain"]]
        for r in rows
    ]  # fmt: skip
    lines = [
        f"# {title}",
        "",
        "Each trained policy under each sampler it takes, the same weights throughout. "
        f"Milliseconds per action: the median of repeated `act` calls after warm-up, at batch 1 "
        f"(one observation, one sample) and at batch {BATCH} (that many observations in one "
        "call, per action). The CPU path says whether the whole chain ran as one compiled "
        "call or the compiled step once per network pass.",
        "",
        *(f"- {k}: {v}" for k, v in settings.items()),
        "",
        markdown_table(header, table),
        "",
        f"![quality against latency]({FIGURE})",
        "",
    ]
    return write_page(out / "sample_sweep.md", lines)
