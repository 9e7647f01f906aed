"""The training loop, read top to bottom: data -> policy -> epochs -> checkpoints.

Run folder:
    config.json            resolved configuration, versions, hardware, data summary
    metrics.jsonl          one JSON line per epoch (loss terms, alpha, lr, throughput, eval)
    trainer_state.pt       latest resumable state (model incl. training-only parts, optimiser)
    checkpoints/epoch_NNNN saved inference policies (config.json + model.safetensors), all kept
    policy/                the final inference policy

Every epoch reseeds torch from (seed, epoch), so a run resumed at an epoch boundary continues
exactly as an uninterrupted one would.
"""

from __future__ import annotations

import copy
import json
import math
import os
import platform
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm.auto import tqdm

import d2bc
from d2bc.config import RunConfig
from d2bc.data.dataset import StackedFrameDataset, action_range, choose_episodes, split_episodes
from d2bc.data.store import EpisodeStore
from d2bc.errors import D2BCError
from d2bc.policies import ActionNormalizer, Policy, build_policy, save_policy
from d2bc.policies.base import evaluation_mode
from d2bc.policies.io import atomic_write_bytes, atomic_write_json
from d2bc.train import hardware

EvaluateHook = Callable[[Policy, int, Path], dict[str, Any]]
STATE_FILE = "trainer_state.pt"


def checkpoint_dir(run_dir: Path, epoch: int) -> Path:
    return run_dir / "checkpoints" / f"epoch_{epoch:04d}"


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """(epoch, folder) of every saved inference checkpoint, in epoch order."""
    root = Path(run_dir) / "checkpoints"
    found = []
    for path in root.glob("epoch_*"):
        if (path / "model.safetensors").is_file() and path.name[6:].isdigit():
            found.append((int(path.name[6:]), path))
    return sorted(found)


def resolve_config(config: RunConfig, store: EpisodeStore) -> RunConfig:
    """Fill the action spec from the store and check the observation shape against it."""
    spec = store.spec
    channels = 1 if len(spec.obs_shape) == 2 or config.data.grayscale else spec.obs_shape[2]
    expected = (config.data.frame_stack * channels, spec.obs_shape[0], spec.obs_shape[1])
    if tuple(config.policy.obs_shape) != expected:
        raise D2BCError(
            f"policy.obs_shape = {tuple(config.policy.obs_shape)} does not match the store "
            f"{store.path}: frames {tuple(spec.obs_shape)} with data.frame_stack="
            f"{config.data.frame_stack} and data.grayscale={config.data.grayscale} give {expected}"
        )
    config.policy.action_dim = spec.action_dim
    config.policy.action_names = tuple(spec.action_names)
    config.policy.action_low = tuple(float(v) for v in spec.action_low)
    config.policy.action_high = tuple(float(v) for v in spec.action_high)
    return config.validate()


