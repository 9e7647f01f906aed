"""Tables and figures of the CARLA experiments, and their report page (paper Tables 5-6, Figs. 3-6).

Everything here is computed from the sweep's tidy rollout log and saved trajectories, so a
report can be rewritten at any time, also while a sweep is still running.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from d2bc.compat import precision_ran_at, rollout_value
from d2bc.envs.driving.bev import TownRaster
from d2bc.envs.driving.env import load_town
from d2bc.envs.driving.junctions import coverage_summary
from d2bc.errors import D2BCError
from d2bc.evaluate.checkpoints import checkpoint_table, csv_rows
from d2bc.evaluate.stats import bootstrap_ci
from d2bc.evaluate.sweep import RolloutLog, load_trajectory
from d2bc.policies.registry import method_order
from d2bc.report import paper_values
from d2bc.report.figures import save_figure
from d2bc.report.route import (
    ended_table,
    has_paper_columns,
    own_route_table,
    route_best,
    route_table,
)
from d2bc.report.seeds import Headline
from d2bc.report.tables import markdown_table, read_csv, write_csv, write_page
from d2bc.report.training import last_generative_loss, training_section
from d2bc.runs import RunDir

METHOD_ORDER = method_order()
COLOURS = {m: f"C{i}" for i, m in enumerate(METHOD_ORDER)}  # tab:blue, tab:orange, tab:green, ...
# Background, road, lane boundary, broken marking (bev's labels).
MAP_COLOURS = np.array(
    [[255, 255, 255], [214, 214, 222], [150, 150, 160], [150, 150, 160]], np.uint8
)


def _base_method(name: str) -> str:
    """A variant's method: "Diffusion-2BC (cosine)" -> "Diffusion-2BC"."""
    return name.split(" (")[0]


def _ordered(names) -> list[str]:
    """Method names in registration order, each method's variants ("Diffusion-2BC (cosine)")
    after it, unknown names last."""

    def key(name: str) -> tuple[int, str]:
        base = _base_method(name)
        return (METHOD_ORDER.index(base) if base in METHOD_ORDER else len(METHOD_ORDER), name)

    return sorted(set(names), key=key)


def _methods(rows: Sequence[dict]) -> list[str]:
    return _ordered(r["method"] for r in rows)


