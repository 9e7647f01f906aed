"""Across seeds: an experiment's headline numbers from several `reproduce` folders, side by side.

One seed on one machine is not a result. `d2bc seeds EXPERIMENT DIR DIR ... --out OUT` checks
every folder's experiment.json first (the same experiment, preset and settings; a different
seed each; presets of one ablation, as `quick-ablation-core` and `quick-ablation`, may differ
in which variants they ran, as long as every variant two folders share is the same one, and
each row then takes the seeds that ran it; one seed may come in parts, folders of that seed
with no variant in common, as `reproduce --variants` writes them), then asks the experiment
for each folder's headline numbers (`Experiment.headline`) and writes

    OUT/seeds.csv           one line per (row, metric, seed): the value, the folder it came from
    OUT/seeds.md            at a glance, metrics down and rows across (mean ± sd, seeds); then
                            per row and metric: each seed's value, the mean, the sample standard
                            deviation over seeds (n - 1) and the min-max, the paper's value beside
    OUT/figures/seeds.png   one panel per metric: each seed's value and the mean
    OUT/figures/training.png  one panel per seed: each run's training loss per epoch (where
                            the folders keep runs/RUN/metrics.jsonl)

Where two seeds hold a run with the same loss at every epoch, one model trained twice, the
page says so (`shared_models`): a spread over those seeds is not a spread over models.

With `--against ROW` the page also sets every other row beside ROW seed by seed: its value
minus ROW's of the same seed. The seeds of a driving experiment share nothing but the seed
(each collects its own data), so a difference within one seed is what an ablation varies
and its sign across seeds says whether the factor moves the metric the same way each time.

With `--by SETTING` the folders may differ in that one setting of experiment.json (and so in
the preset's name), e.g. `--by bev_palette` for `quick-ablation-core` beside
`quick-authors-palette`: each row is named with its folder's value ("Diffusion-BC,
bev_palette authors"), and every row is set beside the same row at the first folder's value,
seed by seed, the way `--against` sets rows beside one row.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from d2bc.errors import D2BCError
from d2bc.files import read_json
from d2bc.report.figures import save_figure
from d2bc.report.tables import markdown_table, write_csv, write_page
from d2bc.report.training import TIMING_FIELDS, plot_training_seeds, run_curves


@dataclass(frozen=True)
class Headline:
    """One number of an experiment's main table, as `d2bc seeds` compares it across seeds."""

    row: str  # what was measured, e.g. "MSE-BC, 100% data"
    metric: str  # e.g. "distance to pixel centres (px)"
    value: float
    paper: str = ""  # the paper's value for the same cell, as the paper prints it
    precision: str = ""  # the inference precision it ran at ("fp32", "bf16"; "" unknown)


class Experiment(Protocol):
    """What `d2bc seeds` needs of an experiment (`experiments.protocol.Experiment` has it)."""

    name: str
    headline_note: str

    def headline(self, out: Path) -> list[Headline]: ...


@dataclass(frozen=True)
class SeedFolder:
    path: Path
    seed: int
    preset: str
    settings: dict[str, Any]
    arm: str = ""  # with `--by SETTING`: "SETTING VALUE", the setting this folder differs in