class Trainer:
    """Trains one policy on one store into `run_dir`; `fit(resume=True)` continues a run."""

    def __init__(
        self,
        config: RunConfig,
        run_dir: str | Path,
        evaluate: EvaluateHook | None = None,
        progress: bool = True,
    ) -> None:
        config = copy.deepcopy(config).validate()
        if not config.data.store:
            raise D2BCError("data.store is empty: pass the episode store to train on")
        self.run_dir = Path(run_dir)
        self.store = EpisodeStore.open(config.data.store)
        self.config = resolve_config(config, self.store)
        self.evaluate = evaluate
        self.progress = progress
        cfg = self.config

        episodes = choose_episodes(self.store.num_episodes, cfg.data.fraction, cfg.train.seed)
        train_eps, val_eps = split_episodes(episodes, cfg.data.val_fraction, cfg.train.seed)
        self.train_set = StackedFrameDataset(
            self.store, cfg.data.frame_stack, cfg.data.grayscale, train_eps,
            stack_start=cfg.data.stack_start,
        )  # fmt: skip
        self.val_set = (
            StackedFrameDataset(
                self.store,
                cfg.data.frame_stack,
                cfg.data.grayscale,
                val_eps,
                frames=self.train_set.frames,
                stack_start=cfg.data.stack_start,
            )
            if len(val_eps)
            else None
        )
        if cfg.data.normalize == "data":
            low, high = action_range(self.train_set.actions[self.train_set.steps])
        else:
            low, high = list(cfg.policy.action_low), list(cfg.policy.action_high)

        self.device = hardware.resolve_device(cfg.train.device)
        self.autocast_dtype = hardware.resolve_precision(cfg.train.precision, self.device)
        torch.manual_seed(cfg.train.seed)
        self.policy = build_policy(cfg.policy, ActionNormalizer(low, high)).to(self.device)
        if cfg.train.channels_last:
            self.policy.use_channels_last()
        self.optimizer = torch.optim.Adam(
            self.policy.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay
        )
        self.scheduler = (
            torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=cfg.train.epochs)
            if cfg.train.lr_schedule == "cosine"
            else None
        )
        self.loss_fn = torch.compile(self.policy.loss) if cfg.train.compile else self.policy.loss
        self.epoch = 0
        self._tensorboard = None

    # ------------------------------------------------------------------ state
    def _state(self) -> dict[str, Any]:
        return {
            "epoch": self.epoch,
            "model": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict() if self.scheduler else None,
        }

    def _save_state(self) -> None:
        tmp = self.run_dir / f".{STATE_FILE}.tmp{os.getpid()}"
        torch.save(self._state(), tmp)
        os.replace(tmp, self.run_dir / STATE_FILE)

    def _load_state(self) -> None:
        path = self.run_dir / STATE_FILE
        if not path.is_file():
            raise D2BCError(f"{path}: nothing to resume from (no trainer state in this run)")
        try:
            state = torch.load(path, map_location=self.device, weights_only=True)
        except Exception as exc:
            raise D2BCError(f"{path}: unreadable trainer state ({exc})") from exc
        self.policy.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        if self.scheduler and state["scheduler"]:
            self.scheduler.load_state_dict(state["scheduler"])
        self.epoch = int(state["epoch"])

    def _write_manifest(self) -> None:
        atomic_write_json(
            self.run_dir / "config.json",
            {
                "run": self.config.to_dict(),
                "versions": {
                    "d2bc": d2bc.__version__,
                    "torch": torch.__version__,
                    "numpy": np.__version__,
                    "python": platform.python_version(),
                },
                "hardware": {
                    "device": str(self.device),
                    "name": hardware.describe(self.device),
                    "autocast": str(self.autocast_dtype) if self.autocast_dtype else "fp32",
                },
                "data": {
                    "store": str(self.store.path),
                    "env_id": self.store.spec.env_id,
                    "train_episodes": len(self.train_set.episodes),
                    "train_steps": len(self.train_set),
                    "val_episodes": len(self.val_set.episodes) if self.val_set else 0,
                    "normalizer": self.policy.normalizer.to_dict(),
                },
            },
        )

    def _trim_metrics(self) -> None:
        """After a resume, drop metric lines of epochs that the restored state did not keep."""
        path = self.run_dir / "metrics.jsonl"
        if not path.is_file():
            return
        kept = [
            line
            for line in path.read_text().splitlines()
            if line.strip() and json.loads(line).get("epoch", 0) <= self.epoch
        ]
        atomic_write_bytes(path, ("\n".join(kept) + "\n" if kept else "").encode())

    def _log(self, row: dict[str, Any]) -> None:
        with open(self.run_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(row) + "\n")
        if self._tensorboard is not None:
            for key, value in row.items():
                if isinstance(value, int | float) and key != "epoch":
                    self._tensorboard.add_scalar(key, value, row["epoch"])

    # ------------------------------------------------------------------ loop
    def fit(self, resume: bool = False) -> Path:
        """Train to `train.epochs`; returns the final policy folder."""
        cfg = self.config.train
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if resume:
            self._load_state()
            self._trim_metrics()
        elif (self.run_dir / STATE_FILE).exists():
            raise D2BCError(
                f"{self.run_dir}: already holds a training run; resume it or choose a new folder"
            )
        self._write_manifest()
        if cfg.tensorboard:
            self._tensorboard = _tensorboard_writer(self.run_dir)

        for epoch in range(self.epoch + 1, cfg.epochs + 1):
            row = self._train_epoch(epoch)
            self.epoch = epoch
            if self.val_set is not None:
                row["val_loss"] = self._validation_loss(epoch)
            if epoch % cfg.checkpoint_every == 0 or epoch == cfg.epochs:
                ckpt = save_policy(
                    self.policy,
                    checkpoint_dir(self.run_dir, epoch),
                    {"epoch": epoch, **row},
                    self._observation_spec(),
                )
                if self.evaluate and cfg.eval_every and epoch % cfg.eval_every == 0:
                    row.update(self.evaluate(self.policy, epoch, ckpt))
            if epoch % cfg.state_every == 0 or epoch == cfg.epochs:
                self._save_state()
            self._log(row)
        if self._tensorboard is not None:
            self._tensorboard.close()
        return save_policy(
            self.policy, self.run_dir / "policy", {"epoch": self.epoch}, self._observation_spec()
        )

    def _observation_spec(self) -> dict[str, Any]:
        data = self.config.data
        return {
            "frame_stack": data.frame_stack,
            "grayscale": data.grayscale,
            "stack_start": data.stack_start,
            "env_id": self.store.spec.env_id,
        }

    def _alpha(self, epoch: int) -> float:
        """Diffusion-2BC's loss weight for 1-based `epoch` (alpha_e with e = epoch - 1)."""
        cfg = self.config.train
        return cfg.alpha(epoch - 1, cfg.epochs) if self.policy.kind == "diffusion_2bc" else 0.0

    def _train_epoch(self, epoch: int) -> dict[str, Any]:
        cfg = self.config.train
        alpha = self._alpha(epoch)
        seed = cfg.seed * 1_000_003 + epoch
        torch.manual_seed(seed)
        order = torch.Generator().manual_seed(seed)
        self.policy.train()
        sums: dict[str, float] = {}
        count, start = 0, time.perf_counter()
        bar = tqdm(
            total=len(self.train_set),
            desc=f"{self.policy.kind} epoch {epoch}/{cfg.epochs}",
            disable=not self.progress,
            leave=False,
            unit="sample",
            unit_scale=True,
        )
        shown_alpha = {"alpha": f"{alpha:.3f}"} if self.policy.kind == "diffusion_2bc" else {}
        for step, batch in enumerate(self.train_set.batches(cfg.batch_size, order)):
            with self._autocast():
                terms = self.loss_fn(batch, alpha)
            loss = terms["loss"]
            if not torch.isfinite(loss):
                raise D2BCError(
                    f"non-finite loss {loss.item()} at epoch {epoch}, batch {step} "
                    f"({', '.join(f'{k}={v.item():.4g}' for k, v in terms.items())}); the last good "
                    f"state is {self.run_dir / STATE_FILE} (epoch {self.epoch}). "
                    "Lower train.lr or set train.grad_clip."
                )
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip)
            self.optimizer.step()
            n = batch["action"].shape[0]
            count += n
            for key, value in terms.items():
                sums[key] = sums.get(key, 0.0) + value.item() * n
            bar.update(n)
            bar.set_postfix({k: f"{v / count:.4f}" for k, v in sums.items()} | shown_alpha)
        bar.close()
        lr = self.optimizer.param_groups[0]["lr"]
        if self.scheduler:
            self.scheduler.step()
        elapsed = time.perf_counter() - start
        return {
            "epoch": epoch,
            **{k: v / max(count, 1) for k, v in sums.items()},
            "alpha": alpha,
            "lr": lr,
            "samples_per_s": count / elapsed if elapsed > 0 else math.inf,
            "epoch_seconds": elapsed,
        }

    @torch.no_grad()
    def _validation_loss(self, epoch: int) -> float:
        """Loss on held-out episodes, eval mode, fixed noise per epoch (comparable across epochs)."""
        assert self.val_set is not None
        cfg = self.config.train
        alpha = self._alpha(epoch)
        devices = [self.device] if self.device.type == "cuda" else []
        total, count = 0.0, 0
        with torch.random.fork_rng(devices=devices), evaluation_mode(self.policy):
            torch.manual_seed(cfg.seed)
            for batch in self.val_set.batches(cfg.batch_size, shuffle=False):
                with self._autocast():
                    total += self.policy.loss(batch, alpha)["loss"].item() * len(batch["action"])
                count += len(batch["action"])
        return total / max(count, 1)

    def _autocast(self):
        if self.autocast_dtype is None:
            return nullcontext()
        return torch.autocast(self.device.type, dtype=self.autocast_dtype)


def _tensorboard_writer(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError as exc:
        raise D2BCError(
            "train.tensorboard = true needs the tensorboard package: pip install tensorboard"
        ) from exc
    return SummaryWriter(str(run_dir / "tensorboard"))


def train(
    config: RunConfig,
    run_dir: str | Path,
    resume: bool = False,
    evaluate: EvaluateHook | None = None,
    progress: bool = True,
) -> Path:
    """Train (or resume) one run; returns the final policy folder."""
    return Trainer(config, run_dir, evaluate, progress).fit(resume=resume)
