"""Run configuration (policy + data + training), validation, command-line overrides and presets.

A run is fully described by one `RunConfig`; it is saved resolved into the run folder, so a run
can be inspected, resumed and repeated from that file alone.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from d2bc.data.frames import STACK_STARTS
from d2bc.errors import D2BCError
from d2bc.files import read_json
from d2bc.hardware import PRECISIONS
from d2bc.policies.alpha import AlphaSchedule
from d2bc.policies.config import DiffusionConfig, PolicyConfig, from_dict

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

    def validate(self) -> None:
        _check(self.frame_stack >= 1, "data.frame_stack", self.frame_stack, ">= 1")
        _check(
            self.stack_start in STACK_STARTS, "data.stack_start", self.stack_start,
            f"one of {STACK_STARTS}",
        )  # fmt: skip
        _check(0 < self.fraction <= 1, "data.fraction", self.fraction, "0 < fraction <= 1")
        _check(0 <= self.val_fraction < 1, "data.val_fraction", self.val_fraction, "in [0, 1)")
        _check(
            self.normalize in NORMALIZE_MODES,
            "data.normalize",
            self.normalize,
            f"one of {NORMALIZE_MODES}",
        )


@dataclass
class TrainConfig:
    """Optimisation, schedules, checkpointing and speed options (paper Table S3 defaults)."""

    epochs: int = 300
    batch_size: int = 32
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
    tensorboard: bool = False
    # Exponential moving average of the weights (`d2bc.train.ema`): 0 is off (the paper's
    # runs); e.g. 0.999. Checkpoints then hold both weight sets and evaluation uses the EMA's.
    ema_decay: float = field(default=0.0, metadata={"absent": 0.0})  # runs saved before: off

    def validate(self) -> None:
        _check(self.epochs >= 1, "train.epochs", self.epochs, "an integer >= 1")
        _check(self.batch_size >= 1, "train.batch_size", self.batch_size, "an integer >= 1")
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


def _parse_value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def _check(ok: bool, name: str, value: object, expected: str) -> None:
    if not ok:
        raise D2BCError(f"{name} = {value!r} is invalid: expected {expected}")


# --------------------------------------------------------------------------- presets
def _carla(
    resolution: int, epochs: int, every: int, alpha: AlphaSchedule, route: bool
) -> RunConfig:
    del route  # the route channel lives in the observation images, not the architecture
    return RunConfig(
        policy=PolicyConfig(
            obs_shape=(4, resolution, resolution),
            # At reduced resolution keep a 6 x 6 feature map (the paper's 192 -> 6).
            encoder_pool=max(1, resolution // 24),
            # The authors' CARLA sampler: DDPM plus 16 Diffusion-X steps (SPEC; M = 0 is
            # `--set policy.diffusion.extra_steps=0`).
            diffusion=DiffusionConfig(num_steps=20, extra_steps=16),
        ),
        data=DataConfig(frame_stack=4, grayscale=True),
        train=TrainConfig(
            epochs=epochs,
            batch_size=32,
            lr=1e-4,
            alpha=alpha,
            checkpoint_every=every,
            eval_every=every,
        ),
    )


QUICK_FREE_EPOCHS = 8


def _carla_quick(epochs: int, every: int, alpha: AlphaSchedule) -> RunConfig:
    """CPU-sized driving, documented deviations: 64x64 BEV (same 38.4 m view), half-width
    encoder and 4 attention heads, lr 3e-4 (fewer epochs), bf16 where the CPU has it.
    """
    config = _carla(64, epochs, every, alpha, route=False)
    config.policy.encoder_channels = (32, 64)
    config.policy.num_heads = 4
    config.train.lr = 3e-4
    config.train.precision = "auto"
    return config


def _claw(epochs: int, precision: str) -> RunConfig:
    return RunConfig(
        policy=PolicyConfig(
            obs_shape=(3, 32, 32),
            action_low=(0.0, 0.0),
            action_high=(1.0, 1.0),
            action_names=("x", "y"),
            # An 8x8 average pool would erase where the objects are on the 8x8 map; keep 4x4.
            encoder_pool=2,
            mse_hidden=(512, 512),
            aux_hidden=(512, 512),
            diffusion=DiffusionConfig(num_steps=50),
        ),
        data=DataConfig(frame_stack=1, grayscale=False),
        train=TrainConfig(
            epochs=epochs,
            batch_size=32,
            lr=1e-4,
            lr_schedule="cosine",
            alpha=AlphaSchedule("exponential"),
            checkpoint_every=max(1, epochs // 5),
            precision=precision,
        ),
    )


def _claw_quick() -> RunConfig:
    """CPU-sized Claw (about 17 minutes for all 8 runs on 2 cores), documented deviations:
    half-width encoder and 4 attention heads (cheaper steps), batch 128 at lr 1e-3 (fewer,
    larger steps), 4 noise draws per image (ours: more denoiser signal per encoder pass) and
    16 Diffusion-X steps at sampling (the authors' CARLA sampler).
    """
    config = _claw(12, "auto")
    config.policy.encoder_channels = (32, 64)
    config.policy.num_heads = 4
    config.policy.diffusion.noise_draws = 4
    config.policy.diffusion.extra_steps = 16
    config.train.batch_size = 128
    config.train.lr = 1e-3
    return config


def _carracing(epochs: int, precision: str) -> RunConfig:
    return RunConfig(
        policy=PolicyConfig(
            obs_shape=(4, 96, 96),
            action_dim=3,
            action_low=(-1.0, 0.0, 0.0),
            action_high=(1.0, 1.0, 1.0),
            action_names=("steer", "gas", "brake"),
            mse_hidden=(512, 512),
            aux_hidden=(512, 512),
            diffusion=DiffusionConfig(num_steps=50),
        ),
        data=DataConfig(frame_stack=4, grayscale=True, stack_start="first"),
        train=TrainConfig(
            epochs=epochs,
            batch_size=64,
            lr=1e-4,
            alpha=AlphaSchedule("exponential"),
            checkpoint_every=max(1, epochs // 4),
            precision=precision,
        ),
    )


def _carracing_quick() -> RunConfig:
    """CPU-sized CarRacing, documented deviations: 10 epochs, half-width encoder and 4 attention
    heads, lr 3e-4, bf16 where the CPU has it."""
    config = _carracing(10, "auto")
    config.policy.encoder_channels = (32, 64)
    config.policy.num_heads = 4
    config.train.lr = 3e-4
    return config


PRESETS: dict[str, Callable[[], RunConfig]] = {
    "carla-route/paper": lambda: _carla(192, 300, 50, AlphaSchedule("fixed", 0.3), route=True),
    "carla-route/quick": lambda: _carla_quick(30, 10, AlphaSchedule("fixed", 0.3)),
    "carla-free/paper": lambda: _carla(192, 700, 10, AlphaSchedule("exponential"), route=False),
    "carla-free/quick": lambda: _carla_quick(QUICK_FREE_EPOCHS, 2, AlphaSchedule("exponential")),
    "carla-route/medium": lambda: _carla_quick(80, 20, AlphaSchedule("fixed", 0.3)),
    "carla-free/medium": lambda: _carla_quick(20, 4, AlphaSchedule("exponential")),
    "claw/paper": lambda: _claw(150, "fp32"),
    "claw/quick": _claw_quick,
    "carracing/paper": lambda: _carracing(80, "fp32"),
    "carracing/quick": _carracing_quick,
}


def preset(name: str) -> RunConfig:
    """A fresh copy of a named preset (EXPERIMENT/paper or EXPERIMENT/quick)."""
    if name not in PRESETS:
        raise D2BCError(f"preset {name!r} is unknown: expected one of {sorted(PRESETS)}")
    return PRESETS[name]()
