"""The junction probe's page and figure: pure functions of its tidy tables.

DIR/probe.md                    pooled shares and commitment per checkpoint and town
DIR/probe_pooled.csv            the same, one row per checkpoint, town and scope
DIR/probe_approaches.csv        one row per checkpoint, town and junction approach
DIR/probe_profile.csv           T-stem shares by distance past the junction entry
DIR/figures/probe_t_stems.png   those profiles, one panel per checkpoint

`d2bc probe --closed-loop` (`d2bc.evaluate.closed_loop`):
DIR/closed_loop.md                  per checkpoint and town: passes, their endings, the
                                    samples' split, the executed steering's exits, switches
DIR/closed_loop_pooled.csv          the same, one row per checkpoint, town and scope
DIR/closed_loop_passes.csv          one row per pass of a car through an approach
DIR/figures/closed_loop_t_stems.png the samples' shares on the policy's own T-stem frames

Both write each finished checkpoint and town to DIR/parts/ first (`d2bc.evaluate.parts`), so
a killed probe resumes where it stopped; the tables above are rebuilt from those pieces.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from d2bc.evaluate.closed_loop import LOST_M
from d2bc.report.figures import plt, save_figure
from d2bc.report.tables import markdown_table

SHARE_COLOURS = {
    "left": "#1f77b4",
    "right": "#2ca02c",
    "straight": "#9467bd",
    "averaging": "#d62728",
    "outside": "#7f7f7f",
}


def probe_page(
    pooled_rows: Sequence[dict], settings: dict, coverage_rows: Sequence[dict] = ()
) -> str:
    """Markdown: the pooled table (all approaches, then T-stems), the T-stems apart by how the
    training data took them (`probe.coverage_rows`), and how it was measured."""
    header = ["method", "run", "epoch", "town", "frames of", "scope", "approaches", "frames", "left",
              "right", "straight", "averaging", "outside", "commitment (95% CI)", "coverage",
              "band reading", "s"]  # fmt: skip
    rows = [
        [r["method"], r["run"], r["epoch"], r["town"], r["frame_set"], r["scope"],
         r["approaches"], r.get("frames", 0),
         r["left"], r["right"], r["straight"], r["averaging"], r["outside"],
         f"{r['commitment']:.3f} ({r['ci_low']:.3f}-{r['ci_high']:.3f})",
         _optional(r, "coverage"), _optional(r, "band_commitment"), r["seconds"]]
        for r in pooled_rows
    ]  # fmt: skip
    lines = [
        "# Junction probe",
        "",
        "Open loop at every junction approach with more than one way out: the share of the "
        "steering samples' mass in each exit's mode, between the modes (averaging) or beyond "
        "them (outside), from a mixture of Gaussians fitted to each frame's samples whose "
        "centres are the expert's own steering for each exit, their midpoints and one beyond "
        "each end (only the weights and one shared width are fitted). Commitment is the mass "
        "in some mode: 1 for a 50/50 mixture of the experts, 0 for their mean, with or "
        "without noise up to half the exits' gap. Coverage: how evenly the committed mass "
        "splits over the exits (Pielou's evenness; 1 an even split, 0 one exit only), "
        "meaningful where commitment is high. Band reading: the share of samples inside "
        "bands of a third of the gap around each exit (d2bc 0.2's commitment; a noisy mean "
        "of the exits scores as high as a noisy mixture on it). "
        "Frames of `ambiguous`: the frames that hardly show which exit is being taken (every "
        "exit's recording within 0.5 m and 5 deg over the frame stack: the turn has barely "
        "begun), where the choice is the policy's; `decisive`: every frame where the exits' "
        "expert steering differs by 0.15 or more, including those where the turn is visible "
        "and even a one-mode policy follows it. Confidence intervals: percentile "
        "bootstrap over approaches. `s`: seconds the policy took for all of a town's frames.",
        "",
        markdown_table(header, rows),
        "",
        *(_probe_coverage_lines(coverage_rows) if coverage_rows else []),
        "Settings: " + ", ".join(f"{k} = {v}" for k, v in settings.items()),
        "",
        "![T-stem profiles](figures/probe_t_stems.png)",
        "",
    ]
    return "\n".join(lines)


def closed_loop_page(
    pooled_rows: Sequence[dict],
    outcome_rows: Sequence[dict],
    settings: dict,
    coverage_rows: Sequence[dict] = (),
) -> str:
    """Markdown: per checkpoint and town, the passes and what the policy did on them; then
    the passes by where they went (`closed_loop.outcome_rows`) and the T-stem passes by how
    the training demonstrations took the stem (`closed_loop.coverage_rows`)."""
    header = ["method", "run", "epoch", "town", "scope", "mean distance m", "passes",
              "at approaches", "ended in window", "frames", "samples: between", "samples: split (95% CI)",
              "executed: between", "executed: beyond", "switches per pass (95% CI)",
              "passes with a switch", "s (rollouts + samples)"]  # fmt: skip

    def with_ci(r: dict, name: str) -> str:
        if name not in r or r[name] in ("", None):
            return "-"
        return f"{float(r[name]):.3f} ({float(r[name + '_ci_low']):.3f}-{float(r[name + '_ci_high']):.3f})"

    rows = [
        [r["method"], r["run"], r["epoch"], r["town"], r["scope"], r["mean_distance_m"],
         r["passes"], r.get("distinct_approaches", 0), r.get("ended_in_window", 0), r["frames"], r.get("samples_between", "-"),
         with_ci(r, "samples_split"), r.get("executed_between", "-"),
         r.get("executed_beyond", "-"), with_ci(r, "switches"),
         r.get("passes_with_a_switch", 0), f"{r['rollout_s']:.0f} + {r['probe_s']:.0f}"]
        for r in pooled_rows
    ]  # fmt: skip
    labelled = any(r.get("label") for r in outcome_rows)
    by_outcome_header = ["method", "run", "epoch", "town", "T-stem",
                         *(["command"] if labelled else []), "outcome", "passes",
                         "executed: left", "right", "straight", "between", "beyond",
                         "samples: between", "switches per pass"]  # fmt: skip
    by_outcome = [
        [r["method"], r["run"], r["epoch"], r["town"], "yes" if r["t_stem"] else "no",
         *([r.get("label") or "-"] if labelled else []), r["outcome"], r["passes"], r["executed_left"], r["executed_right"],
         r["executed_straight"], r["executed_between"], r["executed_beyond"],
         r["samples_between"], r["switches"]]
        for r in sorted(outcome_rows, key=lambda r: (str(r["run"]), str(r["epoch"]), r["town"],
                                                     not r["t_stem"], r.get("label", ""),
                                                     r["outcome"]))
    ]  # fmt: skip
    lines = [
        "# Closed-loop junction probe",
        "",
        "The preset's several-start rollouts, watched at every junction approach with more "
        "than one way out: a *pass* is one car's way through one approach, its frames those "
        "in the window (settings) on the car's own states, where the exits' "
        "expert steering (computed from the car's own state) differs by 0.15 or more. Each "
        "steering value, sampled or executed, is read by the exit it chooses: its mode, or "
        "beyond every mode the outer exit on that side; *between* the modes it chooses none. "
        "*Split*: the share of a frame's exit-choosing samples not on its majority exit (0: "
        "all one way; 0.5: an even split). *Beyond*: executed steering outside every mode. "
        "*Switches*: how often the executed steering went from one exit to another within a "
        "pass. *At approaches*: how many distinct approaches the passes were at (a car circling "
        "a block passes the same ones again). *Ended in window*: passes in which the rollout "
        "ended. Means over passes; "
        "intervals: percentile bootstrap over passes.",
        "",
        markdown_table(header, rows),
        "",
        "By where each pass went (the exit whose route the car was nearest at the window's end; "
        f"`lost`: {LOST_M:g} m from every exit's route first; "
        "`ended:` the rollout ended inside the pass; `command`, where shown: the navigation "
        "command active on most of the pass's frames), the mean share of its frames on which "
        "the executed steering chose each exit, chose none (between) or lay beyond every mode:",
        "",
        markdown_table(by_outcome_header, by_outcome),
        "",
        *(_coverage_lines(coverage_rows) if coverage_rows else []),
        "Settings: " + ", ".join(f"{k} = {v}" for k, v in settings.items()),
        "",
        "![closed-loop T-stem profiles](figures/closed_loop_t_stems.png)",
        "",
    ]
    return "\n".join(lines)


def _optional(row: dict, name: str) -> str:
    """A column that folders of d2bc 0.2 lack, as '-' there."""
    value = row.get(name)
    return "-" if value in (None, "") or value != value else f"{float(value):.3f}"


def _probe_coverage_lines(rows: Sequence[dict]) -> list[str]:
    header = ["method", "run", "epoch", "town", "frames of", "stem demonstrated", "T-stems",
              "left", "right", "averaging", "commitment (95% CI)"]  # fmt: skip
    body = [[r["method"], r["run"], r["epoch"], r["town"], r["frame_set"], r["demonstrated"],
             r["approaches"], r["left"], r["right"], r["averaging"],
             f"{r['commitment']:.3f} ({r['ci_low']:.3f}-{r['ci_high']:.3f})"] for r in rows]  # fmt: skip
    return [
        "The T-stems apart by how the policy's training demonstrations took each (both ways, "
        "one way, or neither: `data/coverage.csv` of the store its run trained on; only in the "
        "town it was trained in):",
        "",
        markdown_table(header, body),
        "",
    ]


def _coverage_lines(rows: Sequence[dict]) -> list[str]:
    header = ["method", "run", "epoch", "town", "stem demonstrated", "T-stem passes", "left",
              "right", "lost", "ended in the pass"]  # fmt: skip
    body = [[r["method"], r["run"], r["epoch"], r["town"], r["demonstrated"], r["passes"],
             r["left"], r["right"], r["lost"], r["ended"]] for r in rows]  # fmt: skip
    return [
        "T-stem passes by how the policy's training demonstrations took that stem (both ways, "
        "one way, or neither: `data/coverage.csv` of the store its run trained on; only in the "
        "town it was trained in):",
        "",
        markdown_table(header, body),
        "",
    ]


def plot_profiles(
    path: Path,
    profiles: Sequence[dict],
    bins: np.ndarray,
    title: str = "Junction probe: T-stem approaches",
) -> None:
    """One stacked-share panel per checkpoint: T-stem shares against metres past the entry."""
    if not profiles:
        return
    n = len(profiles)
    cols = min(3, n)
    rows = (n + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.0 * rows), squeeze=False)
    centres = 0.5 * (bins[:-1] + bins[1:])
    for ax, profile in zip(axes.flat, profiles, strict=False):
        shares = np.nan_to_num(np.asarray(profile["shares"], float))
        ax.stackplot(centres, shares.T, colors=list(SHARE_COLOURS.values()),
                     labels=list(SHARE_COLOURS), alpha=0.85)  # fmt: skip
        ax.set_title(profile["title"], fontsize=9)
        ax.set_xlim(bins[0], bins[-1])
        ax.set_ylim(0, 1)
        ax.axvline(0.0, color="black", lw=0.8, ls="--")
        ax.set_xlabel("metres past the junction entry")
        ax.set_ylabel("share of samples")
    for ax in list(axes.flat)[n:]:
        ax.axis("off")
    axes.flat[0].legend(loc="lower left", fontsize=7)
    fig.suptitle(title, fontsize=10)
    save_figure(fig, path)
