"""The protocol every experiment follows: collect -> train -> evaluate -> report.

An experiment is one `Experiment` object (each module's `EXPERIMENT`) with its presets and
four stages; the command line (`d2bc collect|evaluate|report|reproduce NAME`) and `reproduce`'s
bookkeeping (experiment.json, timing, the closing summary) are written once, here.

    DIR/experiment.json     name, preset, seed and the preset's settings of the last reproduce
    DIR/data/               collect_stage: the training store (and what the task needs beside it)
    DIR/runs/<run>/         train_stage: one RunDir per training (common.train_all)
    DIR/...                 evaluate_stage: the task's results files (`results_files`)
    DIR/<report>.md         report_stage: tables beside the paper's, figures under DIR/figures

`d2bc seeds NAME DIR DIR ...` puts several such folders (one seed each) side by side from each
experiment's `headline` numbers (`d2bc.report.seeds`).
"""

from __future__ import annotations

import argparse
import json
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Generic, TypeVar

from d2bc.data.store import EpisodeStore
from d2bc.errors import D2BCError
from d2bc.evaluate.executors import check_executor
from d2bc.evaluate.video import resolve_format
from d2bc.experiments import STAGES  # noqa: F401  (reproduce's order, `--until`)
from d2bc.experiments.common import choose_preset, method_trainings, train_all
from d2bc.files import atomic_write_json, one_writer
from d2bc.policies.io import check_precision_override

if TYPE_CHECKING:
    from d2bc.report.seeds import Headline

P = TypeVar("P")


@dataclass(frozen=True)
class Context:
    """Where and how one command runs an experiment."""

    out: Path
    preset: str
    seed: int
    data_dir: str | None = None
    progress: bool = True
    executor: str = "local"  # where evaluations run: evaluate.executors.EXECUTORS
    address: str | None = None  # --executor ray: the cluster (None: a local instance)
    workers: int | None = None  # --executor ray: actors (None: one per CPU)
    inference_precision: str | None = None  # evaluations: replaces each policy's saved one
    variants: tuple[str, ...] | None = None  # reproduce --variants: only these of its variants
    # reproduce --train-precision: every run it trains at this train.precision instead of the
    # preset's (`auto` follows the CPU: bf16 where it has fast bf16, so one preset trains in
    # fp32 on one machine and bf16 on another; fp32 pins it).
    train_precision: str | None = None
    video: int = 0  # evaluate/reproduce --video N: film the first N rollouts per checkpoint
    # reproduce --config FILE, then --set: "section.field=value" for every run it trains
    overrides: tuple[str, ...] = ()
    until: str = "report"  # reproduce --until: the last stage it runs (STAGES)

    @classmethod
    def of(cls, args: argparse.Namespace) -> Context:
        return cls(
            Path(args.out),
            args.preset,
            int(args.seed),
            getattr(args, "data_dir", None),
            not getattr(args, "no_progress", False),
            getattr(args, "executor", None) or "local",
            getattr(args, "address", None),
            getattr(args, "workers", None),
            getattr(args, "inference_precision", None),
            tuple(args.variants) if getattr(args, "variants", None) else None,
            getattr(args, "train_precision", None),
            int(getattr(args, "video", 0) or 0),
            _overrides(args),
            getattr(args, "until", None) or "report",
        )


def _overrides(args: argparse.Namespace) -> tuple[str, ...]:
    from d2bc.config import overrides_from_file

    config = getattr(args, "config", None)
    return (*(overrides_from_file(config) if config else []), *getattr(args, "overrides", []))


