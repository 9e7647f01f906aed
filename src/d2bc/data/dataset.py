"""The training view of a store: stacked frames in memory, gathered a batch at a time.

Frames are loaded once as uint8 (grayscale converted once, at load), and a precomputed
(steps, k) index table (`frames.stack_indices`) holds each step's frame stack, so a batch is
one numpy gather; stacks never cross episodes. Observations reach the policy as uint8; the
policy scales them to [0, 1].
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence

import numpy as np
import torch

from d2bc.data.frames import stack_indices, to_grayscale
from d2bc.data.store import EpisodeStore
from d2bc.errors import D2BCError


def choose_episodes(num_episodes: int, fraction: float = 1.0, seed: int = 0) -> np.ndarray:
    """A seeded subset of round(fraction * num_episodes) episodes (sorted), e.g. Claw's 90%."""
    if not 0.0 < fraction <= 1.0:
        raise D2BCError(f"data fraction = {fraction!r} is invalid: expected 0 < fraction <= 1")
    count = max(1, round(fraction * num_episodes))
    rng = np.random.default_rng(seed)
    return np.sort(rng.permutation(num_episodes)[:count])


def split_episodes(
    episodes: np.ndarray, val_fraction: float, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Seeded train/validation split of episode indices (validation may be empty)."""
    if not 0.0 <= val_fraction < 1.0:
        raise D2BCError(
            f"val_fraction = {val_fraction!r} is invalid: expected 0 <= val_fraction < 1"
        )
    n_val = round(val_fraction * len(episodes))
    if val_fraction > 0 and len(episodes) > 1:
        n_val = max(1, n_val)
    if len(episodes) and n_val >= len(episodes):
        raise D2BCError(
            f"data.val_fraction = {val_fraction!r} leaves no training episode of "
            f"{len(episodes)}: expected a fraction that keeps at least one for training"
        )
    order = np.random.default_rng(seed + 1).permutation(len(episodes))
    val = np.sort(np.asarray(episodes)[order[:n_val]])
    train = np.sort(np.asarray(episodes)[order[n_val:]])
    return train, val


class StackedFrameDataset:
    """Steps of the chosen episodes, each with its k-frame stack and action."""

    def __init__(
        self,
        store: EpisodeStore,
        frame_stack: int = 4,
        grayscale: bool = True,
        episodes: Sequence[int] | np.ndarray | None = None,
        frames: np.ndarray | None = None,
        stack_start: str = "current",
    ) -> None:
        if frame_stack < 1:
            raise D2BCError(f"frame_stack = {frame_stack!r} is invalid: expected >= 1")
        self.store = store
        self.frame_stack = frame_stack
        ends = store.episode_ends
        if len(ends) == 0:
            raise D2BCError(f"{store.path}: the store holds no episodes")
        self.frames = frames if frames is not None else load_frames(store, grayscale)
        self.actions = store.read("action").astype(np.float32)
        table = stack_indices(ends, frame_stack, stack_start)
        chosen = np.arange(len(ends)) if episodes is None else np.asarray(episodes, dtype=np.int64)
        if chosen.size and (chosen.min() < 0 or chosen.max() >= len(ends)):
            raise D2BCError(f"{store.path}: episode index out of range 0..{len(ends) - 1}")
        starts = np.concatenate([[0], ends[:-1]])
        self.episodes = chosen
        self.steps = (
            np.concatenate([np.arange(starts[e], ends[e]) for e in chosen])
            if chosen.size
            else np.zeros(0, dtype=np.int64)
        )
        self.stack_table = table[self.steps]

    @property
    def obs_shape(self) -> tuple[int, int, int]:
        """Policy input (channels, height, width): k x colour channels."""
        _, c, h, w = self.frames.shape
        return (self.frame_stack * c, h, w)

    def __len__(self) -> int:
        return len(self.steps)

    def get_batch(self, index: np.ndarray) -> dict[str, torch.Tensor]:
        frames = self.frames[self.stack_table[index]]  # (B, k, C, H, W)
        obs = frames.reshape(len(index), -1, *frames.shape[-2:])
        return {
            "obs": torch.from_numpy(obs),
            "action": torch.from_numpy(self.actions[self.steps[index]]),
        }

    def batches(
        self,
        batch_size: int,
        generator: torch.Generator | None = None,
        shuffle: bool = True,
        part: tuple[int, int] = (0, 1),
        smallest: int = 1,
    ) -> Iterator[dict[str, torch.Tensor]]:
        """One epoch of batches; the last may be smaller. Shuffled with a torch generator.

        `part=(rank, ranks)`: this process's contiguous share of every batch (distributed
        training: the same order whatever the number of processes). A last batch with fewer
        samples than `smallest`, or than processes, is dropped by every process (the trainer
        passes `SMALLEST_TRAIN_BATCH`: BatchNorm cannot take statistics from one sample).
        """
        rank, ranks = part
        n = len(self)
        order = torch.randperm(n, generator=generator).numpy() if shuffle else np.arange(n)
        for start in range(0, n, batch_size):
            chosen = np.sort(order[start : start + batch_size])
            if len(chosen) < max(smallest, ranks):
                return
            if ranks > 1:
                chosen = np.array_split(chosen, ranks)[rank]
            yield self.get_batch(chosen)

    def num_batches(self, batch_size: int, ranks: int = 1, smallest: int = 1) -> int:
        """How many batches `batches` yields with the same arguments."""
        whole, last = divmod(len(self), batch_size)
        return whole + (last >= max(smallest, ranks))


def load_frames(store: EpisodeStore, grayscale: bool) -> np.ndarray:
    """All committed frames as (N, C, H, W) uint8; colour converted to luma if `grayscale`."""
    frames = store.read("obs")
    if frames.ndim == 4 and grayscale:
        frames = to_grayscale(frames)
    if frames.ndim == 3:
        return frames[:, None]
    return np.ascontiguousarray(frames.transpose(0, 3, 1, 2))


def action_range(actions: np.ndarray) -> tuple[list[float], list[float]]:
    """Per-dimension min and max of a dataset's actions (for normalising from statistics)."""
    return actions.min(axis=0).tolist(), actions.max(axis=0).tolist()