def _map_axes(ax, raster: TownRaster, trajectories: Sequence[np.ndarray], margin_m: float | None):
    """Draw the town (light grey roads) and zoom to the trajectories plus `margin_m`."""
    ax.imshow(MAP_COLOURS[raster.labels], interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([])
    if margin_m is not None and trajectories:
        px = np.concatenate([raster.to_pixels(t) for t in trajectories if len(t)])
        pad = margin_m * raster.ppm
        ax.set_xlim(px[:, 0].min() - pad, px[:, 0].max() + pad)
        ax.set_ylim(px[:, 1].max() + pad, px[:, 1].min() - pad)


def plot_dataset(path: Path, raster: TownRaster, trajectories: Sequence[np.ndarray], title: str):
    """Paper Fig. 3: every expert trajectory of a dataset on the town map."""
    fig, ax = plt.subplots(figsize=(7, 7))
    _map_axes(ax, raster, trajectories, None)
    cmap = plt.get_cmap("turbo")
    for i, t in enumerate(trajectories):
        px = raster.to_pixels(t)
        ax.plot(px[:, 0], px[:, 1], color=cmap(i / max(len(trajectories) - 1, 1)), lw=1.2)
        ax.plot(*px[0], "o", color=cmap(i / max(len(trajectories) - 1, 1)), ms=3)
    ax.set_title(title, fontsize=9)
    save_figure(fig, path)


def plot_offsets(path: Path, offsets: dict[str, np.ndarray], title: str) -> None:
    """Histograms of the demonstrations' lateral offset and heading error, clean against
    perturbed episodes (`demonstrations.lane_offsets`)."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for ax, name, unit in ((axes[0], "lateral_m", "lateral offset from the lane centre (m)"),
                           (axes[1], "heading_deg", "heading error against the lane (deg)")):  # fmt: skip
        values = [offsets.get(f"{k}_{name}", np.zeros(0)) for k in ("clean", "perturbed")]
        hi = max((float(np.abs(v).max()) for v in values if len(v)), default=1.0)
        bins = np.linspace(-hi, hi, 61)
        for kind, v, colour in zip(("clean", "perturbed"), values, ("C0", "C3"), strict=True):
            if len(v):
                ax.hist(v, bins=bins, density=True, histtype="step", lw=1.4, color=colour,
                        label=f"{kind} ({len(v)} steps)")  # fmt: skip
        ax.set_yscale("log")
        ax.set_xlabel(unit)
        ax.legend(fontsize=8)
    axes[0].set_ylabel("density (log)")
    fig.suptitle(title + " (outside junctions)", fontsize=10)
    save_figure(fig, path)


def plot_curves(path: Path, rows: Sequence[dict], metric: str, ylabel: str, title: str) -> None:
    """Paper Fig. 4: a metric against epoch per method, pooled over runs and rollouts: the mean,
    a +-1 std band and a lighter min-max band."""
    fig, ax = plt.subplots(figsize=(6.4, 3.8))
    for method in _methods(rows):
        by_epoch: dict[int, list[float]] = defaultdict(list)
        for r in rows:
            if r["method"] == method:
                by_epoch[int(r["epoch"])].append(float(r[metric]))
        epochs = sorted(by_epoch)
        values = [np.array(by_epoch[e]) for e in epochs]
        mean = np.array([v.mean() for v in values])
        std = np.array([v.std() for v in values])
        colour = COLOURS.get(method)
        ax.plot(epochs, mean, "o-", color=colour, label=method, ms=3)
        ax.fill_between(epochs, mean - std, mean + std, color=colour, alpha=0.25, lw=0)
        lo, hi = [v.min() for v in values], [v.max() for v in values]
        ax.fill_between(epochs, lo, hi, color=colour, alpha=0.08, lw=0)
    ax.set_xlabel("epoch")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    save_figure(fig, path)


def plot_top(path: Path, rows: Sequence[dict], title: str) -> None:
    """Paper Fig. 5 / S3: each method's selected checkpoints, mean distance with min-max bounds."""
    methods = _methods(rows)
    fig, axes = plt.subplots(1, len(methods), figsize=(3.4 * len(methods), 3.2), squeeze=False)
    for ax, method in zip(axes[0], methods, strict=True):
        groups: dict[tuple[str, int], list[float]] = defaultdict(list)
        for r in rows:
            if r["method"] == method:
                groups[(r["run"], int(r["epoch"]))].append(float(r["distance_m"]))
        keys = sorted(groups, key=lambda k: (k[1], k[0]))
        values = [np.array(groups[k]) for k in keys]
        mean = np.array([v.mean() for v in values])
        err = np.maximum(0.0, [mean - [v.min() for v in values], [v.max() for v in values] - mean])
        labels = [
            f"ep {e}" + (f"\n{run}" if len({k[0] for k in keys}) > 1 else "") for run, e in keys
        ]
        ax.bar(range(len(keys)), mean, yerr=err, color=COLOURS.get(method), alpha=0.8, capsize=4)
        ax.set_xticks(range(len(keys)), labels, fontsize=7)
        ax.set_title(method, fontsize=9)
        ax.set_ylabel("distance (m)")
        ax.grid(axis="y", alpha=0.3)
    fig.suptitle(title, fontsize=9)
    save_figure(fig, path)


def plot_overlay(
    path: Path, raster: TownRaster, panels: Sequence[tuple[str, list[np.ndarray]]], title: str
) -> None:
    """Paper Fig. 6: the trajectories of repeated rollouts from one start, one panel per method."""
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 4), squeeze=False)
    for ax, (label, trajectories) in zip(axes[0], panels, strict=True):
        _map_axes(ax, raster, trajectories, 25.0)
        cmap = plt.get_cmap("tab10")
        for i, t in enumerate(trajectories):
            px = raster.to_pixels(t)
            ax.plot(px[:, 0], px[:, 1], color=cmap(i % 10), lw=1.4, alpha=0.8)
            ax.plot(*px[-1], "x", color=cmap(i % 10), ms=5)
        if trajectories:
            ax.plot(*raster.to_pixels(trajectories[0][0]), "ko", ms=5)
        ax.set_title(label, fontsize=8)
    fig.suptitle(title, fontsize=9)
    save_figure(fig, path)


# ---------------------------------------------------------------------- summaries
def group_table(table: Sequence[dict], prefix: str, label: str) -> str:
    """The rows of every `prefix`-* group (other termination variants, other samplers): one line
    per group, town and method, with distance, jitter and endings."""
    rows = sorted(
        (r for r in table if str(r["group"]).startswith(prefix)),
        key=lambda r: (r["group"], r["town"], r["method"]),
    )
    if not rows:
        return ""
    header = [label, "town", "method", "checkpoint", "mean distance (m)", "min-max",
              "steer jitter", "endings"]  # fmt: skip
    cells = [[str(r["group"])[len(prefix):], r["town"], r["method"],
              f"{r['run']} epoch {r['epoch']}",
              f"{r['distance_mean']:.1f} ± {r['distance_std']:.1f}",
              f"{r['distance_min']:.1f}-{r['distance_max']:.1f}", f"{r['steer_jitter']:.3f}",
              " ".join(f"{k}:{v}" for k, v in sorted(r["endings"].items()))]
             for r in rows]  # fmt: skip
    return markdown_table(header, cells)


