"""Where a training's numbers go besides `metrics.jsonl` (the record every report reads): one
console line per epoch, and the loggers researchers already watch.

    train.tensorboard = true   RUN/tensorboard/   torch's SummaryWriter (the `tensorboard` extra)
    train.wandb = true         RUN/wandb/         Weights & Biases (the `wandb` extra); its
                                                  mode, project and entity follow the usual
                                                  WANDB_MODE, WANDB_PROJECT (default d2bc) and
                                                  WANDB_ENTITY; a resumed run continues the
                                                  same W&B run (its id is the run folder's)

`check_loggers` runs before the run folder is touched: a logger whose package is missing is
refused with one line naming the extra, and nothing is left behind that would block a retry.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
from pathlib import Path
from typing import Any

from d2bc.errors import D2BCError

EXTRAS = {  # config field -> (module to import, the extra that installs it)
    "tensorboard": ("tensorboard", "tensorboard"),
    "wandb": ("wandb", "wandb"),
}


def check_loggers(train_config) -> None:
    """Refuse, before any work, a logger that cannot start here."""
    for name, (module, extra) in EXTRAS.items():
        if getattr(train_config, name, False) and importlib.util.find_spec(module) is None:
            raise D2BCError(
                f"train.{name} = true needs the {module} package: pip install 'd2bc[{extra}]' "
                f"(or pip install {module}); nothing was written"
            )


# metrics.jsonl fields that are not a loss term (the rest of a row's numbers are)
NOT_TERMS = ("epoch", "loss", "val_loss", "alpha", "lr", "samples_per_s", "epoch_seconds")


def epoch_line(row: dict[str, Any], epochs: int, alpha: bool = True) -> str:
    """'epoch 3/12  loss 0.6027  (mse 0.2077, dbc 0.9448)  alpha 0.464  22.5 s': one
    metrics.jsonl row, its loss terms (and any evaluation numbers) in brackets; `alpha` off
    for a policy whose loss has no alpha (its rows carry one all the same)."""
    terms = [k for k, v in row.items() if k not in NOT_TERMS
             and isinstance(v, int | float) and not isinstance(v, bool)]  # fmt: skip
    parts = [f"epoch {row['epoch']}/{epochs}", f"loss {row.get('loss', float('nan')):.4f}"]
    if terms:
        parts.append("(" + ", ".join(f"{k} {row[k]:.4g}" for k in terms) + ")")
    if "val_loss" in row:
        parts.append(f"val {row['val_loss']:.4f}")
    if alpha and "alpha" in row:
        parts.append(f"alpha {row['alpha']:.3f}")
    if "epoch_seconds" in row:
        parts.append(f"{row['epoch_seconds']:.1f} s")
    return "  ".join(parts)


class Loggers:
    """The configured loggers of one run (rank 0 only), opened once the folder exists."""

    def __init__(self, train_config, run_dir: Path, config: dict[str, Any]) -> None:
        self._writers: list[Any] = []
        self._wandb = None
        if train_config.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._writers.append(SummaryWriter(str(run_dir / "tensorboard")))
        if getattr(train_config, "wandb", False):
            import wandb

            run_id = hashlib.sha256(str(run_dir.resolve()).encode()).hexdigest()[:16]
            self._wandb = wandb.init(
                project=os.environ.get("WANDB_PROJECT", "d2bc"),
                id=run_id,
                resume="allow",
                name=run_dir.name,
                dir=os.environ.get("WANDB_DIR") or str(run_dir),
                config=config,
            )  # fmt: skip (WANDB_DIR, where set, is where the user keeps W&B's files)

    def log(self, row: dict[str, Any]) -> None:
        numbers = {k: v for k, v in row.items()
                   if isinstance(v, int | float) and not isinstance(v, bool) and k != "epoch"}  # fmt: skip
        for writer in self._writers:
            for key, value in numbers.items():
                writer.add_scalar(key, value, row["epoch"])
            writer.flush()
        if self._wandb is not None:
            self._wandb.log({**numbers, "epoch": row["epoch"]}, step=int(row["epoch"]))

    def close(self) -> None:
        for writer in self._writers:
            writer.close()
        if self._wandb is not None:
            self._wandb.finish()