class Experiment(ABC, Generic[P]):
    """One experiment of the paper: its presets (P: the experiment-level settings) and stages.

    `train_stage` trains every registered method `exp.trainings` times from `exp.run_config()`;
    an experiment with another training plan (Claw's data fractions and alpha schedules)
    overrides it and still trains through `common.train_all`.
    """

    summary_ends_at = "## "  # reproduce prints the report page up to this marker
    headline_note = ""  # `d2bc seeds`: what the headline numbers are, under its table
    executors: tuple[str, ...] = ("local",)  # where its evaluations can run

    def __init__(self, name: str, presets: Mapping[str, P]) -> None:
        self.name = name
        self.presets = presets

    def preset(self, name: str) -> P:
        return choose_preset(self.name, self.presets, name)

    films_rollouts = False  # `--video N` films its evaluation rollouts

    def check(self, ctx: Context) -> P:
        """The preset, once the command's choices are known to be valid (before any work)."""
        exp = self.preset(ctx.preset)
        if ctx.executor not in self.executors:
            raise D2BCError(
                f"--executor {ctx.executor!r}: {self.name} evaluates with one of "
                f"{list(self.executors)} (Ray runs the driving checkpoint sweeps)"
            )
        check_executor(ctx.executor, ctx.address, ctx.workers)
        check_precision_override(ctx.inference_precision)
        check_precision_override(ctx.train_precision, "--train-precision")
        if ctx.video and not self.films_rollouts:
            raise D2BCError(f"--video {ctx.video}: {self.name} has no rollouts to film (the "
                            "driving experiments do)")  # fmt: skip
        if ctx.video:
            resolve_format("auto")
        if ctx.overrides:  # checked on the run configuration now, before any work
            from d2bc.runs import STORE_DERIVED

            derived = [o for o in ctx.overrides if o.partition("=")[0].strip() in STORE_DERIVED]
            if derived:
                raise D2BCError(f"--set {derived[0]}: the input shape and action space come "
                                "from the collected data, never from the configuration")  # fmt: skip
            exp = replace(exp, overrides=(*exp.overrides, *ctx.overrides))  # type: ignore[type-var]
            exp.run_config()  # type: ignore[attr-defined]
        return exp if ctx.variants is None else choose_variants(self.name, ctx.preset, exp,
                                                                ctx.variants)  # fmt: skip

    # ------------------------------------------------------------------ stages
    @abstractmethod
    def collect_stage(self, ctx: Context, exp: P) -> Path:
        """Collect (or extend) the expert data; returns the training store."""

    def train_stage(self, ctx: Context, exp: P, store: Path) -> list[Path]:
        plan = method_trainings(exp.run_config, store, exp.trainings, ctx.seed)  # type: ignore[attr-defined]
        return train_all(self.name, ctx.out, plan, ctx.progress, ctx.train_precision)

    @abstractmethod
    def evaluate_stage(self, ctx: Context, exp: P, runs: list[Path]) -> str:
        """Evaluate the runs (or checkpoints); returns one line saying what was written."""

    @abstractmethod
    def report_stage(self, ctx: Context) -> Path:
        """Write the report page from the results on disk; returns its path."""

    @abstractmethod
    def results_files(self, out: Path) -> list[Path]:
        """The tidy results a researcher reads first."""

    @abstractmethod
    def headline(self, out: Path) -> list[Headline]:
        """The numbers of the main table of one finished folder, for `d2bc seeds`."""

    # ------------------------------------------------------------------ command line
    def collect(self, args: argparse.Namespace) -> int:
        ctx = Context.of(args)
        exp = self.check(ctx)
        with one_writer(ctx.out):
            store = EpisodeStore.open(self.collect_stage(ctx, exp))
        print(f"{self.name} data: {store.path} ({store.num_episodes} episodes, "
              f"{store.num_steps} steps)")  # fmt: skip
        return 0

    def evaluate(self, args: argparse.Namespace) -> int:
        ctx = Context.of(args)
        exp = self.check(ctx)
        with one_writer(ctx.out):
            print(self.evaluate_stage(ctx, exp, [Path(r) for r in args.runs]))
        return 0

    def report(self, args: argparse.Namespace) -> int:
        ctx = Context.of(args)
        with one_writer(ctx.out):
            print(f"report: {self.report_stage(ctx)}")
        return 0

    def seeds(self, args: argparse.Namespace) -> int:
        from d2bc.report.seeds import write_seeds

        with one_writer(Path(args.out)):
            dirs = [Path(d) for d in args.dirs]
            print(f"seeds: {write_seeds(self, dirs, Path(args.out), args.against, args.by)}")
        return 0

    def probe(self, args: argparse.Namespace) -> int:
        raise D2BCError(
            f"probe {self.name}: the junction probe measures driving policies (carla-free)"
        )

    def sample_sweep(self, args: argparse.Namespace) -> int:
        raise D2BCError(
            f"sample-sweep {self.name}: offered for claw and carla-free, whose quality "
            "measures (mode coverage, the junction probe) score a policy's samples"
        )

    def guide(self, args: argparse.Namespace) -> int:
        raise D2BCError(
            f"guide {self.name}: command-guided driving steers route-free driving policies "
            "(carla-free)"
        )

    def reproduce(self, args: argparse.Namespace) -> int:
        ctx = Context.of(args)
        exp = self.check(ctx)
        if getattr(args, "print_config", False):
            print(json.dumps({"experiment": self.name, "preset": ctx.preset,
                              "settings": asdict(exp),  # type: ignore[call-overload]
                              "run": exp.run_config().to_dict()}, indent=2))  # type: ignore[attr-defined]  # fmt: skip
            return 0
        with one_writer(ctx.out):
            return self._reproduce(ctx, exp)

    def _reproduce(self, ctx: Context, exp: P) -> int:
        record: dict[str, Any] = {"experiment": self.name, "preset": ctx.preset,
                                  "seed": ctx.seed, "settings": asdict(exp)}  # type: ignore[call-overload]  # fmt: skip
        atomic_write_json(ctx.out / "experiment.json", _with_earlier_variants(ctx.out, record))
        start = time.perf_counter()
        store = self.collect_stage(ctx, exp)
        if ctx.until == "collect":
            return self._stopped(ctx, "collect", start)
        runs = self.train_stage(ctx, exp, store)
        if ctx.until == "train":
            return self._stopped(ctx, "train", start)
        self.evaluate_stage(ctx, exp, runs)
        if ctx.until == "evaluate":
            return self._stopped(ctx, "evaluate", start)
        page = self.report_stage(ctx)
        text = page.read_text()
        cut = text.find(self.summary_ends_at, 1)
        print(text if cut < 0 else text[:cut])
        print(f"[{self.name}] finished in {time.perf_counter() - start:.0f} s")
        print(f"[{self.name}] results: " + ", ".join(map(str, self.results_files(ctx.out))))
        print(f"[{self.name}] report: {page}; figures: {ctx.out / 'figures'}")
        return 0

    def _stopped(self, ctx: Context, stage: str, start: float) -> int:
        print(f"[{self.name}] stopped after {stage} (--until {stage}) in "
              f"{time.perf_counter() - start:.0f} s; rerun without --until to go on: "
              f"{ctx.out}")  # fmt: skip
        return 0