def _first_difference(a: Any, b: Any, prefix: str) -> str | None:
    """The dotted path of the first field where two settings documents differ."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b)):
            found = _first_difference(a.get(key), b.get(key), f"{prefix}.{key}")
            if found:
                return found
        return None
    return None if a == b else prefix


def _arm(by: str, value: Any) -> str:
    return f"{by} {value if isinstance(value, str) else json.dumps(value)}"


def check_folders(
    experiment: str, dirs: Sequence[Path], by: str | None = None, one_seed: bool = False
) -> list[SeedFolder]:
    """The folders' records, once they are known to be seeds of one preset (before any work);
    with `by`, seeds of presets that differ in that one setting; with `one_seed`, the parts of
    a single seed may stand alone (a one-seed pilot run a method per sitting)."""
    if len(dirs) < 2:
        raise D2BCError(f"seeds {experiment}: give at least two output folders, one per seed "
                        f"(got {len(dirs)})")  # fmt: skip
    folders: list[SeedFolder] = []
    for d in dirs:
        record = read_json(d / "experiment.json", f"record of `d2bc reproduce {experiment}`")
        file = d / "experiment.json"
        if not isinstance(record, dict) or record.get("experiment") != experiment:
            found = record.get("experiment") if isinstance(record, dict) else record
            raise D2BCError(f"{file}: experiment {found!r}, expected {experiment!r}")
        for key, kind in (("seed", int), ("preset", str), ("settings", dict)):
            if not isinstance(record.get(key), kind) or isinstance(record.get(key), bool):
                raise D2BCError(f"{file}: field {key!r} is {record.get(key)!r}, expected "
                                f"{'an' if kind is int else 'a'} {kind.__name__}")  # fmt: skip
        if by is not None and (by not in record["settings"] or by == "variants"):
            raise D2BCError(f"{file}: --by {by!r} is not one of its settings; expected one of "
                            + ", ".join(sorted(set(record["settings"]) - {"variants"})))  # fmt: skip
        arm = "" if by is None else _arm(by, record["settings"][by])
        folder = SeedFolder(d, record["seed"], record["preset"], record["settings"], arm)
        for other in folders:
            same_arm = folder.arm == other.arm  # with `by`: another value has its own rows
            if same_arm and folder.seed == other.seed and not _parts(folder, other):
                raise D2BCError(
                    f"{file}: seed {folder.seed} again (also in {other.path}); each folder must "
                    "be another seed, or another part of one seed's ablation (other variants)"
                )
            if _same_variants(file, folder, other) and folder.preset != other.preset and same_arm:
                raise D2BCError(
                    f"{file}: preset {folder.preset!r}, but {other.path} has {other.preset!r}; "
                    "only seeds of one preset are combined"
                )
            field = _first_difference(shared_settings(folder.settings, by),
                                      shared_settings(other.settings, by), "settings")  # fmt: skip
            if field:
                raise D2BCError(
                    f"{file}: {field} differs from {other.path / 'experiment.json'}; only seeds "
                    "run with the same settings are combined"
                )
        folders.append(folder)
    if by is not None and len({f.arm for f in folders}) < 2:
        raise D2BCError(f"--by {by!r}: every folder has {folders[0].arm}; give folders that "
                        "differ in it")  # fmt: skip
    if not one_seed:
        _check_some_variant_in_two_seeds(folders)
    return folders


def _parts(folder: SeedFolder, other: SeedFolder) -> bool:
    """Two folders of one seed that ran different variants of one ablation (`--variants`):
    parts of that seed, combined as one."""
    mine, theirs = _variants(folder.settings), _variants(other.settings)
    return bool(mine) and bool(theirs) and not mine.keys() & theirs.keys()


def _check_some_variant_in_two_seeds(folders: Sequence[SeedFolder]) -> None:
    """Parts of an ablation are combined where some variant ran in more than one seed (or,
    with `--by`, at more than one value of the setting)."""
    seeds: dict[str, set[tuple[int, str]]] = {}
    for f in folders:
        for slug in _variants(f.settings):
            seeds.setdefault(slug, set()).add((f.seed, f.arm))
    if seeds and all(len(s) < 2 for s in seeds.values()):
        last = folders[-1]
        raise D2BCError(
            f"{last.path / 'experiment.json'}: no variant in common with the other seeds' "
            f"folders ({', '.join(f'seed {f.seed}: {sorted(_variants(f.settings))}' for f in folders)}"
            "); nothing to combine"
        )


def shared_settings(settings: dict[str, Any], by: str | None = None) -> dict[str, Any]:
    """The settings every seed must share: all but which variants a preset ran (and `by`);
    fields added later read as their defaults in older folders (`compat.with_setting_defaults`)."""
    from d2bc.compat import with_setting_defaults

    return {k: v for k, v in with_setting_defaults(settings).items() if k not in ("variants", by)}


def _variants(settings: dict[str, Any]) -> dict[str, Any]:
    """A preset's variants by run slug ([slug, policy kind, overrides], `DrivingPreset`)."""
    return {v[0]: v for v in settings.get("variants") or []}


