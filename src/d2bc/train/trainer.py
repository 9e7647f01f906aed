"""The training loop, read top to bottom: data -> policy -> epochs -> checkpoints.

The run folder's layout is `d2bc.runs.RunDir`. Under torchrun (or `d2bc train --nproc N`) the
same loop runs on every process with DistributedDataParallel (`d2bc.train.distributed`); rank 0
alone writes the run folder.

Every epoch reseeds torch from (seed, epoch), so a run resumed at an epoch boundary continues
exactly as an uninterrupted one would.
"""

from __future__ import annotations

import contextlib
import copy
import math
import platform
import sys
import time
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import numpy as np
import torch

import d2bc
from d2bc import hardware
from d2bc.config import RunConfig
from d2bc.data.augment import random_shift
from d2bc.data.dataset import StackedFrameDataset, action_range, choose_episodes, split_episodes
from d2bc.data.store import EpisodeStore
from d2bc.errors import D2BCError
from d2bc.files import (
    append_jsonl,
    atomic_path,
    atomic_write_json,
    one_writer,
    read_json,
    remove_leftovers,
    rewrite_jsonl,
)
from d2bc.policies import ActionNormalizer, Policy, build_policy, save_policy
from d2bc.policies.base import evaluation_mode
from d2bc.policies.io import load_state_checked
from d2bc.policies.observation import ObservationSpec
from d2bc.policies.registry import policy_class
from d2bc.progress import tqdm
from d2bc.runs import RunDir, check_new_folder, resume_changes
from d2bc.train import distributed
from d2bc.train.ema import WeightAverage
from d2bc.train.loggers import Loggers, check_loggers, epoch_line

EvaluateHook = Callable[[Policy, int, Path], dict[str, Any]]
GPU_SYNC_EVERY = 50  # steps between host-device synchronisations on a GPU
# A last batch of one sample is dropped: BatchNorm's training statistics need two (an epoch of
# whole batches and one sample otherwise stops Diffusion-2BC's regression head at its last step).
SMALLEST_TRAIN_BATCH = 2


