"""A training run's folder: the one place that knows its layout, and what a run may do with
its folder (start in it, start over in it, resume it with which changes).

RUN/
  config.json            resolved configuration, versions, hardware, data summary, resumes
  metrics.jsonl          one JSON line per epoch (loss terms, alpha, lr, throughput, eval)
  trainer_state.pt       latest resumable state (model incl. training-only parts, optimiser)
  checkpoints/epoch_NNNN saved inference policies (config.json + model.safetensors), all kept
  policy/                the final inference policy: present once the run has finished
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from d2bc.config import RunConfig
from d2bc.data.store import EpisodeStore
from d2bc.errors import D2BCError
from d2bc.files import read_json, read_jsonl
from d2bc.policies.registry import policy_class

WEIGHTS = "model.safetensors"


@dataclass(frozen=True)
class RunDir:
    path: Path

    def __init__(self, path: str | Path) -> None:
        object.__setattr__(self, "path", Path(path))

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def config_file(self) -> Path:
        return self.path / "config.json"

    @property
    def metrics_file(self) -> Path:
        return self.path / "metrics.jsonl"

    @property
    def state_file(self) -> Path:
        return self.path / "trainer_state.pt"

    @property
    def policy_dir(self) -> Path:
        return self.path / "policy"

    def checkpoint(self, epoch: int) -> Path:
        return self.path / "checkpoints" / f"epoch_{epoch:04d}"

    def checkpoints(self) -> list[tuple[int, Path]]:
        """(epoch, folder) of every saved inference checkpoint, in epoch order."""
        found = []
        for path in (self.path / "checkpoints").glob("epoch_*"):
            if (path / WEIGHTS).is_file() and path.name[6:].isdigit():
                found.append((int(path.name[6:]), path))
        return sorted(found)

    @property
    def finished(self) -> bool:
        return (self.policy_dir / WEIGHTS).is_file()

    @property
    def resumable(self) -> bool:
        return self.state_file.is_file()

    def present(self) -> list[str]:
        """Which parts of a run this folder already holds."""
        parts = ("config.json", "metrics.jsonl", "trainer_state.pt", "checkpoints", "policy")
        return [p for p in parts if (self.path / p).exists()]

    def config(self) -> RunConfig:
        """The recorded configuration, every field present and checked."""
        return RunConfig.of_run(self.path)

    def metrics(self) -> list[dict[str, Any]]:
        """The per-epoch rows (a line torn by a kill left out)."""
        return read_jsonl(self.metrics_file)[0]


# What `--resume` may change: how the run is watched and saved, never what it computes.
RESUME_SETTABLE = (
    "train.epochs", "train.device", "train.tensorboard", "train.wandb", "train.compile",
    "train.checkpoint_every", "train.state_every", "train.eval_every",
)  # fmt: skip


# Filled from the store by `resolve_config`, so not part of what a user configured.
STORE_DERIVED = (
    "policy.obs_shape",
    "policy.action_dim",
    "policy.action_names",
    "policy.action_low",
    "policy.action_high",
)


# Chosen when a run starts and kept by it: they change no weights, and every checkpoint of a
# run must be evaluated alike (runs saved before `inference_precision` existed stay fp32).
RUN_KEPT = ("policy.inference_precision",)


def config_differences(saved: RunConfig, wanted: RunConfig) -> dict[str, tuple[Any, Any]]:
    """field -> (saved, wanted) for every field that differs, store-derived and run-kept
    fields aside."""
    a, b = _flatten(saved.to_dict()), _flatten(wanted.to_dict())
    keys = sorted((a.keys() | b.keys()) - set(STORE_DERIVED) - set(RUN_KEPT))
    differ = {k: (a.get(k), b.get(k)) for k in keys if a.get(k) != b.get(k)}
    if (
        "data.store" in differ
        and Path(a["data.store"]).resolve() == Path(b["data.store"]).resolve()
    ):
        del differ["data.store"]  # the same store, spelled another way
    return differ


def _flatten(tree: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    flat: dict[str, Any] = {}
    for key, value in tree.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = list(value) if isinstance(value, tuple) else value
    return flat


def resume_changes(run: RunDir, config: RunConfig, store: EpisodeStore) -> dict[str, tuple]:
    """The fields a resume of `run` with `config` changes against its config.json; refuses any
    change that the restored state could not honour (another store, a schedule's length)."""
    if not run.resumable:
        raise D2BCError(f"{run.state_file}: nothing to resume from (no trainer state in this run)")
    changes = config_differences(run.config(), config)
    refused = [k for k in changes if k not in RESUME_SETTABLE]
    manifest = read_json(run.config_file)
    resumes = manifest.get("resumes", [])
    if not (isinstance(resumes, list) and all(isinstance(r, dict) for r in resumes)):
        raise D2BCError(
            f"{run.config_file}: resumes = {resumes!r} is invalid: expected a list "
            "of {epoch, changes} objects (d2bc writes it)"
        )
    data = manifest.get("data")
    saved = data.get("fingerprint") if isinstance(data, dict) else None
    if saved is not None and saved != store.fingerprint():  # runs before it: unchecked
        raise D2BCError(
            f"{run.path}: --resume cannot change the data: {store.path} is not the "
            "store this run started on (its episodes, spec or collection differ); train a "
            "new run on it instead"
        )
    cfg = config.train
    if "train.epochs" in changes and (
        cfg.lr_schedule != "fixed"
        or (
            policy_class(config.policy.kind).uses_alpha
            and cfg.alpha.name != "fixed"
            and cfg.alpha.decay_epochs is None
        )
    ):
        refused.append("train.epochs (the lr or alpha schedule is planned over the epochs)")
    if refused:
        settable = [k for k in RESUME_SETTABLE if not any(r.startswith(k) for r in refused)]
        raise D2BCError(
            f"{run.path}: --resume cannot change {', '.join(refused)}: the restored "
            "model, optimiser and schedules were built with the saved values; start a new "
            f"run instead (changeable on resume of this run: {', '.join(settable)})"
        )
    return changes


def check_new_folder(run: RunDir, config: RunConfig) -> dict:
    """A new run needs a new folder, except one killed before its first trainer state with
    exactly this configuration (nothing to resume, nothing to lose: it starts over)."""
    present = run.present()
    if present and _restartable(run, config, present):
        print(f"{run.path}: no epoch was saved; starting the same run over", flush=True)
    elif present:
        how = (
            "resume it (--resume) or choose a new folder"
            if run.resumable
            else "it cannot be resumed (no trainer_state.pt): remove it or choose a new folder"
        )
        raise D2BCError(f"{run.path}: already holds a training run ({', '.join(present)}); {how}")
    return {}


# Where a run's numbers are also sent: no part of what it trains, so a run whose start failed
# in a logger (W&B unreachable, say) starts over without it.
LOGGING = ("train.tensorboard", "train.wandb")


def _restartable(run: RunDir, config: RunConfig, present: list[str]) -> bool:
    if run.resumable or "config.json" not in present:
        return False
    try:
        return not set(config_differences(run.config(), config)) - set(LOGGING)
    except D2BCError:
        return False


def resolve_policy_dir(path: Path) -> tuple[RunDir, Path]:
    """(run, policy folder) for a finished run folder or one of its checkpoints."""
    if (path / "model.safetensors").is_file():
        run = RunDir(path.parent if path.name == "policy" else path.parent.parent)
        return run, path
    if RunDir(path).finished:
        return RunDir(path), RunDir(path).policy_dir
    raise D2BCError(f"{path}: neither a saved policy nor a finished training run")


def policy_label(run: RunDir, policy_dir: Path) -> str:
    """A saved policy's name in tables: its run's, and for a checkpoint also the epoch's."""
    return run.name if policy_dir.name == "policy" else f"{run.name}-{policy_dir.name}"
