"""Experiments of the paper: presets plus the wiring of collect -> train -> evaluate -> report.

Each experiment is one module that owns all of its presets:

    EXPERIMENT   a `protocol.Experiment`: its experiment presets (`--preset` of `reproduce`,
                 `collect`, `evaluate`...) and the collect, train, evaluate and report stages
    RUNS         its run configurations, "EXPERIMENT/NAME" -> a fresh `RunConfig` (what each
                 experiment preset trains, by name; `d2bc train --preset`)

The command line finds them through `EXPERIMENTS`, importing a module only when it is used.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from d2bc.errors import D2BCError

STAGES = ("collect", "train", "evaluate", "report")  # reproduce's order (`--until`)

if TYPE_CHECKING:
    from d2bc.config import RunConfig
    from d2bc.experiments.protocol import Experiment

EXPERIMENTS: dict[str, str] = {
    "claw": "d2bc.experiments.claw",
    "claw-alpha": "d2bc.experiments.claw_alpha",
    "carla-route": "d2bc.experiments.carla_route",
    "carla-free": "d2bc.experiments.carla_free",
    "carracing": "d2bc.experiments.carracing",
}


def load_experiment(name: str) -> Experiment:
    if name not in EXPERIMENTS:
        raise D2BCError(
            f"experiment {name!r} is unknown: expected one of {sorted(EXPERIMENTS) or '(none yet)'}"
        )
    return importlib.import_module(EXPERIMENTS[name]).EXPERIMENT


# Modules with run configurations (`RUNS`): every experiment's, and those for imported data.
RUN_PRESET_MODULES: dict[str, str] = {**EXPERIMENTS, "imported": "d2bc.experiments.imported"}


def run_presets() -> dict[str, Callable[[], RunConfig]]:
    """Every run configuration by name ("claw/quick", "carla-free/paper", "imported/quick")."""
    return {name: make for module in RUN_PRESET_MODULES.values()
            for name, make in importlib.import_module(module).RUNS.items()}  # fmt: skip


def run_preset(name: str) -> RunConfig:
    """A fresh copy of the run configuration `name` (EXPERIMENT/NAME), from its module."""
    module = RUN_PRESET_MODULES.get(name.partition("/")[0])
    runs = importlib.import_module(module).RUNS if module else {}
    if name not in runs:
        raise D2BCError(f"run preset {name!r} is unknown: expected one of {sorted(run_presets())}")
    return runs[name]()


def _asking_for_help() -> bool:
    """Whether a subcommand's help is printed: only then are the presets and policy kinds
    listed (listing them imports every experiment, about 2 s, too slow for every command's
    start, and for `d2bc --help`, which lists only the subcommands)."""
    words = sys.argv[1:]
    return bool(words) and words[0] not in ("-h", "--help") and bool({"-h", "--help"} & set(words))


def experiment_preset_help(text: str) -> str:
    """`text`, followed when help is printed by every experiment's presets."""
    if not _asking_for_help():
        return text
    from d2bc.names import EXPERIMENT_PRESETS

    each = [f"{n}: {', '.join(EXPERIMENT_PRESETS[n])}" for n in sorted(EXPERIMENTS)]
    return f"{text} ({'; '.join(each)})"


def policy_kind_help() -> str:
    """What `d2bc train --policy` takes; when help is printed, every registered kind."""
    if not _asking_for_help():
        return "policy kind, e.g. diffusion_2bc (`d2bc train --help` lists them)"
    from d2bc.names import POLICY_KINDS, plugin_policy_names  # no torch: help stays fast

    plugins = plugin_policy_names()
    extra = f"; plugins' entry points: {', '.join(plugins)}" if plugins else ""
    return (f"policy kind: one of {', '.join(POLICY_KINDS)} (and those of $D2BC_PLUGINS "
            f"modules{extra})")  # fmt: skip


def run_preset_help() -> str:
    """What `d2bc train --preset` takes; when help is printed, every run configuration."""
    from d2bc.names import RUN_PRESETS  # the names alone: no experiment is imported

    text = "run configuration, EXPERIMENT/NAME"
    return f"{text}: one of {', '.join(RUN_PRESETS)}" if _asking_for_help() else (
        f"{text}, e.g. claw/quick")  # fmt: skip


def add_config_arguments(p: argparse.ArgumentParser, set_help: str, print_help: str) -> None:
    """--set, --config and --print-config, as `train` and `reproduce` take them."""
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.FIELD=VALUE", help=set_help)  # fmt: skip
    p.add_argument("--config", metavar="FILE",
                   help="overrides from a JSON (or TOML, Python 3.11+) file of sections, e.g. "
                   '{"train": {"epochs": 50}}; --set wins over it')  # fmt: skip
    p.add_argument("--print-config", action="store_true", help=print_help)


def _run(stage: str):
    def run(args: argparse.Namespace) -> int:
        return int(getattr(load_experiment(args.experiment), stage)(args) or 0)

    return run