def _same_variants(file: Path, folder: SeedFolder, other: SeedFolder) -> bool:
    """True where both folders ran the same variants; False where they ran parts of one
    ablation (any preset name); refused where a shared slug names another variant, or where
    one ran the registered methods instead."""
    mine, theirs = _variants(folder.settings), _variants(other.settings)
    if mine == theirs:
        return True
    if not mine or not theirs:
        raise D2BCError(f"{file}: settings.variants differs from {other.path / 'experiment.json'}"
                        "; only seeds run with the same settings are combined")  # fmt: skip
    for slug in sorted(mine.keys() & theirs.keys()):
        if mine[slug] != theirs[slug]:
            raise D2BCError(f"{file}: variant {slug!r} is {mine[slug]!r}, but {other.path} ran "
                            f"{theirs[slug]!r} under that name; only the same runs are combined")  # fmt: skip
    return False


def read_headline_rows(
    experiment: Experiment, folders: Sequence[SeedFolder]
) -> list[dict[str, Any]]:
    """Every folder's headline numbers; refused when the folders ran at different inference
    precisions (policies trained before the field load as fp32, newer ones as `auto`)."""
    rows, precisions = [], {}
    for folder in folders:
        for h in experiment.headline(folder.path):
            if seen := next((r for r in rows if (r["plain"], r["metric"], r["seed"], r["arm"])
                             == (h.row, h.metric, folder.seed, folder.arm)), None):  # fmt: skip
                if seen["value"] == h.value:  # parts of one seed: its data, read twice
                    continue
                raise D2BCError(f"{folder.path}: {h.row!r}, {h.metric!r} of seed {folder.seed} "
                                f"again (also in {seen['folder']}); each part of a seed must "
                                "run other variants")  # fmt: skip
            rows.append({"row": f"{h.row}, {folder.arm}" if folder.arm else h.row,
                         "metric": h.metric, "seed": folder.seed, "value": h.value,
                         "paper": h.paper, "precision": h.precision, "folder": str(folder.path),
                         "plain": h.row, "arm": folder.arm})  # fmt: skip
        found = sorted({r["precision"] for r in rows if r["folder"] == str(folder.path)} - {""})
        precisions[folder.path] = found
        for other, theirs in precisions.items():
            if found and theirs and found != theirs:
                raise D2BCError(
                    f"{folder.path}: results at inference precision {'/'.join(found)}, but "
                    f"{other} has {'/'.join(theirs)}; evaluate one again with "
                    "--inference-precision so that every seed runs at one precision"
                )
    return rows


def _keys(rows: Sequence[dict]) -> list[tuple[str, str]]:
    """(row, metric) pairs in the order the experiment gave them."""
    return list(dict.fromkeys((r["row"], r["metric"]) for r in rows))


def _summary(values: np.ndarray) -> tuple[str, str, str]:
    mean = f"{values.mean():.3f}"
    if len(values) < 2:
        return mean, "", ""
    return mean, f"{values.std(ddof=1):.3f}", f"{values.min():.3f}-{values.max():.3f}"


def _decimals(like: float) -> int:
    """One decimal from 10 up, three below."""
    return 1 if abs(like) >= 10 else 3


def _number(value: float, like: float | None = None) -> str:
    """`value` at `_decimals`; `like` gives a spread or a difference its reference's decimals."""
    return f"{value:.{_decimals(value if like is None else like)}f}"