def endings_table(table: Sequence[dict], group: str = "sweep") -> str:
    """Per method over its whole sweep: how rollouts ended, and the mean steering jitter."""
    by_method: dict[str, dict] = {}
    for r in table:
        if r["group"] != group:
            continue
        entry = by_method.setdefault(r["method"], {"endings": Counter(), "jitter": []})
        entry["endings"] += r["endings"]
        entry["jitter"].append(float(r["steer_jitter"]))
    rows = [[method, _counts(by_method[method]["endings"]),
             f"{np.nanmean(by_method[method]['jitter']):.3f}"]
            for method in _ordered(by_method)]  # fmt: skip
    return markdown_table(["method", "endings over the sweep", "mean steer jitter"], rows)


def _counts(counts: Counter, most: int | None = None) -> str:
    """ "collision 3, horizon 2": by name, or the `most` common first."""
    items = counts.most_common(most) if most else sorted(counts.items())
    return ", ".join(f"{k} {v}" for k, v in items)


def multistart_table(rows: Sequence[dict]) -> str:
    """The multi-start protocol (group multistart): per method and town, the mean distance with
    a 95% bootstrap interval over starts, each start's mean, how the rollouts ended and near
    which junctions."""
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for r in rows:
        if r["group"] == "multistart":
            groups[(r["method"], r["town"], r["run"], int(r["epoch"]))].append(r)
    if not groups:
        return ""
    header = ["method", "town", "checkpoint", "starts x rollouts", "mean distance (m), 95% CI",
              "kerb line", "per start (m)", "endings", "early endings near"]  # fmt: skip
    cells = []
    order = {m: i for i, m in enumerate(_ordered(k[0] for k in groups))}
    for (method, town, run, epoch), items in sorted(
        groups.items(), key=lambda kv: (order.get(kv[0][0], 99), kv[0][1:])
    ):
        by_start: dict[str, list[float]] = defaultdict(list)
        for r in items:
            by_start[r["route"]].append(float(r["distance_m"]))
        starts = sorted(by_start, key=lambda s: int(s.rpartition("-")[2] or 0))
        means = np.array([np.mean(by_start[s]) for s in starts])
        lo, hi = bootstrap_ci(means)
        kerb = [rollout_value(r, "kerb_distance_m") for r in items]
        kerb_mean = f"{np.mean([float(k) for k in kerb]):.1f}" if "" not in kerb else ""
        endings = Counter(r["ending"] for r in items)
        near = Counter(f"j{r['end_junction']}" for r in items
                       if r["ending"] != "horizon" and str(r.get("end_junction", "-1")) != "-1")  # fmt: skip
        cells.append([method, town, f"{run} epoch {epoch}",
                      f"{len(starts)} x {len(items) // max(len(starts), 1)}",
                      f"{means.mean():.1f} ({lo:.1f}-{hi:.1f})", kerb_mean,
                      " / ".join(f"{m:.0f}" for m in means), _counts(endings),
                      _counts(near, 3) or "none"])  # fmt: skip
    return markdown_table(header, cells)


def collision_lines_table(table: Sequence[dict], group: str = "sweep") -> str:
    """Per method and town: the peak mean distance over its checkpoints with the collision
    line at the roadside (the run's) and at the kerb (each rollout's `kerb_distance_m`), and
    the junctions near which the sweep's early endings lay."""
    header = ["method", "town", "peak mean distance (m), roadside line", "peak, kerb line",
              "early endings near junctions"]  # fmt: skip
    cells = []
    for method in _ordered(r["method"] for r in table):
        for town in ("Town01", "Town02"):
            rows = [r for r in table if r["group"] == group and r["method"] == method
                    and r["town"] == town and "kerb_distance_mean" in r]  # fmt: skip
            if not rows:
                continue
            road = max(rows, key=lambda r: (r["distance_mean"], -r["epoch"]))
            kerb = max(rows, key=lambda r: (r["kerb_distance_mean"], -r["epoch"]))
            near = _counts(sum((r["end_junctions"] for r in rows), Counter()), 4) or "none"
            cells.append([method, town, f"{road['distance_mean']:.1f} (epoch {road['epoch']})",
                          f"{kerb['kerb_distance_mean']:.1f} (epoch {kerb['epoch']})", near])  # fmt: skip
    return markdown_table(header, cells) if cells else ""


