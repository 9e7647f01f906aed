"""What the experiments share: the three methods and the loop that trains each of them."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TypeVar

from d2bc.config import RunConfig
from d2bc.errors import D2BCError
from d2bc.policies.registry import compared_kinds, method_name, method_slug
from d2bc.runs import RunDir, config_differences
from d2bc.train import train

P = TypeVar("P")


def choose_preset(experiment: str, presets: Mapping[str, P], name: str) -> P:
    if name not in presets:
        raise D2BCError(
            f"{experiment} preset {name!r} is unknown: expected one of {sorted(presets)}"
        )
    return presets[name]


@dataclass(frozen=True)
class Training:
    """One training run of an experiment: its folder under out/runs, log label and config."""

    run: str
    label: str
    config: RunConfig


def train_all(
    name: str, out: Path, trainings: Iterable[Training], progress: bool,
    precision: str | None = None,
) -> list[Path]:  # fmt: skip
    """Train each run into out/runs/<run>; finished runs are kept and interrupted ones resumed.
    `precision` (`reproduce --train-precision`) replaces each run's `train.precision`; it is
    part of the run's configuration, so a run trained at another one is never reused."""
    runs = []
    for training in trainings:
        run_dir = out / "runs" / training.run
        if precision is not None:
            training.config.train.precision = precision
        train_or_reuse(name, run_dir, training.config, training.label, progress)
        runs.append(run_dir)
    return runs


def training_seed(seed: int, trainings: int, k: int) -> int:
    """`train.seed` of model k of `trainings` in an experiment run with `seed`.

    Seed s owns the block s * trainings ... s * trainings + trainings - 1, so no two seeds of
    one preset train the same model where the data does not depend on the seed (the
    route-conditioned expert drives one route). `seed + k` gave seed 1's model 0 the weights
    of seed 0's model 1. With one training per method the result is `seed` itself."""
    if not 0 <= k < trainings:
        raise ValueError(f"model index {k} is outside 0..{trainings - 1}")
    return seed * trainings + k


def method_trainings(
    make_config: Callable[[], RunConfig], store: Path, trainings: int, seed: int
) -> list[Training]:
    """Every compared method (`compared_kinds`) `trainings` times as <slug>-<k>, model k with
    `train.seed = training_seed(seed, trainings, k)`."""
    plan = []
    for k in range(trainings):
        for kind in compared_kinds():
            config = make_config()
            config.policy.kind = kind
            config.data.store = str(store)
            config.train.seed = training_seed(seed, trainings, k)
            label = f"{method_name(kind)} #{k}"
            plan.append(Training(f"{method_slug(kind)}-{k}", label, config.validate()))
    return plan


def method_variants() -> tuple[tuple[str, str, tuple[str, ...]], ...]:
    """Every compared method as a preset variant (`DrivingPreset.variants`: slug, kind, no
    overrides), so that `reproduce --variants` can train one method per sitting. A variant
    trains what `method_trainings` trains under the same slug (the same configuration and
    seed), so the parts of a seed are its whole, run apart."""
    return tuple((method_slug(kind), kind, ()) for kind in compared_kinds())


def train_or_reuse(name: str, run_dir: Path, config: RunConfig, label: str, progress: bool) -> None:
    """Keep a finished run whose recorded configuration is exactly `config`, resume an
    interrupted one (the trainer refuses a changed configuration), else train it; a finished
    run with another configuration is an error, never silently reused."""
    run = RunDir(run_dir)
    if run.finished:
        differences = config_differences(run.config(), config)
        if differences:
            raise D2BCError(
                f"{run_dir}: a finished run with another configuration ("
                + "; ".join(f"{k}: {a!r} there, {b!r} now" for k, (a, b) in differences.items())
                + "): use a new --out, or delete the run to retrain it"
            )
        return
    print(f"[{name}] training {label} -> {run_dir}", flush=True)
    start = time.perf_counter()
    train(config, run_dir, resume=run.resumable, progress=progress)
    print(f"[{name}]   done in {time.perf_counter() - start:.0f} s", flush=True)
