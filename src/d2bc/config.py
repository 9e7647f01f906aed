"""Run configuration (policy + data + training), validation and command-line overrides.

The named run configurations (`claw/quick`, `carla-free/paper`, ...) belong to the
experiments that train them: `d2bc.experiments.run_preset`.

A run is fully described by one `RunConfig`; it is saved resolved into the run folder, so a run
can be inspected, resumed and repeated from that file alone.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from d2bc.data.frames import STACK_STARTS
from d2bc.errors import D2BCError
from d2bc.files import read_json
from d2bc.hardware import PRECISIONS
from d2bc.policies.alpha import AlphaSchedule
from d2bc.policies.config import PolicyConfig
from d2bc.typed import check as _check
from d2bc.typed import from_dict

LR_SCHEDULES = ("fixed", "cosine")
NORMALIZE_MODES = ("bounds", "data")


@dataclass
class DataConfig:
    """Which steps of which store, and how observations are built from its frames."""

    store: str = ""
    frame_stack: int = 4
    grayscale: bool = True
    # The first k - 1 steps of an episode: the current frame repeated (the paper's CARLA input,
    # Sec. 5.3) or the episode's first frame (gymnasium's FrameStackObservation, CarRacing).
    stack_start: str = "current"
    fraction: float = 1.0  # seeded subset of episodes (Claw's 90% runs)
    val_fraction: float = 0.0
    normalize: str = "bounds"  # actions to [-1, 1] from the store's bounds, or the data's min/max
    # Random shift of the training batch's images by up to this many pixels (pad and crop,
    # `data.augment`; DrQ used 4 at 84 px); 0: off, as in every preset (runs saved before: off).
    random_shift: int = field(default=0, metadata={"absent": 0})

    def input_shape(self, height: int, width: int, colours: int = 3) -> tuple[int, int, int]:
        """The policy's input (channels, H, W) for frames of this size: `frame_stack` frames of
        1 channel (grayscale) or `colours`; `policy.obs_shape` is always this, never set alone."""
        return (self.frame_stack * (1 if self.grayscale else colours), height, width)

    def validate(self) -> None:
        _check(self.frame_stack >= 1, "data.frame_stack", self.frame_stack, ">= 1")
        _check(
            self.stack_start in STACK_STARTS, "data.stack_start", self.stack_start,
            f"one of {STACK_STARTS}",
        )  # fmt: skip
        _check(0 < self.fraction <= 1, "data.fraction", self.fraction, "0 < fraction <= 1")
        _check(0 <= self.val_fraction < 1, "data.val_fraction", self.val_fraction, "in [0, 1)")
        _check(self.random_shift >= 0, "data.random_shift", self.random_shift,
               "pixels >= 0 (0: off)")  # fmt: skip
        _check(
            self.normalize in NORMALIZE_MODES,
            "data.normalize",
            self.normalize,
            f"one of {NORMALIZE_MODES}",
        )


MAX_BATCH = 2**20  # a million samples: beyond any machine's memory at these image sizes


@dataclass
class TrainConfig:
    """Optimisation, schedules, checkpointing and speed options (paper Table S3 defaults)."""

    epochs: int = field(default=300, metadata={"minimum": 1})
    batch_size: int = field(default=32, metadata={"minimum": 1})  # a batch holds a sample
    lr: float = 1e-4
    lr_schedule: str = "fixed"
    weight_decay: float = 0.0
    grad_clip: float | None = None
    alpha: AlphaSchedule = field(default_factory=AlphaSchedule)
    checkpoint_every: int = 50  # inference checkpoints, all kept (protocols sweep them)
    state_every: int = 1  # resumable trainer state (latest only, overwritten atomically)
    eval_every: int = 0  # 0: no evaluation hook
    seed: int = 0
    device: str = "auto"  # auto | cpu | cuda | cuda:N
    precision: str = "fp32"  # fp32 | bf16 | auto (bf16 where the hardware has fast bf16)
    channels_last: bool = True
    compile: bool = False
    tensorboard: bool = False  # RUN/tensorboard/ (`d2bc.train.loggers`; the tensorboard extra)
    wandb: bool = field(default=False, metadata={"absent": False})  # Weights & Biases (extra)
    # Exponential moving average of the weights (`d2bc.train.ema`): 0 is off (the paper's
    # runs); e.g. 0.999. Checkpoints then hold both weight sets and evaluation uses the EMA's.
    ema_decay: float = field(default=0.0, metadata={"absent": 0.0})  # runs saved before: off

    def validate(self) -> None:
        _check(self.epochs >= 1, "train.epochs", self.epochs, "an integer >= 1")
        _check(1 <= self.batch_size <= MAX_BATCH, "train.batch_size", self.batch_size,
               f"an integer from 1 to {MAX_BATCH} (a batch larger than the store is one "
               "batch of the whole store)")  # fmt: skip
        _check(self.lr > 0, "train.lr", self.lr, "> 0")
        _check(
            self.lr_schedule in LR_SCHEDULES,
            "train.lr_schedule",
            self.lr_schedule,
            f"one of {LR_SCHEDULES}",
        )
        _check(self.weight_decay >= 0, "train.weight_decay", self.weight_decay, ">= 0")
        _check(
            self.grad_clip is None or self.grad_clip > 0,
            "train.grad_clip",
            self.grad_clip,
            "None or > 0",
        )
        _check(self.checkpoint_every >= 1, "train.checkpoint_every", self.checkpoint_every, ">= 1")
        _check(self.state_every >= 1, "train.state_every", self.state_every, ">= 1")
        _check(self.eval_every >= 0, "train.eval_every", self.eval_every, ">= 0 (0 disables)")
        _check(
            self.precision in PRECISIONS, "train.precision", self.precision, f"one of {PRECISIONS}"
        )
        _check(
            self.device == "auto" or self.device == "cpu" or self.device.startswith("cuda"),
            "train.device",
            self.device,
            "auto, cpu, cuda or cuda:N",
        )
        _check(0.0 <= self.ema_decay < 1.0, "train.ema_decay", self.ema_decay, "in [0, 1) (0: off)")
        self.alpha.validate()


@dataclass
class RunConfig:
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    data: DataConfig = field(default_factory=DataConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def validate(self) -> RunConfig:
        self.policy.validate()
        self.data.validate()
        self.train.validate()
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(
        cls, data: dict[str, Any], source: str = "run config", complete: bool = False
    ) -> RunConfig:
        """Typed and checked; `complete` for a saved run, where a missing key is an error."""
        return from_dict(cls, data, source, complete)

    @classmethod
    def of_run(cls, run_dir: Path) -> RunConfig:
        """The configuration a run folder's config.json records (every field, checked)."""
        manifest = run_dir / "config.json"
        payload = read_json(manifest, "training run's configuration (d2bc train writes it)")
        if not isinstance(payload, dict) or not isinstance(payload.get("run"), dict):
            raise D2BCError(f"{manifest}: no 'run' section: not a d2bc training run's config.json")
        return cls.from_dict(payload["run"], f"{manifest}: run", complete=True)

    def with_overrides(self, assignments: Sequence[str]) -> RunConfig:
        """Apply "section.field=value" strings (value parsed as JSON, else taken as text)."""
        tree = self.to_dict()
        for item in assignments:
            key, sep, raw = item.partition("=")
            if not sep:
                raise D2BCError(f"override {item!r} is invalid: expected section.field=value")
            node = tree
            parts = key.strip().split(".")
            for part in parts[:-1]:
                if not isinstance(node.get(part), dict):
                    raise D2BCError(f"override {item!r}: {part!r} is not a configuration section")
                node = node[part]
            if parts[-1] not in node:
                raise D2BCError(
                    f"override {item!r}: unknown field {parts[-1]!r}; known: {sorted(node)}"
                )
            node[parts[-1]] = _parse_value(raw)
        return RunConfig.from_dict(tree, "override")