def _pm(values: np.ndarray) -> str:
    return f"{values.mean():.2f} ± {values.std():.2f}"


def _ranked(table: Sequence[dict], group: str, town: str, method: str) -> list[dict]:
    """A method's checkpoints in one group and town, best first by the paper's rule (the
    highest mean distance; the earlier epoch between equal means)."""
    rows = [r for r in table if (r["group"], r["town"], r["method"]) == (group, town, method)]
    return sorted(rows, key=lambda r: (-r["distance_mean"], r["epoch"]))


def _best(table: Sequence[dict], group: str, town: str, method: str) -> dict | None:
    ranked = _ranked(table, group, town, method)
    return ranked[0] if ranked else None


def tie_margin(best: dict, second: dict) -> float:
    """The margin under which the paper's rule picks between ties: the 95% half-width of the
    difference of the two checkpoints' mean distances (Welch: 1.96 times the root of the
    summed squared standard errors over their rollouts), at least 1% of the better mean.
    This project's rule, fixed before any study result."""
    se2 = sum(
        float(r["distance_std"]) ** 2 / max(int(r["rollouts"]) - 1, 1) for r in (best, second)
    )
    return max(1.96 * float(np.sqrt(se2)), 0.01 * float(best["distance_mean"]))


def selection_note(table: Sequence[dict], group: str, town: str, method: str) -> str:
    """'tie with ep N (difference d < margin m)' when the paper's rule's top two lie within
    `tie_margin`, else 'clear of ep N (d >= m)'; '' with one checkpoint."""
    ranked = _ranked(table, group, town, method)
    if len(ranked) < 2:
        return ""
    best, second = ranked[:2]
    gap = float(best["distance_mean"] - second["distance_mean"])
    margin = tie_margin(best, second)
    if gap < margin:
        return f"tie with ep {second['epoch']} ({gap:.1f} < {margin:.1f} m)"
    return f"clear of ep {second['epoch']} ({gap:.1f} >= {margin:.1f} m)"


def _last(table: Sequence[dict], group: str, town: str, method: str) -> dict | None:
    """A method's checkpoint of the last epoch its runs share in this group and town (the
    fixed-epoch comparison beside the paper's rule); its first run's where several ran."""
    rows = [r for r in table if (r["group"], r["town"], r["method"]) == (group, town, method)]
    if not rows:
        return None
    last = max(int(r["epoch"]) for r in rows)
    return min((r for r in rows if int(r["epoch"]) == last), key=lambda r: str(r["run"]))


FREE_ROWS = (  # (label, cell formatter, index into paper_values.FREE's tuple for that town or None)
    ("mean distance (m)", lambda b: f"{b['distance_mean']:.1f}", 0),
    ("min-max at it (m)", lambda b: f"{b['distance_min']:.1f}-{b['distance_max']:.1f}", 1),
    ("checkpoint", lambda b: f"{b['run']} ep {b['epoch']}", None),
    ("the rule's top two", lambda b: b.get("selection", ""), None),
    ("distinct decision sequences", lambda b: f"{b['distinct_sequences']}/{b['rollouts']}", None),
    ("route entropy (bits)", lambda b: f"{b['route_entropy_bits']:.2f}", None),
    ("mean pairwise distance (m)", lambda b: f"{b['mean_pairwise_distance_m']:.1f}", None),
)


def free_table(table: Sequence[dict]) -> str:
    """Table 6, metrics as rows and methods as columns, each beside the paper's value.

    Town01: the checkpoint with the highest mean distance over the whole sweep; Town02: the
    highest mean among the transferred checkpoints.
    """
    methods = _ordered(r["method"] for r in table)
    header = ["town", "metric"] + [x for m in methods for x in (m, "paper")]
    lines = []
    for town, group, offset in (("Town01", "sweep", 0), ("Town02", "transfer", 2)):
        best = {m: _best(table, group, town, m) for m in methods}
        for m in methods:
            if best[m]:
                best[m] = {**best[m], "selection": selection_note(table, group, town, m)}
        for label, fmt, paper_index in FREE_ROWS:
            cells = []
            for m in methods:
                paper = paper_values.FREE.get(m)
                cells.append(fmt(best[m]) if best[m] and label_ok(best[m], label) else "")
                cells.append(
                    "" if paper is None or paper_index is None else paper[offset + paper_index]
                )
            lines.append([town, label, *cells])
        if group == "sweep":  # every checkpoint was driven: the same epoch for every method
            last = {m: _last(table, group, town, m) for m in methods}
            cells = [x for m in methods for x in (
                f"{last[m]['distance_mean']:.1f} (ep {last[m]['epoch']})" if last[m] else "", "")]  # fmt: skip
            lines.append([town, "mean distance at the last epoch (m)", *cells])
    return markdown_table(header, lines)


def label_ok(row: dict, label: str) -> bool:
    """Diversity rows exist only where the table was computed with diversity."""
    return "distinct_sequences" in row or label in (
        "mean distance (m)",
        "min-max at it (m)",
        "checkpoint",
        "the rule's top two",
    )


def _checkpoint(out: Path, row: dict) -> Path:
    return RunDir(out / "runs" / str(row["run"])).checkpoint(int(row["epoch"]))


def headline(out: Path, route_conditioned: bool) -> list[Headline]:
    """The main table's numbers for `d2bc seeds`: Table 5's distance and completion, or Table 6's
    Town01 peak and Town02 best mean distance; the best checkpoint under the other termination
    variants; each method's mean steering jitter."""
    log = RolloutLog(out)
    if not log.rows:
        raise D2BCError(f"{out / 'rollouts.jsonl'}: no rollouts yet; run `d2bc evaluate` first")
    table = checkpoint_table(out, log.rows, None, with_diversity=False)
    found: list[Headline] = []
    sweep = log.select("sweep", "Town01")
    best_route = route_best(sweep) if route_conditioned else {}
    ran_at = "/".join(sorted({precision_ran_at(r, _checkpoint(out, r)) for r in sweep} - {""}))
    for method in _methods(sweep):
        if route_conditioned:
            best, by_epoch = best_route[method]
            items = by_epoch[best]
            p = paper_values.ROUTE.get(method)
            found += [
                Headline(method, "Table 5 distance (m)",
                         float(np.mean([float(r["distance_m"]) for r in items])),
                         f"{p[1]:.2f} ± {p[2]:.2f}" if p else ""),
                Headline(method, "Table 5 completion",
                         float(np.mean([float(r["completion"]) for r in items])),
                         f"{p[3]:.2f} ± {p[4]:.2f}" if p else ""),
            ]  # fmt: skip
            if has_paper_columns(items):  # another variant ran: the paper rule's, same rollouts
                found += [
                    Headline(method, "Table 5 completion, paper rule",
                             float(np.mean([float(r["paper_completion"]) for r in items]))),
                    Headline(method, "Table 5 route completion",
                             float(np.mean([float(r["route_completion"]) for r in items]))),
                ]  # fmt: skip
        else:
            p = paper_values.FREE.get(method)
            for town, group, index in (("Town01", "sweep", 0), ("Town02", "transfer", 2)):
                best = _best(table, group, town, method)
                if best is not None:
                    label = f"{town} {'peak' if group == 'sweep' else 'best'} distance (m)"
                    found.append(Headline(method, label, float(best["distance_mean"]),
                                          format(p[index], "g") if p else ""))  # fmt: skip
        for r in table:  # the best Town01 checkpoint re-driven under the other variants
            if str(r["group"]).startswith("variant-") and (r["town"], r["method"]) == (
                "Town01",
                method,
            ):
                variant = str(r["group"])[len("variant-") :]
                found.append(Headline(method, f"Town01, {variant} variant (m)",
                                      float(r["distance_mean"])))  # fmt: skip
        jitter = [r["steer_jitter"] for r in table
                  if (r["group"], r["town"], r["method"]) == ("sweep", "Town01", method)]  # fmt: skip
        found.append(Headline(method, "steer jitter (sweep)", float(np.nanmean(jitter))))
        if not route_conditioned and (peak := _best(table, "sweep", "Town01", method)):
            for town in ("Town01", "Town02"):
                if several := _best(table, "multistart", town, method):
                    found.append(Headline(method, f"{town}, several starts (m)",
                                          float(several["distance_mean"])))  # fmt: skip
            found += junction_headlines(out, method, (str(peak["run"]), int(peak["epoch"])))
            if (loss := last_generative_loss(out, str(peak["run"]))) is not None:
                found.append(Headline(method, "generative loss, last training epoch", loss))
    found += data_headlines(out)
    return [replace(h, precision=ran_at) for h in found]


DATA_ROW = "demonstrations (the seed's data)"


def data_headlines(out: Path) -> list[Headline]:
    """What the folder's demonstrations cover (DIR/data/coverage.csv, where it is kept): each
    seed collects its own data, so the spread over seeds is partly the data's."""
    file = out / "data" / "coverage.csv"
    if not file.is_file():
        return []
    rows = [{**r, "t_stem": r["t_stem"] == "True", "demos": int(r["demos"]),
             "exits_demonstrated": int(r["exits_demonstrated"])} for r in read_csv(file)]  # fmt: skip
    summary = coverage_summary(rows, starts_in_junction=0)
    return [
        Headline(DATA_ROW, "T-stems shown both ways", float(summary["t_stems_both_ways"])),
        Headline(DATA_ROW, "approaches with every exit shown",
                 float(summary["approaches_every_exit"])),
    ]  # fmt: skip


def _rows_if_written(path: Path, columns: dict[str, type]) -> list[dict]:
    """A probe table `evaluate` wrote (checked by `read_csv`), or none where it ran no probe
    or the probe found nothing (no pass through an approach: the file has no header)."""
    if not path.is_file() or not read_csv(path):
        return []
    return read_csv(path, columns)


def junction_headlines(out: Path, method: str, peak: tuple[str, int]) -> list[Headline]:
    """The junction probes' numbers at a method's Town01 peak checkpoint, where `evaluate` ran
    them (`probe`, `closed_loop_probe`): the open-loop T-stem commitment (and, from probes of
    the mode measure, coverage) on ambiguous frames per town, and how its closed-loop T-stem
    passes ended, both towns pooled."""
    found = []

    def at_peak(r: dict) -> bool:
        return (r["method"], r["run"], int(r["epoch"])) == (method, *peak)

    who = {"method": str, "run": str, "epoch": int}
    pooled = {**who, "town": str, "frame_set": str, "scope": str, "commitment": float}
    for r in _rows_if_written(out / "probe" / "probe_pooled.csv", pooled):
        if at_peak(r) and (r["frame_set"], r["scope"]) == ("ambiguous", "t_stems"):
            found.append(Headline(method, f"{r['town']}, T-stem commitment (open loop)",
                                  float(r["commitment"])))  # fmt: skip
            if r.get("coverage", "") != "":  # written since the mode measure
                found.append(Headline(method, f"{r['town']}, T-stem coverage (open loop)",
                                      float(r["coverage"])))  # fmt: skip
    passes = {**who, "t_stem": str, "outcome": str, "executed_between": float}
    stems = [r for r in _rows_if_written(out / "closed-loop" / "closed_loop_passes.csv", passes)
             if at_peak(r) and r["t_stem"] == "True"]  # fmt: skip
    if stems:
        found.append(Headline(method, "T-stem passes (closed loop)", float(len(stems))))
        for outcome in ("left", "right", "lost"):
            share = np.mean([r["outcome"] == outcome for r in stems])
            found.append(Headline(method, f"T-stem passes {outcome} (closed loop share)",
                                  float(share)))  # fmt: skip
        between = np.mean([float(r["executed_between"]) for r in stems])
        found.append(Headline(method, "T-stem steering between exits (closed loop share)",
                              float(between)))  # fmt: skip
    return found


def compute_table(out: Path) -> str:
    path = out / "compute.json"
    if not path.is_file():
        return "(no compute.json yet)"
    data = json.loads(path.read_text())
    lines = []
    for method in _ordered(data["methods"]):  # every timed method; the paper's where it has one
        entry = data["methods"][method]
        paper = paper_values.COMPUTE.get(_base_method(method))
        speed = f"{entry['inference_s_per_100_steps']:.2f} s"
        if "inference_precision" in entry:  # absent in folders written before it was kept
            speed += f" ({entry['inference_precision']})"
        theirs = (f"{paper[0]} min", f"{paper[1]} s") if paper else ("", "")
        lines.append([method, f"{entry['train_s_per_10_epochs']:.0f} s", speed, *theirs])
    header = [
        "method",
        "train / 10 epochs",
        "inference / 100 steps",
        "paper train",
        "paper inference",
    ]
    return f"Measured on {data['hardware']}; paper on an RTX 3060.\n\n" + markdown_table(
        header, lines
    )


def write_report(out: Path, name: str, route_conditioned: bool, data_dir: str | None) -> Path:
    """out/report.md, rollouts.csv, checkpoints.csv and the figures, from the rollout log."""
    log = RolloutLog(out)
    if not log.rows:
        raise D2BCError(f"{out / 'rollouts.jsonl'}: no rollouts yet; run `d2bc evaluate {name}`")
    write_csv(out / "rollouts.csv", log.rows)
    table = checkpoint_table(out, log.rows, data_dir, with_diversity=not route_conditioned)
    write_csv(out / "checkpoints.csv", csv_rows(table))
    sweep_rows = log.select("sweep", "Town01")
    lines = [
        f"# {name}",
        "",
        *main_table_section(sweep_rows, table, route_conditioned, log.select("own-route")),
        *analysis_sections(log.rows, table, sweep_rows),
        *training_section(
            out, {r["run"]: r["method"] for r in log.rows}, f"{name}: training, per run"
        ),
        "## Compute",
        "",
        compute_table(out),
        "",
        "## Figures",
        "",
        *figures_section(out, log, sweep_rows, route_conditioned, data_dir),
    ]
    return write_page(out / "report.md", lines)


