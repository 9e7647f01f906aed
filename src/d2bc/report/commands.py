"""The command-guided page (`d2bc guide`): route-free checkpoints on the route-conditioned
protocol's routes, unguided and guided by navigation commands, side by side.

DIR/guided.md                 per checkpoint and town: distance and route completion, both ways
DIR/rollouts.jsonl, .csv      every rollout (groups "unguided" and "guided")
DIR/figures/guided.png        route completion per checkpoint, unguided beside guided
"""

from __future__ import annotations

from collections import Counter, defaultdict
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from d2bc.evaluate.stats import bootstrap_ci
from d2bc.report.figures import plt, save_figure
from d2bc.report.tables import markdown_table, write_page

GROUPS = ("unguided", "guided")
FIGURE = "figures/guided.png"


def summarise(rows: Sequence[dict]) -> dict[tuple, dict[str, dict]]:
    """(town, method, run, epoch) -> group -> distance and route-completion statistics."""
    found: dict[tuple, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for r in rows:
        if r["group"] in GROUPS:
            found[(r["town"], r["method"], r["run"], int(r["epoch"]))][r["group"]].append(r)
    table: dict[tuple, dict[str, dict]] = {}
    for key, groups in sorted(found.items()):
        table[key] = {}
        for group, items in groups.items():
            d = np.array([float(r["distance_m"]) for r in items])
            c = np.array([float(r["route_completion"]) for r in items])
            table[key][group] = {
                "rollouts": len(items), "distance_mean": d.mean(), "distance_std": d.std(),
                "distance_ci": bootstrap_ci(d), "completion_mean": c.mean(),
                "completion_std": c.std(), "completion_ci": bootstrap_ci(c),
                "completed": sum(r["ending"] == "route_completed" for r in items),
                "endings": Counter(r["ending"] for r in items),
            }  # fmt: skip
    return table


def _cell(s: dict | None, what: str, digits: int) -> str:
    if s is None:
        return ""
    lo, hi = s[f"{what}_ci"]
    return (f"{s[f'{what}_mean']:.{digits}f} ± {s[f'{what}_std']:.{digits}f} "
            f"({lo:.{digits}f}-{hi:.{digits}f})")  # fmt: skip


def write_guided_page(out: Path, rows: Sequence[dict], settings: dict[str, str]) -> Path:
    table = summarise(rows)
    header = ["town", "method", "run", "epoch", "routes",
              "distance m, unguided", "distance m, guided",
              "route completion, unguided", "route completion, guided",
              "completed (unguided / guided)", "endings, guided"]  # fmt: skip
    lines_rows = []
    for (town, method, run, epoch), groups in table.items():
        u, g = groups.get("unguided"), groups.get("guided")
        done = "/".join(str(x["completed"]) if x else "" for x in (u, g))
        endings = ", ".join(f"{k} {v}" for k, v in sorted(g["endings"].items())) if g else ""
        lines_rows.append([town, method, run, epoch, (u or g or {}).get("rollouts", ""),
                           _cell(u, "distance", 1), _cell(g, "distance", 1),
                           _cell(u, "completion", 3), _cell(g, "completion", 3), done, endings])  # fmt: skip
    _plot(out / FIGURE, table)
    lines = [
        "# Command-guided mode selection",
        "",
        "Route-free checkpoints drive the route-conditioned protocol's routes without seeing "
        "them. *Unguided*: the policy as it is. *Guided*: near each junction of the route the "
        "navigation command (left, straight, right) picks, among the policy's samples, the one "
        "at the command's steering quantile (`d2bc.evaluate.commands`). A deterministic policy "
        "(MSE-BC) cannot be steered this way: its two rows are the same. Mean ± sd over "
        "routes, 95% bootstrap interval of the mean in brackets.",
        "",
        *(f"- {k}: {v}" for k, v in settings.items()),
        "",
        markdown_table(header, lines_rows),
        "",
        f"![route completion]({FIGURE})",
        "",
    ]
    return write_page(out / "guided.md", lines)


def _plot(path: Path, table: dict[tuple, dict[str, dict]]) -> None:
    labels = [f"{m}\n{run} e{epoch} {town}" for (town, m, run, epoch) in table]
    fig, ax = plt.subplots(figsize=(max(4.0, 1.6 * len(labels)), 3.8))
    x = np.arange(len(labels))
    for k, group in enumerate(GROUPS):
        stats = [groups.get(group) for groups in table.values()]
        means = [s["completion_mean"] if s else np.nan for s in stats]
        err = np.array([[s["completion_mean"] - s["completion_ci"][0],
                         s["completion_ci"][1] - s["completion_mean"]] if s else [0, 0]
                        for s in stats]).T  # fmt: skip
        ax.bar(x + (k - 0.5) * 0.38, means, 0.38, yerr=err, capsize=3, label=group)
    ax.set_xticks(x, labels, fontsize=7)
    ax.set_ylabel("route completion")
    ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)