def glance_table(rows: Sequence[dict]) -> str:
    """Metrics down, rows across: each cell the mean over the seeds that ran it, the sample
    standard deviation and their number, so that a many-row ablation reads at a glance."""
    keys = _keys(rows)
    labels = list(dict.fromkeys(label for label, _ in keys))
    body = []
    for metric in dict.fromkeys(metric for _, metric in keys):
        line = [metric]
        for label in labels:
            values = np.array([r["value"] for r in rows if (r["row"], r["metric"]) == (label, metric)],
                              dtype=float)  # fmt: skip
            if len(values) == 0:
                line.append("")
            elif len(values) == 1:
                line.append(f"{_number(values[0])} (1)")
            else:
                mean = values.mean()
                line.append(f"{_number(mean)} ± {_number(values.std(ddof=1), mean)} "
                            f"({len(values)})")  # fmt: skip
        body.append(line)
    return markdown_table(["metric", *labels], body)


def paired_table(rows: Sequence[dict], against: str) -> str:
    """Metrics of `against` down, the other rows across: each cell every seed's value minus
    `against`'s of the same seed (the seeds that ran both, named where not every seed did),
    in bold where two or more seeds agree in sign."""
    labels = dict.fromkeys(r["row"] for r in rows)
    return _delta_table(rows, [(label, label, against) for label in labels if label != against])


def by_table(rows: Sequence[dict], base: str, arm: str) -> str:
    """`paired_table` for `--by`: each row at `arm` set beside the same row at `base`."""
    plain = dict.fromkeys(r["plain"] for r in rows)
    return _delta_table(rows, [(p, f"{p}, {arm}", f"{p}, {base}") for p in plain])


def _delta_table(rows: Sequence[dict], pairs: Sequence[tuple[str, str, str]]) -> str:
    """One column per (title, row, reference row): the reference's metrics down, each cell the
    row's value minus the reference's, seed by seed; columns with no such cell left out."""
    value = {(r["row"], r["metric"], r["seed"]): float(r["value"]) for r in rows}
    seeds = list(dict.fromkeys(r["seed"] for r in rows))
    references = {reference for _, _, reference in pairs}
    metrics = list(dict.fromkeys(m for label, m in _keys(rows) if label in references))
    columns: dict[str, list[str]] = {}
    for title, label, reference in pairs:
        cells = []
        for metric in metrics:
            both = [s for s in seeds
                    if {(label, metric, s), (reference, metric, s)} <= value.keys()]  # fmt: skip
            deltas = {s: value[label, metric, s] - value[reference, metric, s] for s in both}
            texts = [f"{deltas[s]:+.{_decimals(value[reference, metric, s])}f}" for s in both]
            if len(both) < len(seeds):  # not every seed: say whose
                texts = [f"seed {s} {t}" for s, t in zip(both, texts, strict=True)]
            cell = " / ".join(texts)
            moved = list(deltas.values())
            if len(moved) > 1 and (all(d > 0 for d in moved) or all(d < 0 for d in moved)):
                cell = f"**{cell}**"
            cells.append(cell)
        if any(cells):
            columns[title] = cells
    body = [[m, *(columns[title][i] for title in columns)] for i, m in enumerate(metrics)]
    return markdown_table(["metric", *columns], body)


PANELS_PER_LINE = 4  # the figure wraps its metric panels, so a long headline stays readable