def main_table_section(sweep_rows: list[dict], table: list[dict], route_conditioned: bool,
                       own_rows: Sequence[dict] = ()):  # fmt: skip
    """Table 5 or Table 6 with what it measures (Table 5: with where the rollouts ended and
    the policies on their own training route, where those ran)."""
    horizon = sweep_rows[0].get("horizon", "?")
    if route_conditioned:
        text, picked = route_table(sweep_rows)
        variant = rollout_value(sweep_rows[0], "termination")
        lines = [
            "## Table 5: route-conditioned evaluation",
            "",
            f"Per method, the epoch with the highest mean completion (fraction of the {horizon}-step "
            "horizon), pooled over its training runs and random Town01 routes; ± is the sample "
            "standard deviation over those rollouts. Route completion: the share of each route "
            "driven (a car standing still scores 0 there, but 0.30 of the horizon after 900 "
            "blocked steps). Paper values beside (3,000-step horizon). Driving "
            "score: the CARLA Leaderboard 1.0 formula (route completion % x infraction "
            "penalty, its coefficients: `d2bc.evaluate.driving_score`) on these episodes, which "
            "end at their first infraction and meet no traffic: not a Leaderboard result.",
            "",
        ]
        if has_paper_columns(sweep_rows):
            lines += [f"The rollouts ran under the **{variant}** termination; the *paper rule* "
                      "columns are the same rollouts cut where the paper's rule (every "
                      "criterion ends an episode) would have ended them: both rules from one "
                      "set of rollouts.", ""]  # fmt: skip
        lines += [text, ""]
        ended = ended_table(sweep_rows)
        if ended:
            lines += ["## Where the rollouts ended", "",
                      "Along each route (`d2bc.envs.driving.manoeuvres`): near the start (under "
                      "15 m driven), on a straight road, at a left or right junction turn or a "
                      "straight crossing (8 m before its entry to 8 m past its exit), or on a "
                      "left or right curve outside junctions.", "", f"Under the {variant} "
                      "termination:", "", ended, ""]  # fmt: skip
            paper = ended_table(sweep_rows, paper=True)
            if paper:
                lines += ["Where the paper's rule would have ended the same rollouts:", "",
                          paper, ""]  # fmt: skip
        own = own_route_table(own_rows, picked)
        if own:
            lines += ["## On its own training route", "",
                      "Each policy on the whole route its demonstrations were recorded on: one "
                      "that fails here fails by compounding error, not by generalising to new "
                      "routes.", "", own, ""]  # fmt: skip
        return lines
    return [
        "## Table 6: route-free, Town01 -> Town02",
        "",
        f"Rollouts from one fixed start per town ({horizon}-step horizon). Town01: the checkpoint "
        "with the highest mean distance; Town02: the highest mean among the top Town01 "
        "checkpoints, evaluated unchanged. Our distances are metres; the paper's are a "
        "simulator coordinate sum. Decision sequences: the junction manoeuvres of each rollout. "
        "*The rule's top two*: whether the chosen checkpoint's mean beats the runner-up's by "
        "more than the margin (the 95% half-width of their difference over rollouts, at least "
        "1% of the mean); a tie means the rule chose by chance, so compare methods also at the "
        "last epoch (the last row), where every method is read at the same training length.",
        "",
        free_table(table),
        "",
    ]


def _tag(sweep_rows: list[dict]) -> str:
    """The figures' subtitle: which testbed and termination variant they show."""
    testbed = rollout_value(sweep_rows[0], "testbed")
    return f"\n[{testbed} testbed, {rollout_value(sweep_rows[0], 'termination')} termination]"