def overrides_from_file(path: str | Path) -> list[str]:
    """A configuration file (JSON, or TOML on Python 3.11+) of nested sections, e.g.
    {"train": {"epochs": 50, "alpha": {"name": "cosine"}}}, as "section.field=value"
    overrides: what `--config FILE` adds before any `--set` (which wins)."""
    path = Path(path)
    if not path.is_file():
        raise D2BCError(f"--config {path}: no such file")
    text = path.read_text()
    try:
        if path.suffix == ".toml":
            import tomllib

            tree = tomllib.loads(text)
        else:
            tree = json.loads(text)
    except ImportError as exc:
        raise D2BCError(f"{path}: TOML needs Python 3.11 or later; write it as JSON") from exc
    except ValueError as exc:  # json.JSONDecodeError and tomllib.TOMLDecodeError
        raise D2BCError(f"{path}: not valid {'TOML' if path.suffix == '.toml' else 'JSON'} "
                        f"({exc})") from exc  # fmt: skip
    if not isinstance(tree, dict):
        raise D2BCError(f"{path}: expected sections (policy, data, train) at the top level")
    out: list[str] = []

    def walk(node: dict, prefix: str) -> None:
        for key, value in node.items():
            name = f"{prefix}{key}"
            if isinstance(value, dict) and value:
                walk(value, f"{name}.")
            else:
                out.append(f"{name}={json.dumps(value)}")

    walk(tree, "")
    if any("." not in o.partition("=")[0] for o in out):
        bad = next(o.partition("=")[0] for o in out if "." not in o.partition("=")[0])
        raise D2BCError(f"{path}: {bad!r} is not inside a section (policy, data, train)")
    return out


def _parse_value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw
