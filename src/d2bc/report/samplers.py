"""The sample sweep's page and figure: pure functions of its tidy table.

DIR/sample_sweep.csv            one row per policy and sampler: quality, ms per action, chain
DIR/sample_sweep.md             the table, how it was measured, the figure
DIR/figures/sample_sweep.png    quality and ms per action against network passes, a line per policy
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from d2bc.evaluate.samplers import BATCH
from d2bc.report.figures import plt, save_figure
from d2bc.report.tables import markdown_table, write_page

FIGURE = "figures/sample_sweep.png"


def plot_curve(path: Path, rows: Sequence[dict], quality: dict[str, str]) -> None:
    """One panel per quality column (its label in `quality`) and one of milliseconds per
    action, all against network passes per action (log): each policy's samplers as points
    joined in order of passes, named by sampler. Passes, not milliseconds, on the shared
    axis: they are exact, while a few-millisecond time on a shared CPU varies by tens of
    percent from run to run (the table has both)."""
    panels = len(quality) + 1
    fig, axes = plt.subplots(1, panels, figsize=(4.6 * panels, 4.2), squeeze=False)
    runs = list(dict.fromkeys(r["run"] for r in rows))
    columns = [*quality.items(), ("ms_per_action_batch1", "ms per action, batch 1")]
    for ax, (column, label) in zip(axes[0], columns, strict=True):
        for k, run in enumerate(runs):
            mine = sorted((r for r in rows if r["run"] == run),
                          key=lambda r: int(r["network_passes"]))  # fmt: skip
            x = [int(r["network_passes"]) for r in mine]
            y = [float(r[column]) for r in mine]
            colour = f"C{k % 10}"
            ax.plot(x, y, marker="o", color=colour, label=f"{mine[0]['method']} ({run})")
            if column == "ms_per_action_batch1":
                batched = [float(r[f"ms_per_action_batch{BATCH}"]) for r in mine]
                ax.plot(x, batched, marker=".", linestyle=":", color=colour)
            for r, xi, yi in zip(mine, x, y, strict=True):
                ax.annotate(str(r["sampler"]), (xi, yi), fontsize=6, xytext=(3, 3),
                            textcoords="offset points")  # fmt: skip
        values = [float(r[column]) for r in rows]
        if min(values) > 0 and max(values) / min(values) > 5:
            ax.set_yscale("log")
        ax.set_xscale("log")
        ax.set_xlabel("network passes per action (log)")
        ax.set_ylabel(label if column != "ms_per_action_batch1"
                      else f"ms per action: batch 1 (solid), batch {BATCH} (dotted)")  # fmt: skip
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=6)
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