def plot_seeds(path: Path, rows: Sequence[dict], seeds: Sequence[int], title: str) -> None:
    import matplotlib.pyplot as plt

    metrics = list(dict.fromkeys(r["metric"] for r in rows))
    labels = list(dict.fromkeys(r["row"] for r in rows))
    columns = min(len(metrics), PANELS_PER_LINE)
    lines = -(-len(metrics) // columns)
    fig, grid = plt.subplots(lines, columns, squeeze=False,
                             figsize=(4.2 * columns, lines * (0.9 + 0.35 * len(labels))))  # fmt: skip
    axes = grid.ravel()
    for ax in axes[len(metrics) :]:
        ax.set_visible(False)
    for i, (ax, metric) in enumerate(zip(axes, metrics, strict=False)):
        for y, label in enumerate(labels):
            cells = [r for r in rows if (r["row"], r["metric"]) == (label, metric)]
            for r in cells:
                ax.plot(r["value"], y, "o", color=f"C{seeds.index(r['seed']) % 10}", ms=5,
                        alpha=0.8)  # fmt: skip
            if cells:
                ax.plot(np.mean([r["value"] for r in cells]), y, "k|", ms=14, mew=2)
        ax.set_yticks(range(len(labels)), labels if i % columns == 0 else [""] * len(labels),
                      fontsize=7)  # fmt: skip
        ax.invert_yaxis()
        ax.set_title(metric, fontsize=8)
        ax.grid(alpha=0.3, axis="x")
    # The legend names every seed, whichever rows and panels it has values in.
    handles = [plt.Line2D([], [], ls="", marker="o", ms=5, alpha=0.8, color=f"C{k % 10}",
                          label=f"seed {seed}") for k, seed in enumerate(seeds)]  # fmt: skip
    handles.append(plt.Line2D([], [], ls="", marker="|", ms=14, mew=2, color="k", label="mean"))
    axes[0].legend(handles=handles, fontsize=7, loc="best")
    fig.suptitle(title, fontsize=9)
    save_figure(fig, path)


Curves = dict[str, list[dict]]  # run -> its per-epoch rows (`run_curves`)


def folder_curves(folder: SeedFolder) -> Curves:
    """Every run's per-epoch rows under the folder's runs/ (kept copies keep metrics.jsonl)."""
    return run_curves(folder.path, [p.name for p in sorted((folder.path / "runs").glob("*/"))])


def _training_figure(
    out: Path, folders: Sequence[SeedFolder], curves_of: Sequence[Curves], title: str
) -> list[str]:
    """OUT/figures/training.png from every folder's curves, and its Markdown; nothing where
    no folder has them."""
    curves: dict[str, Curves] = {}
    for f, by_run in zip(folders, curves_of, strict=True):  # a seed's parts share its panel
        panel = f"seed {f.seed}, {f.arm}" if f.arm else f"seed {f.seed}"
        curves.setdefault(panel, {}).update(by_run)
    curves = {panel: by_run for panel, by_run in curves.items() if by_run}
    if not curves:
        return []
    plot_training_seeds(out / "figures" / "training.png", curves, f"{title}: training")
    return ["Training, one panel per seed (each folder's `runs/RUN/metrics.jsonl`): every run's "
            "generative loss per epoch, or the MSE of a deterministic run.", "",
            "![training](figures/training.png)", ""]  # fmt: skip


def shared_models(folders: Sequence[SeedFolder], curves_of: Sequence[Curves]) -> list[str]:
    """Runs of two different seeds with the same loss at every epoch (timings aside): one
    model trained twice, so those seeds are not independent in it. A page that pools them
    says so. (Before `experiments.common.training_seed`, seed 1's model 0 of a
    route-conditioned preset was seed 0's model 1.)"""
    first: dict[str, tuple[SeedFolder, str]] = {}
    found = []
    for f, by_run in zip(folders, curves_of, strict=True):
        for run, epochs in by_run.items():
            key = json.dumps([{k: v for k, v in e.items() if k not in TIMING_FIELDS}
                              for e in epochs], sort_keys=True)  # fmt: skip
            if key not in first:
                first[key] = (f, run)
            elif first[key][0].seed != f.seed:
                g, other = first[key]
                found.append(f"seed {g.seed}'s `{other}` and seed {f.seed}'s `{run}` "
                             f"({len(epochs)} epochs)")  # fmt: skip
    return found


def write_seeds(
    experiment: Experiment,
    dirs: Sequence[Path],
    out: Path,
    against: str | None = None,
    by: str | None = None,
) -> Path:
    """Check the folders, read their headlines, write OUT/seeds.{csv,md} and the figure;
    with `against`, the other rows' seed-by-seed differences from that row too; with `by`,
    each row's differences from itself at the first folder's value of that setting."""
    folders = check_folders(experiment.name, dirs, by)
    rows = read_headline_rows(experiment, folders)
    if not rows:
        raise D2BCError(f"{folders[0].path}: no headline results to combine")
    labels = list(dict.fromkeys(r["row"] for r in rows))
    if against is not None and against not in labels:
        raise D2BCError(f"--against {against!r}: not a row of these folders; expected one of "
                        + ", ".join(repr(label) for label in labels))  # fmt: skip
    seeds = list(dict.fromkeys(f.seed for f in folders))  # a seed run in parts: once
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "seeds.csv", rows,
              ["row", "metric", "seed", "value", "paper", "precision", "folder"])  # fmt: skip
    table = []
    for label, metric in _keys(rows):
        cells = {r["seed"]: r for r in rows if (r["row"], r["metric"]) == (label, metric)}
        values = np.array([cells[s]["value"] for s in seeds if s in cells], dtype=float)
        paper = next((c["paper"] for c in cells.values() if c["paper"]), "")
        table.append([label, metric, *(cells[s]["value"] if s in cells else None for s in seeds),
                      len(values), *_summary(values), paper])  # fmt: skip
    header = ["row", "metric", *(f"seed {s}" for s in seeds), "seeds", "mean",
              "sd (n - 1)", "min-max", "paper"]  # fmt: skip
    settings = ", ".join(f"{k} {v}" for k, v in shared_settings(folders[0].settings, by).items())
    variants = [_variants(f.settings) for f in folders]
    if any(v != variants[0] for v in variants):  # parts of one ablation
        settings += ("; variants per folder (each row takes the seeds that ran it): " + "; ".join(
            f"seed {f.seed} (`{f.path}`): {', '.join(v)}"
            for f, v in zip(folders, variants, strict=True)))  # fmt: skip
    elif variants[0]:
        settings += f", variants {', '.join(variants[0])}"
    arms = list(dict.fromkeys(f.arm for f in folders))
    figure = out / "figures" / "seeds.png"
    presets = "/".join(dict.fromkeys(f.preset for f in folders))
    title = f"{experiment.name} ({presets}): {len(seeds)} seed{'' if len(seeds) == 1 else 's'}"
    plot_seeds(figure, rows, seeds, title)
    curves_of = [folder_curves(f) for f in folders]  # read once, for the figure and the check
    training = _training_figure(out, folders, curves_of, title)
    shared = shared_models(folders, curves_of)
    if shared:
        print(f"d2bc seeds: warning: seeds share trained models: {'; '.join(shared)}",
              file=sys.stderr)  # fmt: skip
        shared = ["**These seeds share trained models**: the same loss at every epoch in "
                  + "; ".join(shared) + ". A spread over these seeds understates the models' "
                  "own spread.", ""]  # fmt: skip
    paired = []
    if against:
        paired = [f"Against {against}, seed by seed: each seed's value minus {against}'s of the "
                  "same seed (seeds in the order of the table below), in bold where every seed "
                  "that ran both moves the same way.", "", paired_table(rows, against), ""]  # fmt: skip
    for arm in arms[1:]:
        paired += [f"By {by}, seed by seed: each row at {arm} minus the same row at "
                   f"{arms[0]}, within each seed, in bold where every seed that ran both moves "
                   "the same way.", "", by_table(rows, arms[0], arm), ""]  # fmt: skip
    lines = [
        f"# {title}",
        "",
        "Each seed is a whole `d2bc reproduce` (its own data, models and evaluation), or one per "
        "part of its variants. Folders: "
        + ", ".join(f"`{f.path}` (seed {f.seed}{f', {f.arm}' if f.arm else ''})" for f in folders)
        + ".",
        "",
        f"Settings, the same in every folder{f' but `{by}`' if by else ''}: {settings}.",
        "",
        *shared,
        "At a glance: the mean over the seeds that ran each cell ± the sample standard deviation "
        "(n - 1), with the number of seeds in brackets.",
        "",
        glance_table(rows),
        "",
        *paired,
        "Per seed:",
        "",
        markdown_table(header, table),
        "",
        experiment.headline_note,
        "",
        f"![seeds](figures/{figure.name})",
        "",
        *training,
    ]
    return write_page(out / "seeds.md", lines)
