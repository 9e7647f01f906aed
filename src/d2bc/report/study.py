"""The pre-registered study's analysis: every answer computed from the result folders.

`d2bc study PLAN DIR... --out OUT` reads the plan (`docs/results/study/plan.json`, the machine
copy of `docs/results/study.md`), sorts the folders to its questions by experiment and preset
(each folder one seed of one `d2bc reproduce`, checked as `d2bc seeds` checks them), reads
their headline numbers (`Experiment.headline`) and writes

    OUT/study.md     per question and metric: each comparison's seeds so far, the geometric-
                     mean ratio with its 95% t-interval and a bootstrap over seeds, the paired
                     t-test's p-value, Holm's adjusted p over the question's primary family,
                     the verdict; "not finished" until every registered seed is in; a
                     descriptive question (a pilot: `describe` names its methods, no arms)
                     gets its values per seed beside the paper's, and no test
    OUT/study.csv    the same, one row per comparison
    OUT/ratios.csv   one row per comparison and seed: the log ratio it adds

Comparisons are paired by seed (the arms of one seed share its data): per seed, log(arm /
control); the test is a one-sample t-test of those logs against 0 (`scipy.stats.ttest_1samp`,
equal to `ttest_rel` on the logs). The study's rules are on its page; this module applies them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats

from d2bc.errors import D2BCError
from d2bc.files import read_json
from d2bc.report.seeds import SeedFolder, check_folders, read_headline_rows
from d2bc.report.tables import markdown_table, write_csv, write_page


@dataclass(frozen=True)
class Comparison:
    question: str
    metric: str
    arm: str
    control: str
    primary: bool  # in the question's Holm family (else secondary: unadjusted, labelled)


@dataclass(frozen=True)
class Question:
    id: str
    experiment: str
    preset: str
    seeds: tuple[int, ...]
    better: str  # "lower" or "higher"
    paper_claim: bool  # the arm is the paper's claimed winner
    smallest_powered_ratio: float
    comparisons: tuple[Comparison, ...]
    # (run, run): two runs of each folder that must have trained identically (an EMA twin and
    # its plain run: the same loss at every epoch), checked in every folder
    twins: tuple[tuple[str, str], ...] = ()
    metrics: tuple[str, ...] = ()  # every metric the question reads, in the plan's order
    describe: tuple[str, ...] = ()  # a descriptive question's methods (no comparisons)


def _field(entry: dict, name: str, kind, where: str):
    value = entry.get(name)
    if not isinstance(value, kind) or (isinstance(value, bool) and kind is not bool):
        kinds = kind if isinstance(kind, tuple) else (kind,)
        expected = " or ".join(k.__name__ for k in kinds)
        raise D2BCError(f"{where}: field {name!r} is {value!r}, expected {expected}")
    return value


def load_plan(path: Path) -> tuple[float, int, list[Question]]:
    """The plan's alpha, bootstrap draws and questions; an error naming the field if malformed."""
    plan = read_json(path, "study plan")
    if not isinstance(plan, dict):
        raise D2BCError(f"{path}: expected a JSON object with 'alpha' and 'questions'")
    alpha = float(_field(plan, "alpha", (int, float), str(path)))
    draws = int(_field(plan, "bootstrap", int, str(path)))
    questions = []
    for i, q in enumerate(_field(plan, "questions", list, str(path))):
        where = f"{path}: questions[{i}]"
        if not isinstance(q, dict):
            raise D2BCError(f"{where}: expected an object")
        qid = _field(q, "id", str, where)
        better = _field(q, "better", str, where)
        if better not in ("lower", "higher"):
            raise D2BCError(f"{where}: field 'better' is {better!r}, expected 'lower' or 'higher'")
        metrics = q.get("metric")
        metrics = [metrics] if isinstance(metrics, str) else metrics
        if not isinstance(metrics, list) or not all(isinstance(m, str) for m in metrics):
            raise D2BCError(f"{where}: field 'metric' is {metrics!r}, expected a name or a list")
        describe = tuple(_field(q, "describe", list, where)) if "describe" in q else ()
        if describe:  # a pilot: its methods' values, no comparison
            if not all(isinstance(m, str) for m in describe) or any(
                k in q for k in ("arm", "arms", "control", "controls", "secondary")
            ):
                raise D2BCError(f"{where}: field 'describe' is {list(describe)!r}; expected "
                                "method names, and no arms or controls beside it")  # fmt: skip
            pairs = []
        elif "controls" in q:  # one arm against several controls
            pairs = [(_field(q, "arm", str, where), c) for c in _field(q, "controls", list, where)]
        else:
            control = _field(q, "control", str, where)
            pairs = [(a, control) for a in _field(q, "arms", list, where)]
        secondary = [(s["arm"], s["control"]) for s in q.get("secondary", [])]
        comparisons = tuple(
            Comparison(qid, m, arm, control, primary)
            for m in metrics
            for group, primary in ((pairs, True), (secondary, False))
            for arm, control in group
        )
        seeds = tuple(_field(q, "seeds", list, where))
        if not seeds or not all(isinstance(s, int) for s in seeds):
            raise D2BCError(f"{where}: field 'seeds' is {seeds!r}, expected a list of integers")
        powered = (float("nan") if describe and "smallest_powered_ratio" not in q
                   else float(_field(q, "smallest_powered_ratio", (int, float), where)))  # fmt: skip
        questions.append(Question(
            qid, _field(q, "experiment", str, where), _field(q, "preset", str, where), seeds,
            better, bool(q.get("paper_claim", False)), powered, comparisons,
            tuple((str(a), str(b)) for a, b in q.get("twins", [])), tuple(metrics), describe,
        ))  # fmt: skip
    return alpha, draws, questions


