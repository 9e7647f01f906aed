"""The `d2bc` command: collect -> train -> evaluate -> report, `reproduce` for whole experiments."""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from d2bc.errors import D2BCError
from d2bc.experiments import add_config_arguments, policy_kind_help, run_preset_help


def _add_train(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "train",
        help="train a policy on an episode store",
        description=(
            "Train MSE-BC, Diffusion-BC or Diffusion-2BC on an episode store. Configuration comes "
            "from a run preset of the experiment that collected the store (EXPERIMENT/NAME, e.g. "
            "claw/quick) plus --set overrides; the "
            "resolved configuration is saved in the run folder. --resume continues a run from "
            "its folder alone."
        ),
    )
    p.add_argument("store", nargs="?", help="episode store (zarr folder); omit with --resume")
    p.add_argument("--out", help="run folder (created; must be new unless --resume); "
                   "required but with --print-config")  # fmt: skip
    p.add_argument("--policy", help=policy_kind_help())
    p.add_argument("--preset", help=run_preset_help() + " (required unless --resume)")
    p.add_argument("--epochs", type=int, help="shortcut for --set train.epochs=N")
    p.add_argument("--seed", type=int, help="shortcut for --set train.seed=N")
    p.add_argument("--device", help="shortcut for --set train.device=DEV (auto, cpu, cuda)")
    add_config_arguments(
        p,
        "override a configuration field, e.g. --set train.alpha.name=cosine (repeatable)",
        "print the resolved configuration (preset, --config, --set) as JSON and exit without "
        "training",
    )
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument(
        "--nproc",
        type=int,
        help="train on N local processes with DistributedDataParallel (the same as torchrun "
        "--nproc-per-node N -m d2bc train ...): gloo on CPU, NCCL on GPU",
    )
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_train)


def _cmd_train(args: argparse.Namespace) -> int:
    from d2bc.config import RunConfig
    from d2bc.experiments import run_preset
    from d2bc.train import train

    if not args.out and not args.print_config:
        raise D2BCError("train: --out is required (the run folder)")
    out = Path(args.out or ".")
    if args.resume:
        if args.store:
            raise D2BCError(
                f"train --resume: the store comes from {out / 'config.json'}; do not pass "
                f"{args.store!r}"
            )
        if not (out / "config.json").is_file():
            raise D2BCError(
                f"{out / 'config.json'}: cannot resume, the run folder has no config.json"
            )
        config = RunConfig.of_run(out)
    else:
        if not args.store and not args.print_config:
            raise D2BCError("train: give the episode store to train on (or --resume)")
        if not args.preset:
            raise D2BCError(
                "train: --preset is required for a new run: the run configuration of the "
                "experiment that collected the store, e.g. --preset claw/quick (d2bc train "
                "--help lists them)"
            )
        config = run_preset(args.preset)
        config.data.store = args.store or ""
    from d2bc.config import overrides_from_file

    overrides = [*(overrides_from_file(args.config) if args.config else []), *args.overrides]
    for flag, key in (
        ("policy", "policy.kind"),
        ("epochs", "train.epochs"),
        ("seed", "train.seed"),
        ("device", "train.device"),
    ):
        value = getattr(args, flag)
        if value is not None:
            text = json.dumps(value) if not isinstance(value, str) else value
            # a --set of the same field must agree; a --config value yields to the flag
            given = [o.partition("=")[2].strip() for o in args.overrides
                     if o.partition("=")[0].strip() == key]  # fmt: skip
            if any(_parsed(g) != value for g in given):
                raise D2BCError(f"train: --{flag} {text} and --set {key}={given[-1]} disagree; "
                                "give one")  # fmt: skip
            overrides.append(f"{key}={text}")
    if args.store and any(o.partition("=")[0].strip() == "data.store" for o in overrides):
        raise D2BCError(f"train: the store is given twice ({args.store!r} and --set data.store); "
                        "give it once, as the positional argument")  # fmt: skip
    from d2bc.runs import STORE_DERIVED  # an override of these would be replaced

    from_store = [o.partition("=")[0].strip() for o in overrides
                  if o.partition("=")[0].strip() in STORE_DERIVED]  # fmt: skip
    if from_store and from_store[0] == "policy.obs_shape":
        raise D2BCError(
            "--set policy.obs_shape: the policy's input comes from the store's frames, stacked "
            "by data.frame_stack and data.grayscale; set those instead"
        )
    if from_store:
        raise D2BCError(
            f"--set {from_store[0]}: the action space comes from the store's spec (its names, "
            "bounds and size), never from the configuration; to normalise by the range the data "
            "covers instead of the declared bounds, --set data.normalize=data"
        )
    config = config.with_overrides(overrides).validate()
    if args.print_config:  # what the run will use: with the store, its shape and actions
        if config.data.store and Path(config.data.store).exists():
            from d2bc.data.store import EpisodeStore
            from d2bc.train.trainer import resolve_config

            config = resolve_config(config, EpisodeStore.open(config.data.store))
        else:
            print("note: no store given (or not found): the input shape and action space "
                  "below are the preset's placeholders; the store decides them", file=sys.stderr)  # fmt: skip
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    if args.nproc is not None and "WORLD_SIZE" not in os.environ:
        from d2bc.train.distributed import launch

        return launch(args.nproc, _without_nproc(args.argv))
    final = train(config, out, resume=args.resume, progress=not args.no_progress)
    print(f"trained {config.policy.kind} for {config.train.epochs} epochs -> {final}")
    return 0