def resolve_config(config: RunConfig, store: EpisodeStore) -> RunConfig:
    """Fill what the store decides: the policy's input shape (its frames, stacked as the data
    section says) and its action space."""
    spec = store.spec
    colours = 1 if len(spec.obs_shape) == 2 else spec.obs_shape[2]
    expected = config.data.input_shape(spec.obs_shape[0], spec.obs_shape[1], colours)
    config.policy.obs_shape = expected
    if config.policy.encoder_pool == 0:  # sized from the frames: a 6 x 6 map, as the paper's
        config.policy.encoder_pool = max(1, min(spec.obs_shape[:2]) // 24)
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
        resume: bool = False,
    ) -> None:
        config = copy.deepcopy(config).validate()
        if not config.data.store:
            raise D2BCError("data.store is empty: pass the episode store to train on")
        self.run = RunDir(run_dir)
        self.run_dir = self.run.path
        self.store = EpisodeStore.open(config.data.store)
        self.config = resolve_config(config, self.store)
        self.evaluate = evaluate
        self.world = distributed.World.from_env()
        self.progress = progress and self.world.main
        self.resume = resume
        self.policy_class = policy_class(self.config.policy.kind)
        # Decided before any data is loaded: what this run may do with its folder.
        self._changes = (
            resume_changes(self.run, self.config, self.store) if resume
            else check_new_folder(self.run, self.config)
        )  # fmt: skip
        if resume:  # RUN_KEPT fields stay as the run started, for all of its checkpoints
            self.config.policy.inference_precision = self.run.config().policy.inference_precision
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

        self.device = distributed.start(self.world, hardware.resolve_device(cfg.train.device))
        self.autocast_dtype = hardware.resolve_precision(cfg.train.precision, self.device)
        torch.manual_seed(cfg.train.seed)
        self.policy = build_policy(cfg.policy, ActionNormalizer(low, high)).to(self.device)
        if cfg.train.channels_last:
            self.policy.use_channels_last()
        if self.world.distributed:
            distributed.synchronise_batchnorm(self.policy, self.device)
        self.optimizer = torch.optim.Adam(
            self.policy.parameters(), lr=cfg.train.lr, weight_decay=cfg.train.weight_decay
        )
        self.scheduler = (
            torch.optim.lr_scheduler.CosineAnnealingLR(self.optimizer, T_max=cfg.train.epochs)
            if cfg.train.lr_schedule == "cosine"
            else None
        )
        # The training step calls the loss through a module (under DDP when distributed).
        loss_module = distributed.wrap(self.policy, self.world, self.device)
        self.loss_fn = torch.compile(loss_module) if cfg.train.compile else loss_module
        self.ema = WeightAverage(self.policy, cfg.train.ema_decay) if cfg.train.ema_decay else None
        self.epoch = 0
        self._loggers: Loggers | None = None
        distributed.barrier(self.world)  # every rank has checked the folder before rank 0 writes

    # ------------------------------------------------------------------ state
    def _state(self) -> dict[str, Any]:
        return {
            "epoch": self.epoch,
            "model": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict() if self.scheduler else None,
            "ema": self.ema.state_dict() if self.ema else None,
        }

    def _how_to_go_on(self) -> str:
        """What continues this run after a failed write: --resume once a trainer state is
        saved; before the first one (the first epoch) only the original command."""
        if self.run.state_file.is_file():
            return f"free space, then continue with `d2bc train --resume --out {self.run_dir}`"
        return ("free space, then run the same command again (no trainer state was saved yet, "
                "so --resume has nothing to continue)")  # fmt: skip

    @contextlib.contextmanager
    def _saving(self):
        """A checkpoint or policy write that fails says how this run goes on."""
        try:
            yield
        except D2BCError as exc:
            raise D2BCError(f"{str(exc).split('; nothing of it was kept')[0]}; nothing of it "
                            f"was kept: {self._how_to_go_on()}") from exc  # fmt: skip

    def _save_state(self) -> None:
        had = self.run.state_file.is_file()
        try:
            with atomic_path(self.run.state_file) as tmp:
                torch.save(self._state(), tmp)
        except (OSError, RuntimeError) as exc:  # torch reports a failed write as RuntimeError
            kept = "the previous state is intact" if had else "no state was written"
            raise D2BCError(
                f"{self.run.state_file}: could not be written ({exc}); {kept}: "
                f"{self._how_to_go_on()}"
            ) from exc

    def _load_state(self) -> None:
        path = self.run.state_file
        if not path.is_file():
            raise D2BCError(f"{path}: nothing to resume from (no trainer state in this run)")
        state = read_trainer_state(path, self.device)
        load_state_checked(self.policy, state["model"], path)
        try:
            self.optimizer.load_state_dict(state["optimizer"])
            if self.scheduler and state["scheduler"]:
                self.scheduler.load_state_dict(state["scheduler"])
        except (ValueError, KeyError, RuntimeError) as exc:
            raise D2BCError(
                f"{path}: the optimiser state does not fit this run ({_first_line(exc)})"
            ) from exc
        if self.ema is not None:
            if not state.get("ema"):
                raise D2BCError(f"{path}: train.ema_decay is set but the state holds no EMA")
            self.ema.load_state_dict(state["ema"])
        self.epoch = int(state["epoch"])

    def _write_manifest(self, resumes: list[dict[str, Any]]) -> None:
        atomic_write_json(
            self.run.config_file,
            {
                "run": self.config.to_dict(),
                "resumes": resumes,
                "versions": {
                    "d2bc": d2bc.__version__,
                    "torch": torch.__version__,
                    "numpy": np.__version__,
                    "python": platform.python_version(),
                },
                "hardware": {
                    "device": str(self.device),
                    "processes": self.world.size,
                    "name": hardware.describe(self.device),
                    "autocast": str(self.autocast_dtype) if self.autocast_dtype else "fp32",
                },
                "data": {
                    "store": str(self.store.path),
                    "fingerprint": self.store.fingerprint(),
                    "env_id": self.store.spec.env_id,
                    "train_episodes": len(self.train_set.episodes),
                    "train_steps": len(self.train_set),
                    "val_episodes": len(self.val_set.episodes) if self.val_set else 0,
                    "normalizer": self.policy.normalizer.to_dict(),
                },
            },
        )

    def _trim_metrics(self) -> None:
        """After a resume, drop metric lines of epochs that the restored state did not keep
        (and a line torn by a kill)."""
        kept = [r for r in self.run.metrics() if int(r.get("epoch", 0)) <= self.epoch]
        rewrite_jsonl(self.run.metrics_file, kept)

    def _log(self, row: dict[str, Any]) -> None:
        append_jsonl(self.run.metrics_file, [row])
        if self._loggers is not None:
            self._loggers.log(row)
        line = epoch_line(row, self.config.train.epochs, alpha=self.policy.uses_alpha)
        print(line, flush=True)  # with or without bars

    # ------------------------------------------------------------------ loop
    def fit(self) -> Path:
        """Train to `train.epochs` (continuing the run if resuming); returns the final policy."""
        cfg = self.config.train
        resumes: list[dict[str, Any]] = []
        main = self.world.main
        if self.resume:
            self._load_state()
            if self.epoch > cfg.epochs:
                raise D2BCError(
                    f"{self.run_dir}: --resume cannot set train.epochs = {cfg.epochs}: the run "
                    f"has trained {self.epoch} epochs; a shorter run is a new run"
                )
            if main:
                remove_leftovers(self.run_dir, recursive=True)  # checkpoints too
                self._trim_metrics()
            resumes = read_json(self.run.config_file).get("resumes", [])
            changes = self._changes
            if changes and main:
                print(
                    f"{self.run_dir}: resuming at epoch {self.epoch} with "
                    + ", ".join(f"{k} {a!r} -> {b!r}" for k, (a, b) in changes.items()),
                    flush=True,
                )
            resumes.append(
                {"epoch": self.epoch, "changes": {k: list(v) for k, v in changes.items()}}
            )
        elif self.run.metrics_file.exists() and main:
            rewrite_jsonl(self.run.metrics_file, [])  # a restart: see runs.check_new_folder
        if main:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self._write_manifest(resumes)
        if main:
            self._loggers = Loggers(cfg, self.run_dir, self.config.to_dict())

        for epoch in range(self.epoch + 1, cfg.epochs + 1):
            row = self._train_epoch(epoch)
            self.epoch = epoch
            if not main:
                continue  # rank 0 validates, saves and logs
            if self.val_set is not None:
                row["val_loss"] = self._validation_loss(epoch)
            if epoch % cfg.checkpoint_every == 0 or epoch == cfg.epochs:
                with self._saving():
                    ckpt = save_policy(
                        self.policy,
                        self.run.checkpoint(epoch),
                        {"epoch": epoch, **row},
                        self._observation_spec(),
                        self.ema.shadow if self.ema else None,
                    )
                if self.evaluate and cfg.eval_every and epoch % cfg.eval_every == 0:
                    row.update(self.evaluate(self.policy, epoch, ckpt))
            # The metrics line first: a kill before the state is saved makes resume redo this
            # epoch (and drop its line); the other order would lose the line for good.
            self._log(row)
            if epoch % cfg.state_every == 0 or epoch == cfg.epochs:
                self._save_state()
        if self._loggers is not None:
            self._loggers.close()
        if main:
            with self._saving():
                save_policy(
                    self.policy,
                    self.run.policy_dir,
                    {"epoch": self.epoch},
                    self._observation_spec(),
                    self.ema.shadow if self.ema else None,
                )
        distributed.barrier(self.world)
        return self.run.policy_dir

    def _observation_spec(self) -> ObservationSpec:
        data = self.config.data
        return ObservationSpec(
            frame_stack=data.frame_stack,
            grayscale=data.grayscale,
            stack_start=data.stack_start,
            env_id=self.store.spec.env_id,
            shape_chw=tuple(self.config.policy.obs_shape),
        )

    def _alpha(self, epoch: int, step: int = 0) -> float:
        """The loss weight of an alpha-using policy (Diffusion-2BC) for 1-based `epoch`
        (alpha_e with e = epoch - 1; with `train.alpha.update = "step"`, e = epoch - 1 +
        step / steps per epoch); 0 for the others."""
        cfg = self.config.train
        if not self.policy.uses_alpha:
            return 0.0
        within = step / self._steps_per_epoch() if cfg.alpha.update == "step" else 0.0
        return cfg.alpha(epoch - 1 + within, cfg.epochs)

    def _steps_per_epoch(self) -> int:
        batch, ranks = self.config.train.batch_size, self.world.size
        return self.train_set.num_batches(batch, ranks, smallest=SMALLEST_TRAIN_BATCH)

    def _epoch_alpha(self, epoch: int) -> float:
        """alpha over `epoch`: its one value, or the mean of its steps' values."""
        if self.config.train.alpha.update != "step":
            return self._alpha(epoch)
        steps = self._steps_per_epoch()
        return sum(self._alpha(epoch, s) for s in range(steps)) / steps

    def _train_epoch(self, epoch: int) -> dict[str, Any]:
        cfg = self.config.train
        alpha = self._epoch_alpha(epoch)
        seed = cfg.seed * 1_000_003 + epoch
        world = self.world
        torch.manual_seed(seed + world.rank * 7_919)  # each rank its own noise; rank 0 = 1 process
        order = torch.Generator().manual_seed(seed)  # the same data order on every rank
        self.policy.train()
        # Loss sums stay on the device (float64: the same numbers as Python floats); reading
        # them, the finiteness check and the progress bar synchronise with the device only
        # every `sync_every` steps (every step on CPU, where a sync costs nothing).
        sums: dict[str, torch.Tensor] = {}
        nonfinite = torch.zeros((), dtype=torch.bool, device=self.device)
        sync_every = 1 if self.device.type == "cpu" else GPU_SYNC_EVERY
        count, start = 0, time.perf_counter()
        bar = tqdm(
            total=len(self.train_set),
            desc=f"{self.policy.kind} epoch {epoch}/{cfg.epochs}",
            disable=not self.progress,
            leave=not sys.stderr.isatty(),  # in a log file the bar's last state keeps its line
            unit="sample",
            unit_scale=True,
        )
        shown_alpha = {"alpha": f"{alpha:.3f}"} if self.policy.uses_alpha else {}
        batches = self.train_set.batches(
            cfg.batch_size, order, part=(world.rank, world.size), smallest=SMALLEST_TRAIN_BATCH
        )
        if self.device.type == "cuda":
            batches = _to_device(batches, self.device)
        last = self._steps_per_epoch() - 1
        shift = self.config.data.random_shift
        shifts = torch.Generator().manual_seed(seed + 104_729 + world.rank)  # augmentation only
        for step, batch in enumerate(batches):
            if shift:
                batch = {**batch, "obs": random_shift(batch["obs"], shift, shifts)}
            with self._autocast():
                terms = self.loss_fn(batch, self._alpha(epoch, step))
            loss = terms["loss"]
            nonfinite |= ~torch.isfinite(loss.detach())
            if step % sync_every == 0 or step == last:
                if world.distributed:  # one rank's bad loss stops every rank
                    nonfinite = distributed.all_reduce_sum(nonfinite.float(), world) > 0
                if bool(nonfinite):
                    self._non_finite(epoch, step, terms)
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                torch.nn.utils.clip_grad_norm_(self.policy.parameters(), cfg.grad_clip)
            self.optimizer.step()
            if self.ema is not None:
                self.ema.update(self.policy)
            n = batch["action"].shape[0]
            count += n
            for key, value in terms.items():
                sums[key] = sums.get(key, 0.0) + value.detach().double() * n
            bar.update(n * world.size)
            if step % sync_every == 0:
                bar.set_postfix(
                    {k: f"{v.item() / count:.4f}" for k, v in sums.items()} | shown_alpha,
                    refresh=False,
                )
        bar.close()
        if world.distributed:  # the epoch's means over every rank's samples
            keys = sorted(sums)
            total = torch.stack([*(sums[k] for k in keys), torch.tensor(float(count),
                                 dtype=torch.float64, device=self.device)])  # fmt: skip
            total = distributed.all_reduce_sum(total, world)
            sums, count = dict(zip(keys, total[:-1], strict=True)), int(total[-1].item())
        lr = self.optimizer.param_groups[0]["lr"]
        if self.scheduler:
            self.scheduler.step()
        elapsed = time.perf_counter() - start
        return {
            "epoch": epoch,
            **{k: v.item() / max(count, 1) for k, v in sums.items()},
            "alpha": alpha,
            "lr": lr,
            "samples_per_s": count / elapsed if elapsed > 0 else math.inf,
            "epoch_seconds": elapsed,
            # What train.precision resolved to here (`auto` follows the CPU).
            "train_precision": "fp32" if self.autocast_dtype is None else "bf16",
        }

    def _non_finite(self, epoch: int, step: int, terms: dict[str, torch.Tensor]) -> None:
        state = self.run.state_file
        cfg = self.config.train
        raise D2BCError(
            f"non-finite loss at epoch {epoch}, batch {step} or before "
            f"({', '.join(f'{k}={v.item():.4g}' for k, v in terms.items())}): the learning "
            f"rate may be too high (lower train.lr = {cfg.lr:g} or set train.grad_clip) or "
            f"the data {self.store.path} may hold bad values (`d2bc info --check` reads "
            "it all); "
            + (
                f"the last good state is {state} (epoch {self.epoch})"
                if state.is_file()
                else "no trainer state was saved yet"
            )
        )

    @torch.no_grad()
    def _validation_loss(self, epoch: int) -> float:
        """Loss on held-out episodes, eval mode, fixed noise per epoch (comparable across epochs)."""
        assert self.val_set is not None
        cfg = self.config.train
        alpha = self._epoch_alpha(epoch)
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