def analysis_sections(rows: list[dict], table: list[dict], sweep_rows: list[dict]) -> list[str]:
    """Beyond the paper's tables: endings, several starts, collision lines, the other
    termination variant and the samplers (each section only where its rollout group ran)."""
    variant = rollout_value(sweep_rows[0], "termination")
    testbed = rollout_value(sweep_rows[0], "testbed")
    lines = [
        f"Termination variant of the tables above: **{variant}**; testbed: **{testbed}** "
        "(`d2bc.envs.driving.infractions`, `d2bc.envs.driving.vehicle`).",
        "",
        "## Endings and steering jitter",
        "",
        "How the sweep's rollouts ended, and the mean absolute step-to-step change of the "
        "commanded steering (per rollout, averaged over checkpoints).",
        "",
        endings_table(table),
        "",
    ]
    several = multistart_table(rows)
    if several:
        lines += ["## Several starts", "",
                  "Beside the paper's one fixed start: each method's best Town01 checkpoint "
                  "driven from seeded starts spread over each town (`multi_start` of the "
                  "preset: starts x rollouts each). The interval is a percentile bootstrap "
                  "over starts.", "", several, ""]  # fmt: skip
    lines_table = collision_lines_table(table)
    if lines_table:
        lines += ["## Collision at the roadside or at the kerb", "",
                  "The same rollouts, scored with the collision line at the buildings (4.3 m "
                  "past the lane edge, this testbed's default) and at the kerb (0.3 m: where "
                  "Roach's collision test, which keeps sidewalk contacts, would likely have "
                  "ended them; `d2bc.envs.driving.infractions`). Early endings: the junction "
                  "within 8 m of where a rollout ended before the horizon.", "",
                  lines_table, ""]  # fmt: skip
    variants = group_table(table, "variant-", "termination")
    if variants:
        lines += ["## The other termination variant", "",
                  "Each method's best Town01 checkpoint, driven again under the other variant.", "",
                  variants, ""]  # fmt: skip
    sampled = {
        (r["method"], r["run"], r["epoch"]) for r in table if str(r["group"]).startswith("sampler-")
    }
    native = [
        {**r, "group": f"sampler-{r['sampler']} (the sweep)"}
        for r in table
        if r["group"] == "sweep" and (r["method"], r["run"], r["epoch"]) in sampled
    ]
    samplers = group_table([*table, *native], "sampler-", "sampler")
    if samplers:
        lines += ["## Samplers", "",
                  "Each diffusion method's best Town01 checkpoint with DDPM (M = 0), Diffusion-X "
                  "M = 16 (the authors' CARLA sampler) and DDIM with 10 steps.", "",
                  samplers, ""]  # fmt: skip
    return lines


def figures_section(out: Path, log: RolloutLog, sweep_rows: list[dict], route_conditioned: bool,
                    data_dir: str | None) -> list[str]:  # fmt: skip
    """Draws the figures (learning curves; route-free: the selected checkpoints and the
    overlays of Fig. 6) and returns their Markdown."""
    figures, tag = out / "figures", _tag(sweep_rows)
    lines: list[str] = []
    plot_curves(figures / "distance_vs_epoch.png", sweep_rows, "distance_m", "distance (m)",
                f"Town01: distance before termination (mean, ±1 std, min-max){tag}")  # fmt: skip
    plot_curves(figures / "completion_vs_epoch.png", sweep_rows, "completion",
                "fraction of horizon", f"Town01: fraction of the horizon completed{tag}")  # fmt: skip
    lines += ["![distance](figures/distance_vs_epoch.png)", "",
              "![completion](figures/completion_vs_epoch.png)", ""]  # fmt: skip
    if (figures / "dataset_routes.png").is_file():
        lines += ["![dataset](figures/dataset_routes.png)", ""]
    if (figures / "dataset_offsets.png").is_file():  # recovery demonstrations
        lines += ["![offsets](figures/dataset_offsets.png)", ""]
    if not route_conditioned:
        selection = json.loads((out / "selection.json").read_text())
        chosen = {(m, run, e) for m, keys in selection.items() for run, e in keys}
        top01 = [r for r in sweep_rows if (r["method"], r["run"], int(r["epoch"])) in chosen]
        plot_top(
            figures / "top_town01.png",
            top01,
            f"Town01: the selected checkpoints (Supp. Fig. S3){tag}",
        )
        plot_top(figures / "top_town02.png", log.select("transfer", "Town02"),
                 f"Town02: the same checkpoints, unchanged (Fig. 5){tag}")  # fmt: skip
        lines += [
            "![top Town01](figures/top_town01.png)",
            "",
            "![top Town02](figures/top_town02.png)",
            "",
        ]
        for town in ("Town01", "Town02"):
            overlay = log.select("overlay", town)
            if not overlay:
                continue
            _, raster = load_town(town, data_dir)
            panels = []
            for method in _methods(overlay):
                items = [r for r in overlay if r["method"] == method]
                trajectories = [load_trajectory(out, r["trajectory"]) for r in items]
                panels.append(
                    (f"{method}, {items[0]['run']} epoch {items[0]['epoch']}", trajectories)
                )
            figure = figures / f"overlay_{town.lower()}.png"
            plot_overlay(
                figure,
                raster,
                panels,
                f"{town}: {len(panels[0][1])} rollouts from one start (Fig. 6){tag}",
            )
            lines += [f"![overlay {town}](figures/{figure.name})", ""]
    return lines