def _without_nproc(argv: list[str]) -> list[str]:
    """The command line without its --nproc option (what each launched process runs)."""
    kept, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg == "--nproc":
            skip = True
        elif not arg.startswith("--nproc="):
            kept.append(arg)
    return kept


def _add_info(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "info",
        help="summarise an episode store, a saved policy or a run folder",
        description="Print what a store, policy checkpoint or run folder holds.",
    )
    p.add_argument("path")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.add_argument(
        "--check",
        action="store_true",
        help="read every chunk of a store / load every weights file of a run (slow)",
    )
    p.set_defaults(func=_cmd_info)


def _parsed(text: str) -> Any:
    """An override's value as `--set` reads it: JSON where it parses, else the string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def describe_path(path: Path, check: bool = False) -> dict[str, Any]:
    """A summary of whatever d2bc artefact lies at `path`; `check` reads every chunk of a store
    and loads every weights file of a run or policy (damage becomes an error naming it)."""
    from d2bc.data.store import EpisodeStore
    from d2bc.files import read_json, read_jsonl
    from d2bc.policies.io import check_weights_header, load_policy, read_policy_config
    from d2bc.policies.registry import policy_class

    if not path.exists():
        raise D2BCError(f"{path}: no such file or folder")
    if (path / "zarr.json").is_file():
        store = EpisodeStore.open(path)
        summary = {"kind": "episode store", **store.summary()}
        if "BEVDriving" in store.spec.env_id and "junction_coverage" not in store.metadata:
            summary["junction_coverage"] = _junction_coverage(store)  # recorded: in metadata
        if check:
            summary["checked_chunks"] = store.check()
        return summary
    config_file = path / "config.json"
    if config_file.is_file():
        payload = read_json(config_file, "d2bc run or policy configuration")
        if isinstance(payload, dict) and "run" in payload:
            from d2bc.runs import RunDir

            run = RunDir(path)
            config = run.config()
            rows, torn = read_jsonl(run.metrics_file)
            checkpoints = run.checkpoints()
            summary = {
                "kind": "training run",
                "path": str(path),
                "policy": config.policy.kind,
                "epochs_done": rows[-1]["epoch"] if rows else 0,
                "epochs_planned": config.train.epochs,
                "checkpoints": [e for e, _ in checkpoints],
                "last_metrics": rows[-1] if rows else None,
                "metrics_last_line_torn": torn,
                "hardware": payload.get("hardware"),
                "data": payload.get("data"),
            }
            if check:
                folders = [p for _, p in checkpoints]
                folders += [run.policy_dir] if run.policy_dir.is_dir() else []
                for folder in folders:
                    load_policy(folder)
                if run.resumable:
                    _check_trainer_state(run.state_file)
                summary["checked_weights"] = len(folders)
            else:
                for _, folder in checkpoints:
                    check_weights_header(folder / "model.safetensors")
            return summary
        policy = read_policy_config(path)
        weights = path / "model.safetensors"
        # The saved sampler's section: policy.diffusion or policy.flow (none: deterministic).
        family = policy_class(policy["kind"]).sampler_family
        summary = {
            "kind": "policy",
            "path": str(path),
            "policy": policy["kind"],
            "observation": policy.get("observation"),
            "action": policy.get("action"),
            "sampler": policy["policy"].get(family) if family else None,
            "weights_mb": round(weights.stat().st_size / 2**20, 2) if weights.is_file() else None,
            "metadata": policy.get("metadata"),
        }
        if check:
            load_policy(path)
            summary["checked_weights"] = 1
        else:
            check_weights_header(weights)
        return summary
    raise D2BCError(
        f"{path}: not an episode store, policy or run folder (no zarr.json or config.json)"
    )


def _junction_coverage(store) -> dict[str, Any]:
    """A driving store's junction coverage, computed from its poses for a store collected
    before it was recorded (needs the town's map: $D2BC_DATA_DIR or the download cache)."""
    from d2bc.envs.driving.demonstrations import store_coverage

    try:
        return store_coverage(store, None)[1]
    except D2BCError as exc:
        return {"unavailable": str(exc)}


def _check_trainer_state(path: Path) -> None:
    from d2bc.train.trainer import read_trainer_state

    read_trainer_state(path)


def _cmd_info(args: argparse.Namespace) -> int:
    summary = describe_path(Path(args.path), check=args.check)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        _print_tree(summary)
    return 0


def _print_tree(data: dict[str, Any], indent: int = 0) -> None:
    for key, value in data.items():
        if isinstance(value, dict) and value:
            print(" " * indent + f"{key}:")
            _print_tree(value, indent + 2)
        else:
            print(" " * indent + f"{key}: {value}")


def _add_drive(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "drive",
        help="drive one rollout in the embedded CARLA-map simulator, save a GIF and a summary",
        description=(
            "Drive the PID expert or a trained policy on Town01 / Town02 and write "
            "OUT/rollout.mp4 or rollout.gif (--video; the BEV beside a map inset with the "
            "trajectory) and "
            "OUT/summary.json (distance, completion, ending, trajectory)."
        ),
    )
    p.add_argument("--policy", default="expert",
                   help="'expert', a finished run folder, or a saved policy or checkpoint folder")  # fmt: skip
    p.add_argument("--town", default="Town01", choices=["Town01", "Town02"])
    p.add_argument("--route", default="leaderboard:0", help="'leaderboard:N' or 'random'")
    p.add_argument("--route-free", action="store_true", help="no route channel, relaxed rules")
    p.add_argument("--max-steps", type=int, default=3000, help="horizon (0.1 s steps)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--inference-precision",
        choices=("auto", "fp32", "bf16"),
        help="drive the policy at this precision instead of its saved policy.inference_precision",
    )
    p.add_argument("--data-dir", help="folder with maps/ and routes/ (default: $D2BC_DATA_DIR)")
    p.add_argument("--video", default="auto", choices=("auto", "mp4", "gif"),
                   help="rollout.mp4 (every step, the `video` extra) or rollout.gif (at most "
                   "300 frames); auto: mp4 where imageio-ffmpeg is installed")  # fmt: skip
    p.add_argument("--out", required=True)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_cmd_drive)