def _to_device(batches, device: torch.device):
    """Batches pinned and copied without blocking the host: the host gathers the next batch
    while the GPU still works on this one."""
    for batch in batches:
        yield {k: v.pin_memory().to(device, non_blocking=True) for k, v in batch.items()}


STATE_KEYS = ("model", "optimizer", "scheduler", "epoch")


def read_trainer_state(path: Path, device: str | torch.device = "cpu") -> dict[str, Any]:
    """A trainer_state.pt, or a one-line error naming the file: unreadable, or not a state
    this trainer wrote (its keys and epoch checked; the model's tensors by `_load_state`)."""
    try:
        state = torch.load(path, map_location=device, weights_only=True)
    except Exception as exc:
        why = _first_line(exc)
        if why.startswith("Weights only load failed"):  # torch's advice does not apply here
            why = "it holds more than tensors and numbers: not a state d2bc wrote"
        raise D2BCError(f"{path}: unreadable trainer state ({why})") from exc
    missing = [k for k in STATE_KEYS if not isinstance(state, dict) or k not in state]
    if missing:
        raise D2BCError(f"{path}: not a d2bc trainer state (missing {missing})")
    if (
        not isinstance(state["epoch"], int)
        or state["epoch"] < 0
        or not isinstance(state["model"], dict)
    ):
        raise D2BCError(f"{path}: not a d2bc trainer state (epoch {state['epoch']!r})")
    return state


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def train(
    config: RunConfig,
    run_dir: str | Path,
    resume: bool = False,
    evaluate: EvaluateHook | None = None,
    progress: bool = True,
) -> Path:
    """Train (or resume) one run; returns the final policy folder."""
    check_loggers(config.train)  # before the folder is touched: a retry finds nothing
    world = distributed.World.from_env()
    # One writer per run folder: rank 0 holds it (the other ranks never write there).
    holding = one_writer(Path(run_dir)) if world.main else nullcontext()
    try:
        with holding:
            final = Trainer(config, run_dir, evaluate, progress, resume).fit()
    except BaseException:
        distributed.abort(world)
        raise
    distributed.stop(world)
    return final
