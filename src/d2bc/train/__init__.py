"""Training: episodes in, checkpoints out (resumable, deterministic for a seed)."""

from d2bc.train.trainer import Trainer, train

__all__ = ["Trainer", "train"]