def _cmd_drive(args: argparse.Namespace) -> int:
    from d2bc.evaluate.drive import drive

    summary = drive(
        args.policy,
        args.town,
        args.route,
        Path(args.out),
        seed=args.seed,
        route_free=args.route_free,
        max_steps=args.max_steps,
        data_dir=args.data_dir,
        progress=not args.no_progress,
        inference_precision=args.inference_precision,
        video=args.video,
    )
    summary.pop("trajectory")
    print(json.dumps(summary, indent=2))
    return 0


def _add_formats(sub: argparse._SubParsersAction) -> None:
    formats_in = ("diffusion-policy", "robomimic", "minari")  # d2bc.data.formats.FORMATS_IN
    text = ("read demonstrations of another library into a new episode store: a "
            "diffusion_policy replay buffer (zarr v2 or v3), a robomimic HDF5 file or a Minari "
            "dataset (d2bc.data.formats; docs/tutorial.md)")  # fmt: skip
    p = sub.add_parser("import", help=text, description=text)
    p.add_argument("format", choices=formats_in)
    p.add_argument("source", help="the file or folder (minari: a dataset folder or local id)")
    p.add_argument("--out", required=True, help="the new episode store (zarr folder)")
    p.add_argument("--obs-key", help="the image array (default: img, image, ... or the one "
                   "array shaped like frames)")  # fmt: skip
    p.add_argument("--action-key", default="action",
                   help="the action array (default: action; robomimic: actions)")  # fmt: skip
    p.add_argument("--env-id", help="the environment the store records (default: the source's)")
    p.add_argument("--control-hz", type=float, help="steps per second, where the source says none")
    p.set_defaults(func=_cmd_import)
    text = ("write an episode store's frames and actions in another library's format: a "
            "diffusion_policy replay buffer (zarr v2) or a Minari dataset")  # fmt: skip
    p = sub.add_parser("export", help=text, description=text)
    p.add_argument("format", choices=("diffusion-policy", "minari"))
    p.add_argument("store", help="the episode store (zarr folder)")
    p.add_argument("--out", required=True, help="diffusion-policy: the new replay buffer; "
                   "minari: the datasets root (MINARI_DATASETS_PATH) to write into")  # fmt: skip
    p.add_argument("--dataset-id", help="minari: the new dataset's id, e.g. me/carracing-v0")
    p.add_argument("--zarr-format", type=int, default=2, choices=(2, 3),
                   help="diffusion-policy: zarr format (default 2, what diffusion_policy reads)")  # fmt: skip
    p.set_defaults(func=_cmd_export)