def holm(pvalues: Sequence[float]) -> list[float]:
    """Holm's (1979) step-down adjusted p-values, in the given order (NaN stays NaN)."""
    p = np.asarray(pvalues, np.float64)
    out = np.full(len(p), np.nan)
    finite = np.flatnonzero(np.isfinite(p))
    order = finite[np.argsort(p[finite], kind="stable")]
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(order) - rank) * p[i]))
        out[i] = running
    return out.tolist()


def t_half_width(values: np.ndarray) -> float:
    """Half the width of the 95% t-interval of the mean of `values` (NaN below 2)."""
    n = len(values)
    if n < 2:
        return float("nan")
    return float(stats.t.ppf(0.975, n - 1)) * (float(values.std(ddof=1)) / math.sqrt(n))


def paired_ratio(logs: np.ndarray, draws: int, seed: int = 0) -> dict:
    """The geometric-mean ratio of per-seed log ratios: its 95% t-interval, a percentile
    bootstrap over seeds, and the two-sided one-sample t-test's p-value (NaN below 2 seeds)."""
    n = len(logs)
    nan = float("nan")
    if n == 0:
        return {"n": 0, "ratio": nan, "t_low": nan, "t_high": nan, "boot_low": nan,
                "boot_high": nan, "p": nan}  # fmt: skip
    mean = float(logs.mean())
    if n < 2:
        return {"n": 1, "ratio": math.exp(mean), "t_low": nan, "t_high": nan,
                "boot_low": nan, "boot_high": nan, "p": nan}  # fmt: skip
    half = t_half_width(logs)
    rng = np.random.default_rng(seed)
    means = logs[rng.integers(n, size=(draws, n))].mean(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    p = float(stats.ttest_1samp(logs, 0.0).pvalue) if half > 0 else (0.0 if mean else 1.0)
    return {"n": n, "ratio": math.exp(mean), "t_low": math.exp(mean - half),
            "t_high": math.exp(mean + half), "boot_low": math.exp(lo), "boot_high": math.exp(hi),
            "p": p}  # fmt: skip


def verdict(q: Question, row: dict, alpha: float) -> str:
    """The registered verdict of one comparison (the study page's rules)."""
    if row["n"] < len(q.seeds):
        return f"not finished ({row['n']} of {len(q.seeds)} seeds)"
    p = row["p_holm"] if row["primary"] else row["p"]
    if math.isnan(p):  # one seed: no t-test to decide by
        return "no test (fewer than 2 seeds)"
    arm_better = row["ratio"] < 1 if q.better == "lower" else row["ratio"] > 1
    if not p < alpha:
        return f"no difference detected (powered for {q.smallest_powered_ratio:g}x)"
    if q.paper_claim and row["primary"]:
        return "supports the paper" if arm_better else "against the paper"
    return f"{row['arm']} {'better' if arm_better else 'worse'}"


def analyse(question: Question, rows: Sequence[dict], alpha: float, draws: int):
    """(comparison rows, per-seed ratio rows) of one question, from `seeds.read_headline_rows` rows."""
    values = {(r["row"], r["metric"], r["seed"]): float(r["value"]) for r in rows}
    out, ratios = [], []
    for c in question.comparisons:
        logs = []
        for s in question.seeds:
            arm, control = values.get((c.arm, c.metric, s)), values.get((c.control, c.metric, s))
            if arm is None or control is None:
                continue
            if arm <= 0 or control <= 0:
                raise D2BCError(f"{question.id}: {c.metric} of seed {s} is {arm!r} / {control!r}; "
                                "a ratio needs positive values")  # fmt: skip
            logs.append(math.log(arm / control))
            ratios.append({"question": c.question, "metric": c.metric, "arm": c.arm,
                           "control": c.control, "seed": s, "log_ratio": logs[-1]})  # fmt: skip
        out.append({"question": c.question, "metric": c.metric, "arm": c.arm,
                    "control": c.control, "primary": c.primary,
                    **paired_ratio(np.array(logs), draws)})  # fmt: skip
    for metric in dict.fromkeys(c.metric for c in question.comparisons):
        family = [r for r in out if r["metric"] == metric and r["primary"]]
        for r, adjusted in zip(family, holm([r["p"] for r in family]), strict=True):
            r["p_holm"] = adjusted
    for r in out:
        r.setdefault("p_holm", float("nan"))
        r["verdict"] = verdict(question, r, alpha)
    return out, ratios


def _methods(question: Question, metric: str | None = None) -> list[str]:
    """The controls and arms of a question's comparisons (of one metric), each once, in order;
    a descriptive question's methods."""
    if question.describe:
        return list(question.describe)
    return list(dict.fromkeys(m for c in question.comparisons if metric in (None, c.metric)
                              for m in (c.control, c.arm)))  # fmt: skip


def per_seed_lines(question: Question, rows: Sequence[dict]) -> list[str]:
    """Each metric's value per seed and method (the data under the ratios), one table each,
    with the paper's value as its last row where the folders' headlines carry one."""
    values = {(r["row"], r["metric"], r["seed"]): float(r["value"]) for r in rows}
    papers = {(r["row"], r["metric"]): r["paper"] for r in rows if r.get("paper")}
    lines = []
    for metric in question.metrics:
        methods = _methods(question, metric)
        seeds = [s for s in question.seeds if any((m, metric, s) in values for m in methods)]
        body = [[str(s), *(_fmt(values.get((m, metric, s), float("nan"))) for m in methods)]
                for s in seeds]  # fmt: skip
        if any((m, metric) in papers for m in methods):
            body.append(["the paper", *(papers.get((m, metric), "") for m in methods)])
        lines += [f"Per seed, {metric}:", "", markdown_table(["seed", *methods], body), ""]
    return lines


def descriptive_lines(question: Question, rows: Sequence[dict]) -> list[str]:
    """Every other headline number of the question's methods (its registered secondaries:
    mode coverage, the probes' commitment, coverage and lost passes, ...): the mean over
    seeds with a 95% t-interval over seeds, no test."""
    methods = _methods(question)
    tested = set(question.metrics)
    found: dict[tuple[str, str], list[float]] = {}
    for r in rows:
        if r["row"] in methods and r["metric"] not in tested and r["seed"] in question.seeds:
            found.setdefault((r["metric"], r["row"]), []).append(float(r["value"]))
    body = []
    for (metric, method), values in sorted(found.items(),
                                           key=lambda kv: (kv[0][0], methods.index(kv[0][1]))):  # fmt: skip
        v = np.array([x for x in values if np.isfinite(x)])
        mean = float(v.mean()) if len(v) else float("nan")
        half = t_half_width(v)
        body.append([metric, method, f"{len(v)}/{len(question.seeds)}", _fmt(mean),
                     _interval(mean - half, mean + half)])  # fmt: skip
    if not body:
        return []
    return ["Secondary and descriptive (no test): the mean over seeds and its 95% t-interval "
            "over seeds.", "", markdown_table(["metric", "method", "seeds", "mean",
                                               "95% t-interval over seeds"], body), ""]  # fmt: skip


def twin_check(folder: Path, twins: Sequence[tuple[str, str]]) -> list[str]:
    """Lines saying, per pair of twin runs in `folder`, whether they trained identically."""
    from d2bc.files import read_jsonl

    lines = []
    for a, b in twins:
        losses = []
        for run in (a, b):
            rows, _ = read_jsonl(folder / "runs" / run / "metrics.jsonl")
            losses.append([(r.get("epoch"), r.get("loss")) for r in rows])
        if not losses[0] or not losses[1]:
            lines.append(f"`{folder}`: {a} / {b}: a run's metrics are missing")
            continue
        same = losses[0] == losses[1]
        lines.append(f"`{folder}`: {a} and {b} " + (
            f"trained identically (the same loss at all {len(losses[0])} epochs)" if same
            else "**differ**: the EMA twin is not the same training; its comparison is void"))  # fmt: skip
    return lines


def plot_ratios(path: Path, question: Question, rows: Sequence[dict], ratios: Sequence[dict]):
    """One question's forest plot: per comparison, each seed's ratio (dots), the geometric
    mean with its 95% t-interval (bar), 1 (no effect) and the smallest powered effect."""
    import matplotlib.ticker

    from d2bc.report.figures import plt, save_figure

    fig, ax = plt.subplots(figsize=(10, 0.75 * len(rows) + 1.8))
    labels = []
    for y, r in enumerate(reversed(rows)):
        seeds = [math.exp(x["log_ratio"]) for x in ratios
                 if (x["metric"], x["arm"], x["control"]) == (r["metric"], r["arm"], r["control"])]  # fmt: skip
        ax.scatter(seeds, [y] * len(seeds), s=14, color="0.55", zorder=2)
        if np.isfinite(r["t_low"]):
            ax.plot([r["t_low"], r["t_high"]], [y, y], color="C0" if r["primary"] else "C1",
                    lw=2.5, zorder=3)  # fmt: skip
        ax.scatter([r["ratio"]], [y], marker="D", s=36, zorder=4,
                   color="C0" if r["primary"] else "C1")  # fmt: skip
        labels.append(
            f"{r['arm']} / {r['control']}\n{r['metric']}  ({r['n']}/{len(question.seeds)} seeds)"
        )
    ax.axvline(1.0, color="k", lw=0.8)
    for edge in (question.smallest_powered_ratio, 1 / question.smallest_powered_ratio):
        ax.axvline(edge, color="0.6", lw=0.8, ls="--")
    ax.set_xscale("log")
    ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
    ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
    low, high = ax.get_xlim()
    ticks = {0.1, 0.25, 0.5, 0.8, 1.0, 1.25, 2.0, 4.0, 10.0, question.smallest_powered_ratio}
    ax.set_xticks(sorted(t for t in ticks if low <= t <= high))
    ax.set_yticks(range(len(rows)), labels, fontsize=7)
    ax.set_xlabel(f"ratio arm / control, log scale ({question.better} is better for the arm);\n"
                  f"dashed: the smallest effect powered, {question.smallest_powered_ratio:g}x")  # fmt: skip
    ax.set_title(f"{question.id}: each seed's ratio (dots); geometric mean and 95% t-interval\n"
                 "(primary comparisons blue, secondary orange)", fontsize=9)  # fmt: skip
    save_figure(fig, path)


def _fmt(x: float, digits: int = 3) -> str:
    return "-" if not np.isfinite(x) else f"{x:.{digits}f}"


def _p(p: float) -> str:
    """A p-value to 4 places; one that rounds to 0 as the bound it is under."""
    return "< 0.0001" if np.isfinite(p) and p < 5e-5 else _fmt(p, 4)


def _interval(low: float, high: float) -> str:
    return f"{_fmt(low)} to {_fmt(high)}" if np.isfinite(low) and np.isfinite(high) else "-"


def folder_cpu(folder: Path) -> str:
    """The CPU that ran a folder: its kept cpu.json (model and vector extensions) or else
    the first run's `config.json` hardware name; '?' when neither says."""
    if (folder / "cpu.json").is_file():
        info = read_json(folder / "cpu.json", "CPU record")
        return " ".join([str(info.get("model", "?")), *map(str, info.get("flags", []))])
    for config in sorted(folder.glob("runs/*/config.json")):
        return str(read_json(config, "run config").get("hardware", {}).get("name", "?"))
    return "?"


def write_study(plan_path: Path, dirs: Sequence[Path], out: Path, experiments) -> Path:
    """Check the plan and the folders, analyse every question with folders, write OUT/.
    `experiments(name)` gives the experiment that reads a folder's headlines."""
    alpha, draws, questions = load_plan(plan_path)
    by_key: dict[tuple[str, str], list[Path]] = {}
    for d in dirs:
        record = read_json(d / "experiment.json", "record of `d2bc reproduce`")
        key = (str(record.get("experiment")), str(record.get("preset")))
        if not any((q.experiment, q.preset) == key for q in questions):
            raise D2BCError(f"{d / 'experiment.json'}: {key[0]} --preset {key[1]} is in no "
                            f"question of {plan_path}")  # fmt: skip
        by_key.setdefault(key, []).append(d)
    table, ratio_rows, sections = [], [], []
    for q in questions:
        folders = by_key.get((q.experiment, q.preset), [])
        if not folders:
            sections += [f"## {q.id}", "", "No folder yet.", ""]
            continue
        experiment = experiments(q.experiment)
        # several folders of one seed are its parts (`reproduce --variants`, a sitting each)
        checked = (check_folders(q.experiment, folders, one_seed=len(q.seeds) == 1)
                   if len(folders) > 1 else None)  # fmt: skip
        if checked is None:
            record = read_json(folders[0] / "experiment.json", "record")
            checked = [SeedFolder(folders[0], int(record["seed"]), q.preset, record["settings"])]
        for f in checked:
            if f.seed not in q.seeds:
                raise D2BCError(f"{f.path}: seed {f.seed} is not registered for {q.id} "
                                f"(seeds {', '.join(map(str, q.seeds))})")  # fmt: skip
        headline_rows = read_headline_rows(experiment, checked)
        seeds_line = (f"Seeds in: {', '.join(str(s) for s in dict.fromkeys(f.seed for f in checked))}"
                    f" (registered: {', '.join(map(str, q.seeds))}). "
                    f"{q.better.capitalize()} is better.")  # fmt: skip
        if q.describe:
            have = {(r["row"], r["seed"]) for r in headline_rows if r["metric"] in q.metrics}
            missing = [f"{m} (seed {s})" for s in q.seeds for m in q.describe if (m, s) not in have]
            status = (f"**Not finished**: no value yet for {', '.join(missing)}." if missing
                      else "Finished: every registered method and seed is in.")  # fmt: skip
            sections += [f"## {q.id}: {q.experiment} --preset {q.preset} (descriptive: no test)",
                         "", f"{seeds_line} {status}", "",
                         *per_seed_lines(q, headline_rows), *descriptive_lines(q, headline_rows)]  # fmt: skip
            continue
        rows, ratios = analyse(q, headline_rows, alpha, draws)
        figure = out / "figures" / f"{q.id.lower()}.png"
        plot_ratios(figure, q, rows, ratios)
        table += rows
        ratio_rows += ratios
        body = [[r["metric"], r["arm"], r["control"], "primary" if r["primary"] else "secondary",
                 f"{r['n']}/{len(q.seeds)}", _fmt(r["ratio"]),
                 _interval(r["t_low"], r["t_high"]), _interval(r["boot_low"], r["boot_high"]),
                 _p(r["p"]), _p(r["p_holm"]), r["verdict"]] for r in rows]  # fmt: skip
        header = ["metric", "arm", "control", "family", "seeds", "ratio (geometric mean)",
                  "95% t-interval", "95% bootstrap over seeds", "p (paired t, logs)",
                  "p (Holm)", "verdict"]  # fmt: skip
        twins = [line for f in checked for line in twin_check(f.path, q.twins)]
        sections += [f"## {q.id}: {q.experiment} --preset {q.preset}", "",
                     seeds_line, "",
                     markdown_table(header, body), "",
                     f"![{q.id}: ratios per seed](figures/{figure.name})", "",
                     *([f"- {t}" for t in twins] + [""] if twins else []),
                     *per_seed_lines(q, headline_rows),
                     *descriptive_lines(q, headline_rows)]  # fmt: skip
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "study.csv", table)
    write_csv(out / "ratios.csv", ratio_rows)
    lines = [
        "# The study's answers",
        "",
        f"Computed by `d2bc study {plan_path}` from the folders named below, under the rules of "
        "the pre-registration (docs/results/study.md): ratios are arm over control per seed, "
        "their geometric mean with a 95% t-interval and a percentile bootstrap over seeds; "
        f"the paired t-test on the log ratios, Holm-adjusted over each question's primary "
        f"comparisons per metric; alpha {alpha:g}. A comparison is answered only when every "
        "registered seed is in.",
        "",
        *sections,
        "Folders, and the CPU that ran each:",
        "",
        *[f"- `{d}`: {folder_cpu(d)}" for d in dirs],
        "",
    ]
    return write_page(out / "study.md", lines)