def choose_variants(experiment: str, preset: str, exp: P, names: tuple[str, ...]) -> P:
    """The preset with only the named variants (`reproduce --variants`), in its own order: an
    ablation run in parts that each fit a sitting, into one folder or one folder per part
    (`d2bc seeds` combines the parts of a seed)."""
    offered = [v[0] for v in getattr(exp, "variants", ())]
    if not offered:
        raise D2BCError(f"--variants: preset {preset!r} of {experiment} trains no variants; the "
                        "option picks some of a variants preset's (e.g. carla-free "
                        "--preset quick-ablation)")  # fmt: skip
    for name in names:
        if name not in offered or names.count(name) > 1:
            why = "twice" if name in offered else f"not a variant of preset {preset!r}"
            raise D2BCError(f"--variants {name!r}: {why}; expected some of {offered}")
    return replace(exp, variants=tuple(v for v in exp.variants if v[0] in names))  # type: ignore[attr-defined, type-var]


def _with_earlier_variants(out: Path, record: dict[str, Any]) -> dict[str, Any]:
    """The record of a reproduce into a folder that holds other variants of the same
    experiment, seed and settings (an earlier part): it lists the earlier ones too, since
    the folder's results hold them. Anything else replaces the earlier record."""
    try:
        earlier = json.loads((out / "experiment.json").read_text())
    except (OSError, ValueError):
        return record
    from d2bc.report.seeds import shared_settings

    now = json.loads(json.dumps(record))  # tuples as lists, as the earlier record has them
    before = earlier.get("settings") if isinstance(earlier, dict) else None
    if not isinstance(before, dict):
        return record
    mine, theirs = now["settings"].get("variants"), before.get("variants")
    same_run = all(earlier.get(k) == now[k] for k in ("experiment", "seed"))
    if not (mine and theirs and same_run
            and shared_settings(before) == shared_settings(now["settings"])):  # fmt: skip
        return record
    slugs = {v[0] for v in mine}
    merged = [v for v in theirs if v[0] not in slugs] + mine
    return {**record, "settings": {**record["settings"], "variants": merged}}