def _cmd_import(args: argparse.Namespace) -> int:
    from d2bc.data.formats import import_store

    store = import_store(args.format, args.source, Path(args.out), args.obs_key,
                         args.action_key, args.env_id, args.control_hz)  # fmt: skip
    spec = store.spec
    print(f"import: {store.num_episodes} episodes, {store.num_steps} steps of {spec.obs_shape} "
          f"frames and {spec.action_dim} actions -> {store.path}; train it with `d2bc train "
          f"{store.path} --preset imported/quick --policy diffusion_2bc --out RUN`")  # fmt: skip
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from d2bc.data.formats import export_cannot_carry, export_diffusion_policy, export_minari
    from d2bc.data.store import EpisodeStore

    store = EpisodeStore.open(args.store)
    lost = export_cannot_carry(store, args.format)
    if args.format == "minari":
        if not args.dataset_id:
            raise D2BCError("export minari: give --dataset-id, e.g. me/carracing-v0")
        written = export_minari(store, Path(args.out), args.dataset_id)
    else:
        written = export_diffusion_policy(store, Path(args.out), args.zarr_format)
    print(f"export: {store.num_episodes} episodes, {store.num_steps} steps -> {written}")
    if lost:
        print(f"export: not carried: {'; '.join(lost)}")
    return 0


def _add_teleop(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "teleop",
        help="record your own CarRacing demonstrations with the keyboard",
        description="Drive CarRacing-v3 with the arrow keys; each finished episode is appended "
        "to the store (Backspace discards the episode, Esc stops). Train on it with `d2bc train`.",
    )
    p.add_argument("--out", required=True, help="episode store to create or extend (.zarr)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--seed", type=int, default=0, help="track seed of the first episode")
    p.add_argument("--min-score", type=float, help="keep only episodes above this score")
    p.set_defaults(func=_cmd_teleop)


def _cmd_teleop(args: argparse.Namespace) -> int:
    from d2bc.envs.carracing.record import teleop

    store = teleop(args.out, args.episodes, args.seed, args.min_score)
    print(f"{args.out}: {store.num_episodes} episodes, {store.num_steps} steps")
    return 0


def build_parser() -> argparse.ArgumentParser:
    from d2bc import __version__
    from d2bc.experiments import add_experiment_commands

    parser = argparse.ArgumentParser(
        prog="d2bc",
        description=(
            "Offline behaviour cloning with diffusion models: MSE-BC, Diffusion-BC and "
            "Diffusion-2BC. Stages: collect -> train -> evaluate -> report; "
            "`reproduce` runs a whole experiment of the paper."
        ),
    )
    parser.add_argument("--version", action="version", version=f"d2bc {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_train(sub)
    _add_info(sub)
    _add_drive(sub)
    _add_teleop(sub)
    _add_formats(sub)
    add_experiment_commands(sub)
    _check_numbers(parser)
    return parser


SEED_MAX = 2**63 - 1  # numpy's SeedSequence takes seeds >= 0, torch.manual_seed below 2**64


def _seed(text: str) -> int:
    value = int(text)
    if not 0 <= value <= SEED_MAX:
        raise argparse.ArgumentTypeError(f"{value} is not a seed: expected 0 to 2**63 - 1")
    return value


def _count(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value}: expected a whole number >= 1")
    return value


def _finite(text: str) -> float:
    value = float(text)
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text}: expected a finite number")
    return value


# Python's int/float names the type in argparse's message; the checked types keep it.
_seed.__name__, _count.__name__, _finite.__name__ = "seed", "count", "number"


def _check_numbers(parser: argparse.ArgumentParser) -> None:
    """Every number a command takes is checked by meaning, by one rule: `--seed` is a seed,
    every other whole number (counts, epochs, steps, workers) is >= 1, every other number
    finite. A new option declared `type=int` or `type=float` is covered without a case."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for command in action.choices.values():
                _check_numbers(command)
        elif action.type is int:
            action.type = _seed if action.dest == "seed" else _count
        elif action.type is float:
            action.type = _finite


class Terminated(KeyboardInterrupt):
    """SIGTERM, handled as SIGINT is: finished work is kept and the user told how to go on."""


def _terminate(signum, frame) -> None:
    raise Terminated


# How each command continues after an interruption.
CONTINUE = {
    "train": "rerun it with --resume",
    "teleop": "rerun it: finished episodes are kept in the store",
    "info": "rerun it",
    "drive": "rerun it",
}


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser.parse_args(argv)
    args.argv = argv
    previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        return int(args.func(args) or 0)
    except D2BCError as exc:
        print(f"d2bc {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # the file system refused (permissions, a full disk, ...)
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"d2bc {args.command}: error: {where}{exc.strerror or exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        how = CONTINUE.get(args.command, "run the same command again to continue where it stopped")
        what = "terminated" if isinstance(exc, Terminated) else "interrupted"
        print(f"d2bc {args.command}: {what}; finished work is kept ({how})", file=sys.stderr)
        return 143 if isinstance(exc, Terminated) else 130
    finally:
        signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