def _checkpoint_command(
    sub: argparse._SubParsersAction, name: str, text: str, experiments: str, writes: str
) -> argparse.ArgumentParser:
    """A command that measures trained checkpoints (`probe`, `sample-sweep`, `guide`): the
    arguments they share; the caller adds its own."""
    p = sub.add_parser(name, help=text, description=text)
    p.add_argument("experiment", help=experiments)
    p.add_argument("runs", nargs="+", help="training run folders (or saved policies)")
    p.add_argument("--out", required=True, help=f"folder for {writes}")
    p.add_argument("--seed", type=int, default=0, help="the sampling seed (guide: and the routes')")
    p.add_argument("--preset", default="quick",
                   help=experiment_preset_help("the preset the runs were trained with: a run that differs "
                   "from its configuration is named by what it changes (default: quick)"))  # fmt: skip
    p.add_argument("--data-dir", help="folder with the CARLA maps (default: $D2BC_DATA_DIR)")
    p.add_argument("--inference-precision", choices=("auto", "fp32", "bf16"),
                   help="run every policy at this precision instead of its saved one")  # fmt: skip
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_run(name.replace("-", "_")))
    return p


def add_experiment_commands(sub: argparse._SubParsersAction) -> None:
    names = sorted(EXPERIMENTS)
    stages = {
        "collect": "collect an experiment's expert demonstrations into an episode store",
        "evaluate": "evaluate checkpoints with an experiment's protocol",
        "report": "write an experiment's tables and figures from its results",
        "reproduce": "run an experiment end to end: collect, train, evaluate, report",
    }
    for stage, text in stages.items():
        p = sub.add_parser(stage, help=text, description=text)
        p.add_argument("experiment", help=f"one of: {', '.join(names) or '(none yet)'}")
        p.add_argument("--out", required=True, help="output folder")
        p.add_argument("--preset", default="quick",
                       help=experiment_preset_help("the experiment's preset (default: quick)"))  # fmt: skip
        p.add_argument("--seed", type=int, default=0)
        p.add_argument(
            "--data-dir", help="folder with the CARLA maps and routes (default: $D2BC_DATA_DIR)"
        )
        if stage == "evaluate":
            p.add_argument("runs", nargs="+", help="training run folders or checkpoints")
        if stage in ("evaluate", "reproduce"):
            p.add_argument("--video", type=int, default=0, metavar="N",
                           help="driving: film the first N fixed-start rollouts of every "
                           "checkpoint the sweep drives into OUT/videos/ (MP4 with the video "
                           "extra, else GIF)")  # fmt: skip
            p.add_argument(
                "--executor",
                choices=("local", "ray"),
                default="local",
                help="where the checkpoint evaluations run (driving sweeps: ray too)",
            )
            p.add_argument(
                "--address",
                help="--executor ray: the cluster, e.g. auto (default: start a local Ray instance)",
            )
            p.add_argument("--workers", type=int, help="--executor ray: worker actors "
                           "(default: one per CPU)")  # fmt: skip
            p.add_argument(
                "--inference-precision",
                choices=("auto", "fp32", "bf16"),
                help="evaluate every policy at this precision instead of its saved "
                "policy.inference_precision (results are kept apart by precision)",
            )
        if stage == "reproduce":
            p.add_argument("--train-precision", choices=("auto", "fp32", "bf16"),
                           help="train every run at this precision instead of the preset's "
                           "train.precision (driving presets: auto, which is bf16 on CPUs "
                           "with fast bf16 and fp32 elsewhere; fp32 gives every machine "
                           "the same arithmetic)")  # fmt: skip
            add_config_arguments(
                p,
                "override a field of every run it trains, after the preset's own overrides, "
                "e.g. --set train.epochs=20 (repeatable; recorded in experiment.json)",
                "print the preset's settings and its resolved run configuration as JSON, and exit",
            )
            p.add_argument("--variants", nargs="+", metavar="SLUG",
                           help="train and evaluate only these of a variants preset's runs "
                           "(e.g. --preset quick-ablation --variants mse-bc diffusion-bc-ema): "
                           "an ablation in parts, combined per seed by `d2bc seeds`")  # fmt: skip
            p.add_argument("--until", choices=STAGES, default="report",
                           help="stop after this stage (e.g. --until train: collect and train "
                           "on one machine, then rerun the same command to evaluate)")  # fmt: skip
        p.add_argument("--no-progress", action="store_true", help="no progress bars")
        p.set_defaults(func=_run(stage))
    text = ("the junction probe: open-loop mode commitment of route-free driving checkpoints "
            "at every junction approach with more than one way out (Town01, Town02)")  # fmt: skip
    p = _checkpoint_command(sub, "probe", text, "carla-free", "probe.md, its CSVs and figure")
    p.add_argument("--epochs", type=int, nargs="+", help="only these checkpoints' epochs")
    p.add_argument("--towns", nargs="+", default=["Town01", "Town02"],
                   choices=["Town01", "Town02"])  # fmt: skip
    p.add_argument("--samples", type=int, default=64, help="steering samples per frame")
    p.add_argument("--closed-loop", action="store_true",
                   help="probe the policy's own frames: watch the preset's several-start "
                   "rollouts at every approach (closed_loop.md)")  # fmt: skip
    p.add_argument("--after-m", type=float, default=None,
                   help="the window ends this many metres past the junction entry (default 4; "
                   "with --closed-loop 12, the shortest that reads a car lost between the "
                   "exits as lost)")  # fmt: skip
    text = ("the quality-versus-latency curve: each trained policy under each sampler it "
            "takes (DDPM, Diffusion-X, DDIM, flow Euler steps), its task's quality beside "
            "milliseconds per action on this machine")  # fmt: skip
    p = _checkpoint_command(sub, "sample-sweep", text, "claw or carla-free",
                            "sample_sweep.md, sample_sweep.csv and the figure")  # fmt: skip
    p.add_argument("--samplers", nargs="+",
                   help="sampler spellings: ddpm, diffusion-xM, ddim-K, ddim-K-xM (diffusion), "
                   "euler-K, midpoint-K (flow); each policy takes those of its family "
                   "(default: ddpm diffusion-x16 ddim-1 ddim-2 ddim-5 ddim-10 euler-1 euler-2 "
                   "euler-4 euler-8)")  # fmt: skip
    p.add_argument("--repeats", type=int, default=50,
                   help="timed act calls per configuration and batch size, over 5 rounds that "
                   "each time every configuration in turn (default 50)")  # fmt: skip
    p.add_argument("--samples", type=int, default=None,
                   help="samples per scene (claw; default 300) or per frame (carla-free: "
                   "default 64)")  # fmt: skip
    p.add_argument("--towns", nargs="+", default=["Town01"], choices=["Town01", "Town02"],
                   help="carla-free: the towns whose junctions are probed (default Town01)")  # fmt: skip
    text = ("command-guided mode selection: route-free driving checkpoints on the "
            "route-conditioned protocol's routes, unguided and with navigation commands "
            "picking among their samples")  # fmt: skip
    p = _checkpoint_command(
        sub, "guide", text, "carla-free", "guided.md, the rollouts and the figure"
    )
    p.add_argument("--epochs", type=int, nargs="+", help="only these checkpoints' epochs")
    p.add_argument("--towns", nargs="+", default=["Town01"], choices=["Town01", "Town02"])
    p.add_argument("--samples", type=int, default=16,
                   help="samples per step among which a command picks (default 16)")  # fmt: skip
    p.add_argument("--ranks", default="mirrored", choices=["mirrored", "half-even"],
                   help="which sorted sample a command's quantile takes (d2bc.evaluate.commands; "
                   "default mirrored, half-even is the first measurement's rule)")  # fmt: skip
    p.add_argument("--route-preset", default="quick",
                   help="the carla-route preset whose routes are driven (default: quick)")  # fmt: skip
    p.add_argument("--closed-loop", action="store_true",
                   help="also drive the guided rollouts again watched at every junction "
                   "(the closed-loop probe, in OUT/closed-loop/)")  # fmt: skip
    p.add_argument("--after-m", type=float, default=None,
                   help="with --closed-loop: the window ends this many metres past the "
                   "junction entry (default 12, the shortest that reads a car lost between "
                   "the exits as lost)")  # fmt: skip
    text = ("put several `reproduce` folders of one experiment and preset, one seed each, side "
            "by side: each seed's headline numbers, their mean and spread, beside the paper's")  # fmt: skip
    p = sub.add_parser("seeds", help=text, description=text)
    p.add_argument("experiment", help=f"one of: {', '.join(names) or '(none yet)'}")
    p.add_argument("dirs", nargs="+", metavar="DIR", help="output folders of `d2bc reproduce`")
    p.add_argument("--out", required=True, help="folder for seeds.md, seeds.csv and the figure")
    p.add_argument("--against", metavar="ROW",
                   help="also set every other row beside this one, seed by seed (its value "
                   "minus ROW's of the same seed), e.g. --against Diffusion-2BC")  # fmt: skip
    p.add_argument("--by", metavar="SETTING",
                   help="let the folders differ in this one setting of experiment.json, e.g. "
                   "--by bev_palette: each row is named with its value and set beside the same "
                   "row at the first folder's value, seed by seed")  # fmt: skip
    p.set_defaults(func=_run("seeds"))
    text = ("the pre-registered study's answers: per question, paired ratios over seeds with "
            "t and bootstrap intervals, the paired t-test, Holm's correction and the verdict")  # fmt: skip
    p = sub.add_parser("study", help=text, description=text)
    p.add_argument("plan", help="the study's plan (docs/results/study/plan.json)")
    p.add_argument("dirs", nargs="+", metavar="DIR", help="output folders of `d2bc reproduce`")
    p.add_argument("--out", required=True, help="folder for study.md, study.csv and ratios.csv")
    p.set_defaults(func=_study)


def _study(args: argparse.Namespace) -> int:
    from pathlib import Path

    from d2bc.report.study import write_study

    page = write_study(Path(args.plan), [Path(d) for d in args.dirs], Path(args.out),
                       load_experiment)  # fmt: skip
    print(f"study: {page}")
    return 0
